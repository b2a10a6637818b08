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
    assert re.search(r"^HEALTHCHECK .*\n?.*/v1/health", DOCKERFILE, re.M)
    cmd = re.search(r'^CMD \["armtrack", "serve", "--config", "([^"]+)"\]', DOCKERFILE, re.M)
    assert cmd and (REPO / cmd[1]).is_file()


def test_compose_file():
    c = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    svc = c["services"]["armtrack"]
    assert [d.split(":")[0] for d in svc["devices"]] == ["/dev/video0", "/dev/video1", "/dev/video2"]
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
        assert [d.split(":")[0] for d in cam["devices"]] == [f"/dev/video{i}"] and "ports" not in cam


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
