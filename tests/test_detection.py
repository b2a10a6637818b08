"""The detector boundary: real photographs against the AprilTag library's own expectations,
and the pixel convention measured on rendered tags with exact truth."""

import re

import cv2
import numpy as np
import pytest

from tracker.detect.detector import APRILTAG_TO_OPENCV_PX, TagDetector
from tracker.detect.settings import DetectorSettings
from tracker.geometry.transforms import (
    make_transform,
    tag_corners_local,
    transform_points,
)
from tracker.sim.render import finish_image, render_ideal
from tracker.sim.scene import SimWorld, tag_quad
from tracker.sim.settings import default_sim_settings


def read_expected(path):
    out = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        tag_id = int(line.split(",")[0])
        pts = [tuple(map(float, m)) for m in re.findall(r"\(([-\d.]+) ([-\d.]+)\)", line)]
        out.append((tag_id, np.array(pts)))
    return out


def test_real_photos_match_apriltag_reference(shared_data):
    det = TagDetector(DetectorSettings(quad_decimate=1.0, refine_edges=False, min_decision_margin=0, max_hamming=2))
    photos = sorted((shared_data / "apriltag-photos").glob("*.jpg"))
    assert len(photos) == 3
    expected_total, matched = 0, 0
    for jpg in photos:
        expected = read_expected(jpg.with_suffix(".txt"))
        expected_total += len(expected)
        img = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
        dets = det.detect(img)
        for tag_id, corners in expected:
            best = None
            for d in dets:
                raw = d.corners_px - APRILTAG_TO_OPENCV_PX  # undo our convention fix
                err = np.abs(raw - corners).max()
                if d.tag_id == tag_id and (best is None or err < best):
                    best = err
            if best is not None and best < 0.2:  # every corner, in the same order
                matched += 1
    assert expected_total == 47
    assert matched >= 46


def test_pixel_convention_offset_is_pinned():
    # the size of our correction: AprilTag's pixel centres are at +0.5
    assert APRILTAG_TO_OPENCV_PX == -0.5


def test_corner_order_of_an_upright_tag():
    # an upright tag seen head-on: corners come back bottom-left, bottom-right, top-right, top-left
    from tracker.geometry.camera import Intrinsics

    K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    T = make_transform(np.diag([1.0, -1.0, -1.0]), [0, 0, 1.0])  # tag facing the camera, y up
    img = render_ideal([tag_quad(5, 0.2, T)], K, np.eye(3), np.zeros(3), (640, 480), background_dn=200)
    d = TagDetector().detect(finish_image(img, None, 0, 0, np.random.default_rng(0)))
    assert [x.tag_id for x in d] == [5]
    c = d[0].corners_px
    assert c[0][0] < c[1][0] and c[0][1] > c[3][1]  # bl left of br, and below tl
    assert c[2][0] > c[3][0] and c[2][1] < c[1][1]  # tr right of tl, and above br
    Intrinsics(K, [], (640, 480))


@pytest.mark.parametrize("refine_edges", [True])
def test_detector_corner_bias_on_rendered_tags_is_removed(refine_edges):
    """With the -0.5 px fix the mean corner error on rendered truth is below 0.03 px per axis
    and the per-corner RMS below 0.12 px; without it the mean would be 0.5 px."""
    sim = default_sim_settings(frames=30)
    world = SimWorld(sim)
    det = TagDetector(DetectorSettings(refine_edges=refine_edges, min_decision_margin=0))
    rng = np.random.default_rng(0)
    sizes = {t.id: t.size_m for t in sim.world_tags} | {j.tag_id: j.size_m for j in sim.joints}
    errs, radial = [], []
    for f in range(0, 30, 5):
        Ts = {t.id: np.array(t.T_world_tag) for t in sim.world_tags} | world.truth(f).T_world_tags
        for cam in world.rig:
            ideal = render_ideal(world.quads(f, cam.name), cam.K, cam.R, cam.t, cam.image_size, ss=sim.supersample)
            img = finish_image(ideal, None, sim.blur_sigma_px, sim.noise_sigma_dn, rng)
            for d in det.detect(img, cam.name, f):
                h = cam.K @ (cam.R @ transform_points(Ts[d.tag_id], tag_corners_local(sizes[d.tag_id])).T + cam.t[:, None])
                true = (h[:2] / h[2]).T
                errs.append(d.corners_px - true)
                u = (true - true.mean(0)) / np.linalg.norm(true - true.mean(0), axis=1, keepdims=True)
                radial.extend(((d.corners_px - true) * u).sum(1))
    e = np.array(errs).reshape(-1, 2)
    assert len(errs) >= 60
    assert np.all(np.abs(e.mean(axis=0)) < 0.03), e.mean(axis=0)
    assert np.sqrt((e**2).mean()) < 0.12
    assert abs(np.mean(radial)) < 0.04  # no shrink or growth of the square (mono depth)


def test_detector_frees_its_c_objects_in_a_safe_order():
    import gc

    for _ in range(50):
        d = TagDetector()
        d.detect(np.zeros((64, 64), np.uint8))
        d.close()
        assert d._det.tag_detector_ptr is None and d._det.tag_families == {}
        d.close()  # idempotent; pupil-apriltags' own __del__ is disarmed
    gc.collect()
