"""A camera host in another network namespace (veth pair, created by the test; skipped
with the reason where not permitted): partitioned and back, and 10% packet loss (tc netem,
where the kernel has it)."""

from __future__ import annotations

import os
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tests.live_helpers import free_port, wait_until
from tests.zenoh_helpers import CAMS, FPS, Collector, start_host, stop, write_configs
from tracker.io.config import load_config
from tracker.live.service import build_pipeline


class NetNamespace:
    """A network namespace joined to this one by a veth pair (10.213.<n>.1 here, .2 there)."""

    def __init__(self):
        n = os.getpid() % 200 + 20
        self.name, self.here, self.there = f"atz{n}", f"atz{n}a", f"atz{n}b"
        self.ip_here, self.ip_there = f"10.213.{n}.1", f"10.213.{n}.2"

    def run(self, *cmd: str, ns: bool = False) -> None:
        full = (["ip", "netns", "exec", self.name] if ns else []) + list(cmd)
        r = subprocess.run(full, capture_output=True, text=True)
        if r.returncode:
            raise OSError(f"{' '.join(full)}: {r.stderr.strip()}")

    def __enter__(self):
        try:
            self.run("ip", "netns", "add", self.name)
        except (OSError, FileNotFoundError) as exc:
            pytest.skip(f"network namespaces not permitted here: {exc}")
        try:
            self.run("ip", "link", "add", self.here, "type", "veth", "peer", "name", self.there)
            self.run("ip", "link", "set", self.there, "netns", self.name)
            self.run("ip", "addr", "add", f"{self.ip_here}/24", "dev", self.here)
            self.run("ip", "link", "set", self.here, "up")
            self.run("ip", "addr", "add", f"{self.ip_there}/24", "dev", self.there, ns=True)
            self.run("ip", "link", "set", self.there, "up", ns=True)
            self.run("ip", "link", "set", "lo", "up", ns=True)
        except OSError as exc:
            self.__exit__()
            pytest.skip(f"veth pair not permitted here: {exc}")
        return self

    def loss(self, percent: float | None) -> None:
        """netem packet loss on both ends of the pair (None: removed)."""
        for dev, ns in ((self.here, False), (self.there, True)):
            if percent is None:
                self.run("tc", "qdisc", "del", "dev", dev, "root", ns=ns)
            else:
                self.run("tc", "qdisc", "add", "dev", dev, "root", "netem", "loss", f"{percent}%", ns=ns)

    def __exit__(self, *exc):
        subprocess.run(["ip", "link", "del", self.here], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)


def netem_available(ns: NetNamespace) -> str | None:
    """None when tc netem works on the pair, else why not."""
    try:
        ns.loss(0)
        ns.loss(None)
    except OSError as exc:
        return str(exc)
    return None


@contextmanager
def far_rig(ds: Path, tmp_path: Path, ns: NetNamespace):
    """cam0 local (a camera of the fusion node), cam1 from a host in the namespace (over
    the veth pair), cam2 from a host on loopback; yields once every camera is running."""
    port_far, port_lo = free_port(), free_port()
    host_far, fusion_cfg = write_configs(ds, tmp_path, port_far, fusion_ip=ns.ip_here, remote=["cam1", "cam2"])
    lo_dir = tmp_path / "lo"
    lo_dir.mkdir()
    host_lo, _ = write_configs(ds, lo_dir, port_lo)
    cfg = load_config(fusion_cfg)
    cfg.zenoh.listen = [f"tcp/{ns.ip_here}:{port_far}", f"tcp/127.0.0.1:{port_lo}"]
    cfg.zenoh.clock = "estimate"
    pipe, _ = build_pipeline(cfg, progress=False)
    col = Collector()
    pipe.add_sink(col)
    pipe.start()
    epoch = time.monotonic() + 1.0
    hosts = {"cam1": start_host(host_far, "cam1", epoch, netns=ns.name), "cam2": start_host(host_lo, "cam2", epoch)}
    try:
        wait_until(lambda: all(s.state == "running" for s in pipe.camera_status().values()), 90)
        yield pipe, col, hosts
    finally:
        for p in hosts.values():
            stop(p)
        pipe.stop()


