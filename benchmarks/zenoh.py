"""Cameras over Zenoh (tracker/net/): latency, bytes on the wire, and how many cameras one
fusion node takes.

1. Latency capture -> fused, same run: one fusion node of three local camera processes and
   one of three `armtrack camera` host processes (Zenoh on loopback), side by side on the
   same recorded frames at 30 fps; p50 / p99 of each over the same window.
2. Bytes per frame set on the wire: the hosts' own count of what they published, against
   the same detections as JSON.
3. Capacity: 3, 6 and 12 simulated camera hosts (processes replaying pre-computed
   detections, so that detection does not weigh), at 30 and 60 fps, into one fusion node.

    .venv/bin/python benchmarks/zenoh.py [--seconds 8]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

# this file is named zenoh.py: its folder must not shadow the zenoh package (here and in spawned hosts)
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import machine_info, md_table, write_section  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CAMS = ["cam0", "cam1", "cam2"]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError("condition not met")
        time.sleep(0.1)


# ---------------------------------------------------------------------------- 1 + 2: latency, bytes
def latency_run(ds: Path, tmp: Path, seconds: float, fps: float = 30.0) -> dict:
    from tracker.io.config import load_config
    from tracker.live.service import build_pipeline

    port = free_port()
    common = {"rig": str(ds / "rig_true.yaml"), "scene_file": str(ds / "scene.json"), "fps": fps}
    local = {**common, "cameras": {c: {"source": str(ds / "frames" / c)} for c in CAMS},
             "live": {"camera_workers": "process"}}
    host = {**local, "live": {"camera_workers": "thread"},
            "zenoh": {"rig": "bench", "connect": [f"tcp/127.0.0.1:{port}"]}}
    fusion = {**common, "cameras": {c: {"source": f"zenoh://bench/{c}"} for c in CAMS},
              "zenoh": {"rig": "bench", "listen": [f"tcp/127.0.0.1:{port}"]}}
    for name, cfg in (("local", local), ("host", host), ("fusion", fusion)):
        (tmp / f"{name}.yaml").write_text(yaml.safe_dump(cfg))
    pipes = {"local camera processes": build_pipeline(load_config(tmp / "local.yaml"), progress=False)[0],
             "Zenoh camera hosts": build_pipeline(load_config(tmp / "fusion.yaml"), progress=False)[0]}
    for p in pipes.values():
        p.start()
    # one epoch for the three hosts (one machine: one CLOCK_MONOTONIC): they play the recording
    # together, triggered like the local cameras, whenever each process comes up
    epoch = time.monotonic()
    hosts = [subprocess.Popen([sys.executable, "-m", "tracker.cli", "camera", "--config", str(tmp / "host.yaml"),
                               "--camera", c, "--epoch", f"{epoch:.6f}"], cwd=REPO, stdout=subprocess.DEVNULL)
             for c in CAMS]
    try:
        wait_for(lambda: all(st.state == "running" for p in pipes.values() for st in p.camera_status().values()), 120)
        time.sleep(2.0)  # warm-up
        for p in pipes.values():
            p.stats.recent.clear()
            p.stats.window_s = seconds
        n0 = {k: p.stats.frame_sets for k, p in pipes.items()}
        time.sleep(seconds)
        out = {}
        for k, p in pipes.items():
            lat, det = p.stats.latency_ms(), p.stats.detect_latency_ms()
            out[k] = {"sets_per_s": (p.stats.frame_sets - n0[k]) / seconds, "p50_ms": lat.get("p50_ms", np.nan),
                      "p99_ms": lat.get("p99_ms", np.nan), "detect_p50_ms": det.get("p50_ms", np.nan)}
        z = pipes["Zenoh camera hosts"]
        states = {n: w.host_state for n, w in z.workers.items()}
        per_frame = [st["sent_bytes"] / st["sent_frames"] for st in states.values() if st.get("sent_frames")]
        out["bytes_per_set"] = float(sum(per_frame))
        out["clock"] = {n: (w.status.clock_offset_s, w.status.clock_uncertainty_s) for n, w in z.workers.items()}
        # the same detections as JSON (the recorder's fields), for comparison
        fs = z.latest.get(0, timeout=0)[0][0]
        out["json_bytes_per_set"] = sum(len(json.dumps({"camera": c, "seq": 0, "capture_time": 0.0, "detections": [
            {"tag_id": d.tag_id, "corners_px": d.corners_px.tolist(), "center_px": d.center_px.tolist(),
             "decision_margin": d.decision_margin, "hamming": d.hamming} for d in dets]})) for c, dets in fs.detections.items())
        out["tags_per_set"] = sum(len(d) for d in fs.detections.values())
        return out
    finally:
        for h in hosts:
            h.terminate()
        for h in hosts:
            h.wait(10)
        for p in pipes.values():
            p.stop()


# ---------------------------------------------------------------------------- 3: capacity
def replay_host(name: str, messages: list, size, fps: float, t0: float, stop, port: int) -> None:
    """A simulated camera host: pre-computed detections published at fps, frame k at
    t0 + k / fps (a host that starts late skips to the current frame, as a camera does)."""
    from tracker.io.config import ZenohConfig
    from tracker.net.encoding import encode_frame
    from tracker.net.keys import camera_key
    from tracker.net.session import open_session

    s = open_session(ZenohConfig(rig="bench", connect=[f"tcp/127.0.0.1:{port}"]), "camera")
    pub = s.declare_publisher(camera_key("bench", name, "detections"))
    tok = s.liveliness().declare_token(camera_key("bench", name, "alive"))
    k = seq = 0
    while not stop.is_set():
        k = max(k, int((time.monotonic() - t0) * fps))
        t = t0 + k / fps
        d = t - time.monotonic()
        if d > 0:
            time.sleep(d)
        src, dets = messages[k % len(messages)]
        pub.put(encode_frame(name, seq, t, time.monotonic(), src, size, dets))
        k += 1
        seq += 1  # per frame sent, as a camera worker counts: a skipped frame is not a lost one
    tok.undeclare()
    s.close()


def capacity_run(ds: Path, detections: dict, n_hosts: int, fps: float, seconds: float) -> dict:
    from tracker.fuse.pipeline import Tracker
    from tracker.io.config import ZenohConfig
    from tracker.io.rig import CameraRig, read_rig
    from tracker.io.scene import read_scene
    from tracker.live.pipeline import LivePipeline
    from tracker.net.fusion import ZenohNode

    base = read_rig(ds / "rig_true.yaml")
    names = [f"h{i:02d}" for i in range(n_hosts)]
    rig = CameraRig.from_cameras([replace(base[CAMS[i % 3]], name=n) for i, n in enumerate(names)])
    tracker = Tracker(rig, read_scene(ds / "scene.json"))
    port = free_port()
    node = ZenohNode(ZenohConfig(rig="bench", listen=[f"tcp/127.0.0.1:{port}"], clock="host", publish_poses=True))
    pipe = LivePipeline(tracker, [node.remote_source(n, "bench", n) for n in names], tracker.detector_settings)
    node.attach(pipe)
    pipe.start()
    ctx = mp.get_context("spawn")
    t0 = time.monotonic() + 2.0  # the hosts' frames are triggered together on this shared clock
    stop = ctx.Event()
    procs = [ctx.Process(target=replay_host, args=(n, detections[CAMS[i % 3]], base[CAMS[i % 3]].image_size, fps,
                                                   t0, stop, port), daemon=True)
             for i, n in enumerate(names)]
    for p in procs:
        p.start()
    try:
        wait_for(lambda: all(st.state == "running" for st in pipe.camera_status().values()), 120)
        time.sleep(1.5)  # warm-up
        t_end = time.monotonic() + seconds
        pipe.stats.recent.clear()
        pipe.stats.window_s = seconds
        n0, m0 = pipe.stats.frame_sets, pipe.stats.sets_with_missing
        while time.monotonic() < t_end:
            time.sleep(0.05)
        sets, missing = pipe.stats.frame_sets - n0, pipe.stats.sets_with_missing - m0
        lat = pipe.stats.latency_ms()
        lost = sum(w.status.lost_frames for w in pipe.workers.values())
        return {"hosts": n_hosts, "fps": fps, "sets_per_s": sets / seconds,
                "complete_pct": 100.0 * (sets - missing) / max(sets, 1), "p50_ms": lat.get("p50_ms", np.nan),
                "p99_ms": lat.get("p99_ms", np.nan), "fuse_ms": pipe.stats.fuse_ms, "lost": lost,
                "dropped": pipe.dropped_frames}
    finally:
        stop.set()
        for p in procs:
            p.join(5)
            if p.is_alive():
                p.kill()
        pipe.stop()


def precompute_detections(ds: Path) -> dict:
    from tracker.detect.detector import TagDetector
    from tracker.detect.settings import DetectorSettings
    from tracker.live.sources import open_file_source

    det = TagDetector(DetectorSettings())
    out = {}
    for c in CAMS:
        src = open_file_source(ds / "frames" / c)
        out[c] = [(i, det.detect(src.read(i), c, i)) for i in src.indices]
    det.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per run")
    ap.add_argument("--frames", type=int, default=30, help="frames of the simulated recording")
    ap.add_argument("--latency-fps", type=float, default=10.0, help="camera rate of the latency comparison (six "
                    "cameras detect at once there: keep it below what the machine detects)")
    a = ap.parse_args()
    from tracker.sim.dataset import write_dataset
    from tracker.sim.settings import default_sim_settings

    load_before = open("/proc/loadavg").read().split()[:3]
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        ds = tmp / "ds"
        write_dataset(default_sim_settings(frames=a.frames, seed=2), ds, with_calib=False, progress=False)
        lat = latency_run(ds, tmp, a.seconds, a.latency_fps)
        print(json.dumps(lat, indent=1, default=str))
        dets = precompute_detections(ds)
        cap = []
        for fps in (30.0, 60.0):
            for n in (3, 6, 12):
                r = capacity_run(ds, dets, n, fps, a.seconds)
                print(r)
                cap.append(r)
    load_after = open("/proc/loadavg").read().split()[:3]
    lat_rows = [[k, v["sets_per_s"], v["p50_ms"], v["p99_ms"], v["detect_p50_ms"]]
                for k, v in lat.items() if isinstance(v, dict) and "p50_ms" in v]
    cap_rows = [[r["hosts"], int(r["fps"]), r["sets_per_s"], r["complete_pct"], r["p50_ms"], r["p99_ms"], r["fuse_ms"],
                 r["lost"], r["dropped"]] for r in cap]
    takes = {fps: max([r["hosts"] for r in cap if r["fps"] == fps and r["sets_per_s"] >= 0.95 * fps
                       and r["complete_pct"] >= 90.0], default=0) for fps in (30.0, 60.0)}
    body = f"""## Cameras over Zenoh (benchmarks/zenoh.py)

