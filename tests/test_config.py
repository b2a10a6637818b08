from pathlib import Path

import pytest

from tracker.errors import ConfigError
from tracker.io.config import load_config
from tracker.sim.settings import default_sim_settings

REPO = Path(__file__).resolve().parents[1]


def test_sim_yaml_is_the_default_rig():
    cfg = load_config(REPO / "configs" / "sim.yaml")
    assert cfg.sim == default_sim_settings(free_running=True, rolling_shutter=True)
    assert cfg.fusion.method == "nview"


def test_every_example_config_loads():
    """Each example config loads as what its comments say (it only loaded them, asserting nothing)."""
    configs = {p.relative_to(REPO).as_posix(): load_config(p)
               for p in sorted([*(REPO / "configs").glob("*.yaml"), *(REPO / "docker" / "config").glob("*.yaml")])}
    assert sorted(configs) == ["configs/replay.yaml", "configs/sim.yaml", "configs/usb3.yaml", "docker/config/armtrack.yaml",
                               "docker/config/camera.yaml", "docker/config/fusion.yaml"]
    sources = {k: {n: c.source for n, c in cfg.cameras.items()} for k, cfg in configs.items()}
    assert sources["configs/usb3.yaml"] == sources["docker/config/armtrack.yaml"] == {"cam0": "0", "cam1": "2", "cam2": "4"}
    assert sources["configs/replay.yaml"] == {c: f"../out/ds/frames/{c}" for c in ("cam0", "cam1", "cam2")}
    assert sources["docker/config/fusion.yaml"] == {c: f"zenoh://cell/{c}" for c in ("cam0", "cam1", "cam2")}
    assert sources["configs/sim.yaml"] == {} and [c.name for c in configs["configs/sim.yaml"].sim.cameras] == [
        "cam0", "cam1", "cam2"]
    for k, cfg in configs.items():
        if k != "docker/config/camera.yaml":  # a camera host fuses nothing: it has no rig
            assert (cfg.rig is None) == (cfg.sim is not None), k  # the sim's true rig, or a rig file
        assert cfg.scene_file == ("scene.json" if k.startswith("docker/") or k.endswith("usb3.yaml") else
                                  "../out/ds/scene.json" if k.endswith("replay.yaml") else None), k


def test_errors_name_file_field_and_expectation(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text((REPO / "configs" / "sim.yaml").read_text().replace("gate_px: 3.0", "gate_px: -1"))
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "bad.yaml" in msg and "fusion.gate_px" in msg and "greater than 0" in msg
    p.write_text((REPO / "configs" / "sim.yaml").read_text().replace("method: nview", "method: centroid"))
    with pytest.raises(ConfigError, match=r"fusion.method: Input should be 'nview' or 'pairwise_centroid'"):
        load_config(p)
    p.write_text("sim:\n  cameras: []\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: sim.cameras"):
        load_config(p)
    p.write_text("fusion: {gate_pix: 2}\nsim: null\n")
    with pytest.raises(ConfigError, match=r"fusion.gate_pix: Extra inputs are not permitted"):
        load_config(p)
    p.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: invalid YAML"):
        load_config(p)
