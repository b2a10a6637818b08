"""The public API (tracker/__init__.py): raw pixels triangulated through a rig, and README's
Python example run as a doctest on a simulated data set."""

import doctest
import re
from pathlib import Path

import numpy as np
import pytest

import tracker

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def points(nominal_dataset):
    """The true rig, 400 points in the arm's volume and their pixels with 0.3 px of noise; a
    quarter of them not seen by cam2, five seen by cam0 alone."""
    rig = tracker.read_rig(nominal_dataset / "rig_true.yaml")
    rng = np.random.default_rng(1)
    n = 400
    X = rng.uniform([-0.3, 0.0, 0.0], [0.3, 0.5, 0.6], (n, 3))
    px = {c.name: c.project(X) + rng.normal(0.0, 0.3, (n, 2)) for c in rig}
    px["cam2"][: n // 4] = np.nan
    px["cam1"][:5] = px["cam2"][:5] = np.nan
    return rig, X, px


def test_every_name_of_the_api_imports():
    for name in tracker.__all__:
        assert getattr(tracker, name) is not None, name
    with pytest.raises(AttributeError):
        tracker.no_such_name  # noqa: B018


def test_rig_triangulates_raw_pixels_to_the_truth(points):
    rig, X, px = points
    for method in ("nview", "dlt"):
        P = rig.triangulate(px, method)
        assert P.shape == X.shape and np.isnan(P[:5]).all()  # one view: no point
        e_mm = 1e3 * np.linalg.norm(P[5:] - X[5:], axis=1)
        # measured (both methods, 395 points): median 0.67 mm, p96 1.50 mm
        assert np.median(e_mm) < 1.3 and np.percentile(e_mm, 96) < 3.0, (method, np.median(e_mm))
    P, C = tracker.triangulate_pixels(rig.cameras, px)
    d = (P - X)[5:]
    chi2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(C[5:]), d)
    assert 0.6 < chi2.mean() / 3 < 1.4, chi2.mean() / 3  # the covariance is honest: measured 0.89


def test_nview_leaves_out_a_view_that_disagrees(points):
    rig, X, px = points
    bad = np.arange(100, 150)  # seen by all three cameras; cam1 8 px off
    px = {c: p.copy() for c, p in px.items()}
    px["cam1"][bad] += 8.0
    e_mm = {m: 1e3 * np.linalg.norm(rig.triangulate(px, m)[bad] - X[bad], axis=1) for m in ("nview", "dlt")}
    # measured: nview median 0.81 mm (max 1.52), DLT 7.15 mm
    assert np.median(e_mm["nview"]) < 1.6 and np.median(e_mm["dlt"]) > 5.0, {m: np.median(e) for m, e in e_mm.items()}


def test_bad_points_name_the_camera_and_what_was_expected(points):
    rig, X, px = points
    with pytest.raises(KeyError, match="no camera 'cam9'"):
        rig.triangulate({**px, "cam9": px["cam0"]})
    with pytest.raises(ValueError, match=r"points_by_camera\['cam0'\]: expected \(N, 2\) pixels"):
        rig.triangulate({**px, "cam0": np.zeros((4, 3))})
    with pytest.raises(ValueError, match="the same N points"):
        rig.triangulate({**px, "cam0": px["cam0"][:10]})
    with pytest.raises(ValueError, match="method: expected one of"):
        rig.triangulate(px, "svd")


def test_readme_python_example_runs(nominal_dataset, tmp_path, monkeypatch):
    """README's "From Python" block, as a doctest, in a folder where ds/ is a simulated data set."""
    text = (REPO / "README.md").read_text()
    block = re.search(r"## From Python.*?```python\n(.*?)```", text, re.S).group(1)
    (tmp_path / "ds").symlink_to(nominal_dataset)
    monkeypatch.chdir(tmp_path)
    test = doctest.DocTestParser().get_doctest(block, {}, "README.md", "README.md", 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    out: list[str] = []
    runner.run(test, out=out.append)
    assert runner.failures == 0 and runner.tries >= 8, "".join(out)