Machine: {machine_info()}. Load average {' '.join(load_before)} before, {' '.join(load_after)} after
(this benchmark's own processes included). {a.seconds:.0f} s measured per run after warm-up.

Latency capture -> fused, both fusion nodes running side by side on the same simulated recording
(3 cameras 1280x720, {a.latency_fps:.0f} fps, ROI tracking; six detecting cameras in all): local camera processes (pipes) against
three `armtrack camera` host processes publishing over Zenoh on loopback (clock offsets estimated).
The local cameras play the recording from one epoch, and so do the three hosts (`armtrack camera
--epoch`, one value for the three): both sets of cameras are triggered together.

{md_table(["cameras", "sets/s", "p50 ms", "p99 ms", "capture -> detections ready p50 ms"], lat_rows)}

Bytes on the wire per frame set (3 cameras, {lat['tags_per_set']} tags seen in the set): **{lat['bytes_per_set']:.0f} bytes**
in the binary encoding (tracker/net/encoding.py: 34-byte header + name, 87 bytes a tag, corners float64),
against {lat['json_bytes_per_set']} bytes for the same detections as JSON. Estimated clock offsets
(host minus fusion node, s, and their bound): {lat['clock']}.

Capacity: simulated camera hosts (one process each) replaying pre-computed detections of the recording,
triggered together, into one fusion node (nview, all cameras see the three joint tags; clock: host).
"complete" = sets with no camera missing.

{md_table(["hosts", "fps", "sets/s", "complete %", "p50 ms", "p99 ms", "fuse ms/set", "lost frames", "dropped frames"], cap_rows)}

- Cameras one fusion node takes here (>= 95% of the rate, >= 90% of sets complete): {takes[30.0]} at 30 fps,
  {takes[60.0]} at 60 fps (of 3 / 6 / 12 tried).
"""
    write_section("zenoh", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
