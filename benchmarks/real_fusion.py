"""nview's single points against plain DLT on the two real recordings of the shared data
(caliscope-4cam's xy.csv, and the footage's own board corners through the rig ArmTrack
calibrates from it and through caliscope's), each whole and in halves (by instant): the
view gate's and the point fit's options, board-distance RMS (mm). Writes the `real_fusion`
section of benchmarks/results.md.

    python benchmarks/real_fusion.py

Options that are not nview_points settings (the covariance condition on a drop, robust
weights instead of drops) are written here as point functions of nview_points' signature.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.fuse.observations import triangulate_observations  # noqa: E402
from tracker.fuse.points import (  # noqa: E402
    dlt_of_kept, dlt_points, information, lateral_px_per_m, nview_points)
from tracker.fuse.stat_gate import weighted_dlt  # noqa: E402
from tracker.geometry.triangulation import residuals_jacobian  # noqa: E402
from tracker.offline.real_points import board_distance_errors, read_caliscope  # noqa: E402

SHARED = Path(os.environ.get("ARMTRACK_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"


def refused_drops(rule: str, value: float):
    """nview_points with every drop of the plain gate (tail 2, no clean test) kept only where
    a condition holds, else all views; the point the DLT of the kept. rule "sd": the largest
    standard deviation of the rest's point (noise-model covariance) <= value x all views';
    "mse": the shift the drop makes, squared, exceeds the variance it adds (trace of the
    covariances at value x sigma): drop only where the bias it removes is larger."""
    def fuse(Ms, uvs, sigma_px, gate="chi2", **_):
        X, cov, used = nview_points(Ms, uvs, sigma_px, gate=gate, clean_tail=None)
        V = used.shape[1]
        rows = np.flatnonzero((used.sum(axis=1) >= 2) & (used.sum(axis=1) < V))
        if rows.size:
            M, u, k = Ms[rows], uvs[rows], used[rows]
            X_all, X_kept = np.nan_to_num(dlt_points(M, u)), np.nan_to_num(X[rows])
            s = sigma_px[rows] * (value if rule == "mse" else 1.0)
            c_all = np.linalg.pinv(information(M, X_kept if rule == "mse" else X_all, s, np.ones_like(k)))
            c_kept = np.linalg.pinv(information(M, X_kept, s, k))
            if rule == "sd":
                refuse = np.linalg.eigvalsh(c_kept)[:, -1] > value**2 * np.linalg.eigvalsh(c_all)[:, -1]
            else:
                refuse = np.sum((X_all - X_kept) ** 2, axis=1) <= np.trace(c_kept - c_all, axis1=1, axis2=2)
            used[rows[refuse]] = True
            X = dlt_of_kept(Ms, uvs, used)
        return X, cov, used
    return fuse


def robust_all_views(kind: str, k: float, weights: str = "pixel", start: str = "dlt"):
    """No drops: every view, IRLS from the DLT point with robust weights (Huber or Cauchy at
    k sigma, sigma the views' pooled scale). weights "pixel": each view's pixel residual
    counts alike (a reprojection fit); "metric": divided by its pixels per metre at the
    point (~ f / depth: the DLT's own weighting, near enough); "dlt": the robust weights on
    the DLT's rows themselves (Huber-reweighted DLT, plain DLT where every view is within k)."""
    def fuse(Ms, uvs, sigma_px, gate="chi2", **_):
        B, V = uvs.shape[:2]
        pooled = np.broadcast_to(np.median(sigma_px, axis=1, keepdims=True), sigma_px.shape)
        X = dlt_points(Ms, uvs)
        s = pooled
        if weights == "metric":
            lat = lateral_px_per_m(Ms, np.nan_to_num(X))
            s = lat / np.median(lat, axis=1, keepdims=True) * pooled
        for _ in range(20):
            h = np.einsum("bvij,bj->bvi", Ms[..., :3], X) + Ms[..., 3]
            r = h[..., :2] / h[..., 2:3] - uvs
            d = np.linalg.norm(r, axis=2) / s
            w = np.where(d > k, k / np.maximum(d, 1e-12), 1.0) if kind == "huber" else 1.0 / (1.0 + (d / k) ** 2)
            if weights == "dlt":
                Xn = weighted_dlt(Ms, uvs, 1.0 / np.sqrt(w))
            else:
                _, J = residuals_jacobian(Ms, uvs, X)
                W = w / s**2
                A = np.einsum("bv,bvki,bvkj->bij", W, J, J)
                g = np.einsum("bv,bvki,bvk->bi", W, J, r)
                Xn = X - np.linalg.solve(A, g[..., None])[..., 0]
            Xn = np.where(np.isfinite(Xn), Xn, X)
            done = np.max(np.abs(Xn - X)) < 1e-10
            X = Xn
            if done:
                break
        return X, np.tile(np.eye(3), (B, 1, 1)), np.ones((B, V), bool)
    return fuse


CHOICES = """Which settings were chosen on which recording (each checked on the other):

- the point as the plain DLT of the kept views, chosen on the footage (every fit of the pixel residuals measured, with
  the gate or without, lost to DLT on its 1st half through both rigs; the metric-weighted fit, near the DLT's own
  weighting, tied or lost by < 0.005 mm), checked on xy.csv (no worse than DLT on either half; the pixel-weighted fits
  win there, and lose on the footage: the trap of a default chosen on one recording);
- the gate's tail 2 (chosen on xy.csv by an earlier session), checked on the footage;
- a drop kept only where the views left pass at their own noise (1 s) and no other subset of as many views does: the
  rules come from the two failures seen (footage: two views disagreeing with the rest, dropping either a guess; xy.csv:
  a corner of three views whose pair left could not tell which view was off, 11 mm from the board against DLT's 3.7);
  1 s is the learnt scale itself, not tuned, and both recordings bound it (1.5 s loses on the footage, 0.75 s gives
  back most of xy.csv's gain). With them: no worse than DLT on every half through our rig, xy.csv 2nd half 0.867 mm;
  through caliscope's rig the footage's 2nd half is not met (one corner, two views disagreeing);
- not chosen: a metric part of the gate's noise (motion 0.75 mm mends the footage but lets a whole tag 5 px off in
  with four cameras on the simulator), the covariance conditions on a drop (they refuse the simulator's genuine
  outliers: with four cameras around the volume, dropping one raises the largest standard deviation more than 1.5-2x),
  the shift-against-variance condition (no better than every drop on the footage), robust weights instead of drops
  (lose to DLT on the footage or on xy.csv).
"""


def options() -> list[tuple[str, dict]]:
    """(label, triangulate_observations keywords) of every option measured."""
    before = dict(fit="huber", clean_tail=None)
    out = [("nview before (gate tail 2, Huber fit of the pixel residuals)", before),
           ("  same, no drops (Huber fit over all views)", dict(before, tail=1e9)),
           ("  pixel least squares over all views", dict(before, tail=1e9, robust_k=1e9)),
           ("robust weights, all views: Huber 4.5 s, pixel", dict(fuse=robust_all_views("huber", 4.5))),
           ("robust weights, all views: Cauchy 4 s, pixel", dict(fuse=robust_all_views("cauchy", 4.0))),
           ("robust weights, all views: Huber 4.5 s, metric (f / depth)",
            dict(fuse=robust_all_views("huber", 4.5, "metric"))),
           ("robust weights, all views: Huber-reweighted DLT 4.5 s", dict(fuse=robust_all_views("huber", 4.5, "dlt"))),
           ("robust weights, all views: Huber-reweighted DLT 3 s", dict(fuse=robust_all_views("huber", 3.0, "dlt")))]
    for tail in (1.5, 2.0, 3.0):
        out.append((f"gate tail {tail:g}, every drop, DLT of kept", dict(tail=tail, clean_tail=None)))
    for rho in (2.0, 1.5):
        out.append((f"gate tail 2, drop only if sd(rest) <= {rho:g} sd(all), DLT of kept",
                    dict(fuse=refused_drops("sd", rho))))
    out.append(("gate tail 2, drop only if shift^2 > variance added (at 2 s), DLT of kept",
                dict(fuse=refused_drops("mse", 2.0))))
    for m in (0.5, 0.75, 1.0):
        out.append((f"gate tail 2, motion {m:g} mm, every drop, DLT of kept", dict(motion_m=m * 1e-3, clean_tail=None)))
    for c in (1.5, 1.0, 0.75):
        out.append((f"gate tail 2, drop only if the rest pass at {c:g} s, DLT of kept", dict(clean_tail=c, unique=False)))
    for c in (1.5, 1.0, 0.75):
        now = " (the default now)" if c == 1.0 else ""
        out.append((f"gate tail 2, drop only if the rest and no other subset pass at {c:g} s, DLT of kept{now}",
                    dict(clean_tail=c)))
    return out


SIM_OPTIONS = ("nview before (gate tail 2, Huber fit of the pixel residuals)", "gate tail 2, every drop, DLT of kept",
               "gate tail 2, drop only if sd(rest) <= 1.5 sd(all), DLT of kept",
               "gate tail 2, drop only if shift^2 > variance added (at 2 s), DLT of kept",
               "gate tail 2, motion 0.75 mm, every drop, DLT of kept",
               "gate tail 2, drop only if the rest pass at 1 s, DLT of kept",
               "gate tail 2, drop only if the rest and no other subset pass at 1 s, DLT of kept (the default now)")


def sim_rows(opts: dict[str, dict]) -> list[list]:
    """The realistic simulator (four cameras at 1.7 m, 24 sets; and three of them), tag centres
    as single points, clean and with one genuine outlier view per joint and set: p96 of the
    error against the truth (mm), plain DLT and the options named in SIM_OPTIONS."""
    from tracker.sim.evaluate import centre_observations, four_camera_scene
    from tracker.sim.realism import knocked, spoilt_views

    world, rig, sets = four_camera_scene(24, realistic=True)
    rows = []
    for k in (4, 3):
        names = rig.names[:k]
        for kind in ("clean", "5px_tag", "wrong_place", "knocked 1 deg"):
            sub = (knocked(rig, names[-1], 1.0) if kind.startswith("knocked") else rig).subset(names)
            spoilt = sets if kind in ("clean", "knocked 1 deg") else spoilt_views(sets, kind, names, seed=k)
            obs, truth = centre_observations(world, spoilt, names)
            row = [k, kind]
            for m, kw in [("dlt", {})] + [("nview", opts[o]) for o in SIM_OPTIONS]:
                pts = triangulate_observations(sub.cameras, obs, m, **kw)[0]
                row.append(f"{1e3 * np.percentile([np.linalg.norm(pts[q] - truth[q]) for q in pts], 96):.2f}")
            rows.append(row)
    return rows


def halves(obs: dict) -> dict[str, dict]:
    keys = sorted(obs)
    mid = keys[len(keys) // 2][0]
    return {"1st half": {k: v for k, v in obs.items() if k[0] < mid},
            "2nd half": {k: v for k, v in obs.items() if k[0] >= mid}, "whole": obs}


def recordings() -> dict[str, tuple]:
    out = {}
    d = SHARED / "caliscope-4cam"
    out["xy.csv"] = read_caliscope(d)
    from calibration.dataset import load_intrinsics_dir
    from calibration.wave import observations_by_moment
    from calibration.wave_calibration import calibrate_wave
    from tracker.io.rig import read_rig
    from tracker.io.scene import read_scene

    ds = d / "footage"
    sc = read_scene(ds / "scene.json")
    r = calibrate_wave(ds, sc, load_intrinsics_dir(ds / "intrinsics", sc.cameras), progress=False)
    obs, board = observations_by_moment(r.moments)
    out["footage, our rig"] = (r.rig, obs, board)
    out["footage, caliscope's rig"] = (read_rig(ds / "caliscope_rig.yaml"), obs, board)
    return out


def rms_mm(pts, board) -> float:
    e, _ = board_distance_errors(pts, board)
    return float(np.sqrt(np.mean(e**2))) * 1e3


def main() -> None:
    t0 = time.time()
    recs = recordings()
    cols = [(name, h) for name in recs for h in ("1st half", "2nd half", "whole")]
    parts = {name: halves(obs) for name, (_, obs, _) in recs.items()}
    dlt = {(n, h): rms_mm(triangulate_observations(recs[n][0].cameras, parts[n][h], "dlt")[0], recs[n][2]) for n, h in cols}
    rows = [["plain DLT", *(f"{dlt[c]:.3f}" for c in cols)]]
    for label, kw in options():
        vals = []
        for n, h in cols:
            v = rms_mm(triangulate_observations(recs[n][0].cameras, parts[n][h], "nview", **kw)[0], recs[n][2])
            vals.append(f"{v:.3f}" + (" (worse)" if round(v, 4) > round(dlt[n, h], 4) else ""))
        rows.append([label, *vals])
        print(label, vals, flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parent).stdout.strip()
    header = ["option", *(f"{n}: {h}" for n, h in cols)]
    body = (f"## Real recordings: nview's view gate and point fit against plain DLT (benchmarks/real_fusion.py)\n\n"
            f"Commit {commit}; machine: {machine_info()}. Board-distance RMS (mm) over every pair of corners of one "
            "instant, nview's noise learnt per run as real_points does (each half alone). '(worse)': above plain DLT "
            "at 0.1 um. 'motion': the metric part of the gate's noise (tracker/fuse/points.py); 'sd': the largest "
            "standard deviation of the point's noise-model covariance; 'the rest pass at c s': the drop kept only where "
            "the views left pass the chi2 test at c x their noise, else all views. " + f"Total {time.time() - t0:.0f} s.\n\n"
            + md_table(header, rows) + "\n\n" + CHOICES)
    opts = dict(options())
    body += ("\n### The same options on the realistic simulator (tag centres as single points)\n\n"
             "p96 of the error against the truth (mm); one genuine outlier view per joint and frame set (a camera "
             "knocked: every set). Three cameras, a whole tag 5 px off, is not met by any gate (two views left "
             "cannot say which is wrong).\n\n"
             + md_table(["cameras", "data", "plain DLT", *SIM_OPTIONS], sim_rows(opts)) + "\n")
    print(body)
    write_section("real_fusion", body)


if __name__ == "__main__":
    main()
