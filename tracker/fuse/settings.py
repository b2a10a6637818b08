"""The fusion stage's settings: the `fusion` block of a config file, validated into the frozen
type that fusion (tracker/fuse/fusion.py, nview_compiled.py) and the Tracker read. The
compiled kernel reads the numeric fields as floats (nview_compiled.kernel_params)."""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

Method = Literal["nview", "pairwise_centroid"]
METHODS: tuple[str, ...] = get_args(Method)

# Real rigs' residuals are heavy-tailed (calibration error that varies over the image, motion
# between free-running exposures): on caliscope-4cam chi2/dof has p90 6.9 where a Gaussian of
# the learnt scale gives 2.1, and a test on that scale (tail 1) dropped 15% of the views and
# took the board-distance error from 0.86 (DLT) to 1.40 mm RMS. The test's null is therefore a
# Gaussian of DEFAULT_TAIL times each view's scale. Measured (tests/test_noise_model.py,
# test_real_rigs.py): tail 2 keeps caliscope at 0.82 mm and rejects a whole tag 5 px off with
# four cameras; tail 3 (0.74 mm there) lets that outlier in.
DEFAULT_TAIL = 2.0


class FusionSettings(BaseModel):
    """gate_px: a view whose reprojection residual exceeds this is an outlier (pixels).
    min_ray_angle_deg: camera pairs whose rays meet at less than this are degenerate.
    max_position_sigma_m: an estimate whose largest standard deviation exceeds this is not
    reported (metres). use_corners: nview fits the tag square to its corners."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Method = "nview"
    gate_px: float = Field(default=3.0, gt=0)
    min_ray_angle_deg: float = Field(default=2.0, ge=0)
    max_position_sigma_m: float = Field(default=0.05, gt=0)
    use_corners: bool = True
    robust_f_scale_px: float = Field(default=1.0, gt=0, description="the Huber threshold of gate threshold (px)")
    gate: Literal["chi2", "threshold"] = Field(
        default="chi2", description="chi2: each view judged against its camera's residual scale (rig file "
        "residual_scale_px, then learnt while measuring; tracker/fuse/noise.py, stat_gate.py) and dropped only when "
        "the others agree significantly better without it, Huber at robust_k sigma of each view; threshold: every "
        "view within gate_px (the older rule)")
    false_rejection_rate: float = Field(default=1e-3, gt=0, lt=1, description="chi2 gate: the probability that a "
                                        "good point loses a view")
    gate_tail: float = Field(default=DEFAULT_TAIL, gt=0, description="chi2 gate: the test is on residuals / "
                             "(gate_tail x sigma) (stat_gate.py)")
    # chosen on the realistic simulator (2.5 cost the 4-camera accuracy, 5 the rejection of a
    # corner 5 px off)
    robust_k: float = Field(default=4.5, gt=0, description="chi2 gate: Huber at robust_k sigma of each corner")
    allow_mono: bool = True
    # AprilTag corners on sharp images are ~0.1 px, 0.3 px keeps 2-view covariances honest; the
    # residuals raise it when they show more
    pixel_sigma_px: float = Field(default=0.3, gt=0, description="gate threshold: pixel noise the covariances assume "
                                  "at least; gate chi2: a camera's residual scale when the rig file gives none")
    mono_prior: bool = Field(default=True, description="a one-view (mono) estimate also uses the joint's recent "
                             "multi-view track (position, velocity) for the depth one view measures poorly")
    calibration_check_px: float = Field(default=0.15, gt=0, description="camera pairs whose tag centres, triangulated "
                                        "from the pair alone, reproject worse than this (median px) and than 4x the "
                                        "best pair disagree; a camera in no agreeing pair is calibration suspect")
    compiled: bool = Field(default=True, description="nview with gate chi2 and the corners runs as one compiled call "
                           "per frame set (numba, tracker/fuse/nview_kernel.py); false: the numpy path, the same maths "
                           "(its reference, kept for comparison)")
    # Off: on the realistic simulator (3 cameras, a whole tag 5 px off) it turned p96 15.5 ->
    # 0.86 mm with gate_tail 1 but made the default tail 2 worse (median 0.89 -> 3.1 mm): there
    # the 5 px view passes with all three, and the prediction (8-24 mm off) is no guide
    track_tiebreak: bool = Field(default=False, description="nview's chi2 gate: among passing view subsets of one "
                                 "size, the one whose point is nearest the joint's track prediction (the Tracker "
                                 "passes the predictions; experimental: helps only where the gate already rejects "
                                 "the full set)")