def check_no_mixed_instants(sets) -> None:
    """Set times strictly increase, and each set's views were captured within the aligner's
    gap of its instant: 1.5 of that camera's frame intervals (its median interval over the
    run, which a starved camera on a busy machine stretches beyond the nominal 1 / fps)."""
    stamps = [fs.timestamp for fs, _ in sets]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    for c in CAMS:
        times = np.unique([fs.capture_times[c] for fs, _ in sets if c in fs.capture_times])
        period = max(float(np.median(np.diff(times))), 1.0 / FPS) if times.size > 1 else 1.0 / FPS
        for fs, _ in sets:
            if c in fs.detections:
                assert abs(fs.capture_times[c] - fs.timestamp) <= 1.5 * period + 1e-6, (fs.frame, c, period)


def test_host_in_a_network_namespace_partitioned_and_back(nominal_dataset, tmp_path):
    """A local camera, a host in another network namespace and a host on loopback in one
    rig; the veth link down for 3 s (longer than the 2 s lease): the far camera goes
    stalled then down, the others keep measuring, and it is back, with no restart of
    anything, once the link is up."""
    with NetNamespace() as ns, far_rig(nominal_dataset, tmp_path, ns) as (pipe, col, hosts):
        far = pipe.workers["cam1"]
        # one machine: the offset is ~0 once a quick round trip has been seen (on a busy machine
        # the first ones can take 10 ms: waited for, not asserted at once)
        wait_until(lambda: far.status.clock_uncertainty_s is not None and far.status.clock_uncertainty_s < 0.005, 20)
        assert abs(far.status.clock_offset_s) < 0.005
        ns.run("ip", "link", "set", ns.here, "down")
        t_down = time.monotonic()
        wait_until(lambda: far.status.state == "down", 15)
        t_lease = time.monotonic() - t_down
        n0 = len(col.sets)
        wait_until(lambda: time.monotonic() - t_down >= 3.0, 10)
        ns.run("ip", "link", "set", ns.here, "up")
        during = col.sets[n0:]
        assert len(during) >= 5 and all("cam1" not in fs.detections and fs.detections for fs, _ in during)
        t_up = time.monotonic()
        wait_until(lambda: far.status.state == "running", 30)
        print(f"partition: cam1 down {t_lease:.2f} s after the link went down; back {time.monotonic() - t_up:.2f} s "
              f"after it came up; {len(during)} sets without it; lost {far.status.lost_frames} frames")
        n1 = len(col.sets)
        # (generous: on a busy machine a host's frames can miss their instants' timeout for a while)
        wait_until(lambda: any(set(fs.detections) == set(CAMS) for fs, _ in col.sets[n1:]), 30)
        assert pipe.running and all(p.poll() is None for p in hosts.values())
        check_no_mixed_instants(col.sets)


def test_host_in_a_network_namespace_survives_10_percent_loss(nominal_dataset, tmp_path):
    """10% packet loss both ways on the far host's link for 5 s: nothing crashes, frame sets
    keep coming, no set mixes instants, and every frame the far host sent is accounted for
    (received, lost, or dropped and counted)."""
    with NetNamespace() as ns:
        why = netem_available(ns)
        if why is not None:
            pytest.skip(f"tc netem not available here: {why}")
        with far_rig(nominal_dataset, tmp_path, ns) as (pipe, col, hosts):
            far = pipe.workers["cam1"]
            ns.loss(10)
            n0, t0 = len(col.sets), time.monotonic()
            wait_until(lambda: time.monotonic() - t0 >= 5.0 and len(col.sets) >= n0 + 20, 30)
            ns.loss(None)
            during = len(col.sets) - n0
            wait_until(lambda: far.status.state == "running", 30)
            assert pipe.running and all(p.poll() is None for p in hosts.values())
            assert during >= 20  # ~5 s at 10 fps: kept measuring through the loss
            check_no_mixed_instants(col.sets)

            def accounted() -> bool:
                sent = far.host_state.get("sent_frames", 0)
                got = far.status.frames + far.status.lost_frames + far.out_of_order + far.frames_without_clock
                return 0 <= sent - got <= 3
            wait_until(accounted, 10)
            print(f"10% loss for 5 s: {during} frame sets; cam1 lost {far.status.lost_frames}, late "
                  f"{pipe.camera_status()['cam1'].late_frames}")
