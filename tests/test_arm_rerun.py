"""The arm in a Rerun recording (read back with Rerun's own reader): the URDF's geometry,
its base in the world, each joint's transform at the fitted angle, the angles as series."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

from tests.arm_data import arm_sim, cached_dataset
from tracker.cli import main

pytestmark = pytest.mark.slow


def test_recording_has_the_urdf_at_the_fitted_angles(tmp_path_factory, tmp_path):
    ds = cached_dataset(tmp_path_factory, "nominal", arm_sim())
    rrd = tmp_path / "arm.rrd"
    assert main(["track", "--dataset", str(ds), "--rig", str(ds / "rig_true.yaml"), "--out", str(tmp_path / "p.jsonl"),
                 "--quiet", "--rerun", "save", str(rrd)]) == 0
    data: dict = {}
    for ch in RrdReader(rrd).stream():
        data.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    assert "/world/armtrack_sim_arm/visual_geometries/link2/bar" in data  # Rerun's URDF loader drew the links
    base = data["/world/arm_model/base"][0]
    assert base.column("Transform3D:parent_frame").to_pylist()[0] == ["tf#/world"]
    assert np.allclose(base.column("Transform3D:translation").to_pylist()[0][0], [0.0, 0.35, 0.0])
    lines = {x["frame"]: x for x in map(json.loads, (tmp_path / "p.jsonl").read_text().splitlines())}
    rows = {}
    for rb in data["/world/arm_model/joints/pitch2"]:
        for f, child, q in zip(rb.column("frame").to_pylist(), rb.column("Transform3D:child_frame").to_pylist(),
                               rb.column("Transform3D:quaternion").to_pylist()):
            rows[f] = (child[0], q[0])
    assert set(rows) == set(lines)
    for f in list(lines)[::9]:
        child, q = rows[f]
        angle = Rotation.from_quat(q).as_rotvec() @ np.array([-1.0, 0, 0])  # pitch joints turn about -x
        assert child == "link2" and abs(angle - lines[f]["arm"]["joint_angles_rad"]["pitch2"]) < 1e-6
    series = {}
    for rb in data["/plots/arm/joint_angles_rad"]:
        if "Scalars:scalars" in rb.schema.names:
            series.update({f: v for f, v in zip(rb.column("frame").to_pylist(), rb.column("Scalars:scalars").to_pylist())
                           if v})
    assert len(series) == len(lines)
    f = sorted(lines)[20]
    assert np.allclose(series[f], [lines[f]["arm"]["joint_angles_rad"][j] for j in ("base_yaw", "pitch1", "pitch2",
                                                                                     "pitch3")], atol=1e-6)
