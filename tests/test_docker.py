"""What can be checked of the deployment without a Docker engine."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import tomllib
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCKERFILE = (REPO / "docker" / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def test_dockerfile_installs_the_package_as_pyproject_declares():
    packages = PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]
    for pkg in packages:
        name = pkg.rstrip("*")
        assert re.search(rf"^COPY {name} \./{name}$", DOCKERFILE, re.M), f"Dockerfile does not copy {name}/"
    assert re.search(r"^COPY pyproject.toml README.md \./$", DOCKERFILE, re.M)
    # dependencies come from pyproject.toml itself (pip install .), never a second list
    assert re.search(r"^RUN pip install --no-cache-dir \.$", DOCKERFILE, re.M)
    assert "requirements" not in DOCKERFILE
    m = re.search(r"^FROM python:(\d+)\.(\d+)-slim", DOCKERFILE, re.M)
    need = re.match(r">=(\d+)\.(\d+)", PYPROJECT["project"]["requires-python"])
    assert m and (int(m[1]), int(m[2])) >= (int(need[1]), int(need[2]))
    assert "opencv-contrib-python-headless" in " ".join(PYPROJECT["project"]["dependencies"])  # headless OpenCV
    # fusion's numba code compiled at build time into a cache the unprivileged user can read
    assert re.search(r"^ENV NUMBA_CACHE_DIR=(\S+)$", DOCKERFILE, re.M)
    assert re.search(r"^RUN .*python -m tracker\.fuse\.warm", DOCKERFILE, re.M)


def test_dockerfile_runs_unprivileged_with_a_health_check():
    assert re.search(r"^USER armtrack$", DOCKERFILE, re.M)
    check = re.search(r"^HEALTHCHECK .*\\\n\s*CMD (.*)$", DOCKERFILE, re.M)
    assert check and "/v1/health" in check[1]
    # curl fails on the 503 /v1/health answers while not measuring (tests/test_server.py
    # test_health_is_503_while_not_measuring); without -f any answer would pass
    assert re.match(r"curl -f\w* ", check[1]) and check[1].endswith("|| exit 1")
    cmd = re.search(r'^CMD \["armtrack", "serve", "--config", "([^"]+)"\]', DOCKERFILE, re.M)
    assert cmd and (REPO / cmd[1]).is_file()


def _devices_of(config: Path, cameras: list[str] | None = None) -> list[str]:
    """The /dev/videoN nodes a config's device-index sources open (OpenCV index N)."""
    from tracker.io.config import load_config

    cfg = load_config(config)
    return [f"/dev/video{c.source}" for n, c in cfg.cameras.items() if c.source.isdigit() and (cameras is None or n in cameras)]


def test_compose_maps_the_devices_its_configs_open():
    """Each service's devices are the nodes its config's cameras open (compose mapped
    /dev/video0-2 where usb3.yaml reads 0, 2, 4), and the `armtrack` service's example
    config is configs/usb3.yaml's cameras."""
    from tracker.io.config import load_config

    c = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    checked = 0
    for name, svc in c["services"].items():
        cmd = svc["command"]
        config = cmd[cmd.index("--config") + 1]
        if not config.startswith("/config/"):
            assert "devices" not in svc, name  # the simulated rig
            continue
        only = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--camera"] or None
        want = _devices_of(REPO / "docker" / "config" / config.removeprefix("/config/"), only)
        assert [d.split(":")[0] for d in svc.get("devices", [])] == want, name
        assert all(d.split(":")[0] == d.split(":")[1] for d in svc.get("devices", [])), name  # same node inside
        checked += bool(want)
    assert checked == 4  # armtrack and camera0..2
    ours = load_config(REPO / "docker" / "config" / "armtrack.yaml")
    assert ours.cameras == load_config(REPO / "configs" / "usb3.yaml").cameras


def test_every_service_of_the_image_builds_it():
    """`docker compose --profile zenoh up` builds armtrack:latest whichever service comes
    first (the camera services had no build: and were pulled from a registry)."""
    c = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    for name, svc in c["services"].items():
        assert svc["image"] == "armtrack:latest", name
        assert svc["build"] == {"context": "..", "dockerfile": "docker/Dockerfile"}, name
        assert (REPO / "docker" / "compose.yaml").parent.joinpath(svc["build"]["context"], svc["build"]["dockerfile"]).is_file()


def test_compose_file():
    c = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    svc = c["services"]["armtrack"]
    assert any(v.endswith(":/config:ro") for v in svc["volumes"]) and any(":/recordings" in v for v in svc["volumes"])
    assert "recordings" in c["volumes"]
    assert c["services"]["armtrack-sim"]["profiles"] == ["sim"]
    for s in c["services"].values():
        assert all(p.startswith("127.0.0.1:") for p in s.get("ports", []))  # published on loopback only
    # the zenoh profile: one fusion node, three camera hosts of one config, each with its device
    zen = {n: s for n, s in c["services"].items() if s.get("profiles") == ["zenoh"]}
    assert sorted(zen) == ["armtrack-fusion", "camera0", "camera1", "camera2"]
    assert zen["armtrack-fusion"]["command"][:2] == ["armtrack", "serve"]
    for i in range(3):
        cam = zen[f"camera{i}"]
        assert cam["command"] == ["armtrack", "camera", "--config", "/config/camera.yaml", "--camera", f"cam{i}"]
        assert len(cam["devices"]) == 1 and "ports" not in cam


def test_zenoh_profile_example_configs_match_the_services():
    """docker/config/fusion.yaml and camera.yaml (the zenoh profile's examples) load, and
    every camera a host service runs is a zenoh:// source of the fusion node's rig, reached
    at the fusion service's name."""
    from tracker.io.config import load_config, zenoh_source

    c = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    fusion = load_config(REPO / "docker" / "config" / "fusion.yaml")
    host = load_config(REPO / "docker" / "config" / "camera.yaml")
    assert fusion.zenoh.rig == host.zenoh.rig == "cell"
    assert any(e.startswith("tcp/0.0.0.0:") for e in fusion.zenoh.listen)
    port = fusion.zenoh.listen[0].rsplit(":", 1)[1]
    assert host.zenoh.connect == [f"tcp/armtrack-fusion:{port}"] and "armtrack-fusion" in c["services"]
    run = {s["command"][-1] for n, s in c["services"].items() if n.startswith("camera")}
    assert run <= set(host.cameras) and all(zenoh_source(host.cameras[n].source) is None for n in run)
    assert {n: zenoh_source(fusion.cameras[n].source) for n in run} == {n: ("cell", n) for n in run}


@pytest.mark.skipif(not (shutil.which("docker-compose") or shutil.which("docker")), reason="no docker client")
def test_compose_config_validates_without_an_engine():
    env = {"ARMTRACK_TOKEN": "x", "PATH": "/usr/local/bin:/usr/bin:/bin"}
    for cmd in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cmd[0]) is None:
            continue
        if subprocess.run(cmd + ["version"], capture_output=True, env=env, timeout=30).returncode != 0:
            continue  # a docker client without the compose plugin
        r = subprocess.run(cmd + ["-f", str(REPO / "docker" / "compose.yaml"), "config"], capture_output=True,
                           text=True, env=env, timeout=60)
        assert r.returncode == 0, r.stderr
        return
    pytest.skip("no docker compose plugin or docker-compose on this machine")
