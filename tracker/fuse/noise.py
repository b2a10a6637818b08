"""The rig's noise model: how far a good view of each camera is from where the fused point
projects, in pixels, so that gating, the robust loss and the covariances judge every
residual against that camera's own noise instead of a threshold tuned on clean renders.

A view of a tag's centre in camera c is modelled as off by independent Gaussian noise of
standard deviation (px, per image axis)

    sigma_v^2 = s_c^2 + sigma_corner(L)^2 / n_corners + sigma_align^2

- s_c, the camera's residual scale: what its calibration leaves (pose, focal length and
  distortion residue move the whole tag's image by the same fraction of a pixel) plus the
  detector's noise at the sizes it usually sees. It comes from the rig file's
  `residual_scale_px` when given, else from the calibration's `reprojection_error_px`
  (an RMS of 2-D distances, so / sqrt 2 per axis), else `prior_px`; while measuring, the
  running estimate from the residuals of accepted views takes over (RunningNoise).
- sigma_corner(L): one corner's detection noise for a tag whose image side is L pixels
  (edge fits over fewer pixels are noisier: ~1 / sqrt(L)), averaged over the n_corners
  that make the centre (4 for a tag, 1 for a board corner).
- sigma_align: what bringing a view to another instant added (tracker/align/timeline.py).

The square fit weights each corner by sigma^2 = s_c^2 + sigma_corner(L)^2 + sigma_align^2
(the weights only: they fix the fit's point). Its covariance counts s_c as what it mostly
is, a shift common to the view's four corners (a calibration error moves a tag's image as a
whole: on the realistic simulator 0.17-0.29 px per axis at the tags, varying 0.02 px over a
tag), and the rest, raised by what the fit's residuals show beyond it, as independent per
corner: the full s_c^2 on the centre, not a quarter (square_fit.fit_tag_squares' sandwich).
Over eight calibration-error draws (tests/test_covariance_honesty.py) a quarter left the
covariances over-confident (pooled median normalised error 1.87 / 2.08 with 3 / 4 cameras,
honest 1.54; p96 7.8 / 6.0); now 0.97 / 1.11 (p96 4.2 / 3.4), and over 40 draws 2.14 /
2.33 -> 1.11 / 1.20 (p96 7.9 / 5.9 -> 4.2 / 3.5). With each camera's true calibration
shift at the tags as its scale, 40 draws give 1.35 / 1.47, p96 2.93 / 2.91 (8 draws: 1.12
/ 1.30; a quarter there 2.04 / 2.31): the model is near honest, and what is left is the
learnt scale, some cameras' ~1.5x their true shift and, in the draws with the largest
errors, under it (errors the residuals do not show). Where s_c is not calibration error
(ideal renders, true rig: the detector's noise beyond sigma_corner; or the prior, a guess)
the covariances are cautious (four-camera scene, 3 cameras: median 0.79 -> 0.66).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

CORNER_SIGMA_PX = 0.05  # one corner's detection noise at REF_SIDE_PX, sharp image (rendered, measured)
REF_SIDE_PX = 40.0
FLOOR_PX = 0.02  # no camera's scale is believed below this (texel and interpolation rounding)
LN2 = float(np.log(2.0))  # a chi-square with 2 dof has median 2 ln 2


@dataclass(frozen=True)
class NoiseModel:
    """scale_px: camera name -> residual scale s_c (px, per axis); cameras not listed use
    prior_px. corner_sigma_px: one corner's detection noise at a REF_SIDE_PX tag."""

    scale_px: Mapping[str, float] = field(default_factory=dict)
    prior_px: float = 0.3
    corner_sigma_px: float = CORNER_SIGMA_PX
    floor_px: float = FLOOR_PX

    def __post_init__(self) -> None:
        for name, s in dict(self.scale_px).items():
            if not np.isfinite(s) or s <= 0:
                raise ValueError(f"noise model: camera {name!r} residual_scale_px must be a positive number of pixels, "
                                 f"got {s}")
        if not self.prior_px > 0:
            raise ValueError(f"noise model: prior_px must be positive, got {self.prior_px}")

    @classmethod
    def from_cameras(cls, cameras: Mapping, pixel_sigma_px: float = 0.3) -> NoiseModel:
        """The scales a rig gives: each camera's residual_scale_px, else its calibration's
        reprojection RMS / sqrt(2), else a prior from pixel_sigma_px, the per-corner noise
        fusion assumes when nothing is known (a tag's centre: half of it)."""
        prior_px = pixel_sigma_px / 2.0
        out = {}
        for name, cam in cameras.items():
            s = getattr(cam, "residual_scale_px", None)
            if s is None and cam.reprojection_error_px is not None and cam.reprojection_error_px > 0:
                s = cam.reprojection_error_px / np.sqrt(2.0)
            if s is not None:
                out[name] = max(float(s), FLOOR_PX)
        return cls(out, prior_px)

    def camera_scales(self, names) -> np.ndarray:
        """(V,) s_c of the named cameras, px."""
        return np.array([max(self.scale_px.get(n, self.prior_px), self.floor_px) for n in names], dtype=np.float64)

    def corner_sigma(self, side_px: np.ndarray) -> np.ndarray:
        """One corner's detection noise (px) for tags of image side side_px (any shape)."""
        return self.corner_sigma_px * np.sqrt(REF_SIDE_PX / np.maximum(np.asarray(side_px, dtype=np.float64), 4.0))


def pooled_scale(scale_px: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """scale_px (B, V) each view's camera scale s_c; kept (B, V) bool -> (B,) px: the median
    of each row's kept views (of all its views where none is kept), the one scale that the
    square fit's weights and covariance and the point fits give every view. Pooled, so that
    the weights differ by tag size and alignment only: with 3-4 cameras the residuals cannot
    tell which camera's calibration is off, and weights learnt per camera were measured to
    cost accuracy. nview_kernel._median_used is this, compiled (tests/test_pooled_scale.py)."""
    kept = kept | ~kept.any(axis=1, keepdims=True)
    sv, n = np.sort(np.where(kept, scale_px, np.inf), axis=1), kept.sum(axis=1)
    rows = np.arange(len(sv))
    return (sv[rows, (n - 1) // 2] + sv[rows, n // 2]) / 2


def tag_side_px(corners_uv: np.ndarray) -> np.ndarray:
    """corners_uv (..., 4, 2) -> (...,) the mean edge length of each tag's image, px."""
    d = corners_uv - corners_uv[..., [3, 0, 1, 2], :]
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2).mean(axis=-1)


class RunningNoise:
    """Each camera's residual scale, learnt while measuring: from the centre residuals of
    its accepted views (2-D distances to the fused point's projection, px), each corrected
    for the leverage of its fit and for the parts of sigma_v that are not the camera's own,
    over the last `window` views. The estimate is a median (robust: the gate truncates the
    tail, the median barely moves), and it stays within [scale / max_ratio, scale x
    max_ratio] of the rig file's figure where there is one, so that a drifting camera is
    down-weighted but cannot talk the gate into accepting anything. Thread-safe."""

    def __init__(self, initial: NoiseModel, window: int = 600, min_views: int = 20, max_ratio: float = 4.0,
                 cameras: tuple[str, ...] = ()):
        self.initial = initial
        self.cameras = tuple(cameras)  # shown by scales_px even before a figure (the prior)
        self.window = window
        self.min_views = min_views
        self.max_ratio = max_ratio
        self._res: dict[str, deque] = {}
        self._lock = threading.Lock()
        self._model = initial
        self._since = 0
        self._every = 10

    def model(self) -> NoiseModel:
        return self._model

    def add(self, name: str, residual_px: float, n_views: int, other_var_px2: float, n_params: int = 3) -> None:
        """One accepted view: its centre residual (px), how many views the fit had, and the
        variance (px^2) of the model's parts that are not s_c (detection, alignment)."""
        self._add([(name, residual_px, n_views, other_var_px2)], n_params)

    def _add(self, views, n_params: int = 3) -> None:
        with self._lock:
            for name, residual_px, n_views, other_var_px2 in views:
                if not np.isfinite(residual_px) or n_views < 2:
                    continue
                # r^2 ~ sigma^2 (1 - h) chi2(2), whose median is 2 ln2 sigma^2 (1 - h); h = n_params / 2V
                keep = max(1.0 - n_params / (2.0 * n_views), 0.1)
                d = self._res.get(name)
                if d is None:
                    d = self._res[name] = deque(maxlen=self.window)
                d.append(residual_px**2 / (2.0 * LN2 * keep) - other_var_px2)
                self._since += 1
            # the medians are refreshed every 10 views while a camera is still learning, then every
            # 30 views per camera (every frame set of 6 cameras x 6 joints, 6 medians of 600, was
            # 0.4 ms of a 3 ms set; a median over 600 views does not move in 30)
            if self._since >= self._every:
                self._refresh()

    def _refresh(self) -> None:
        self._since = 0
        learnt = all(len(d) >= self.min_views for d in self._res.values())
        self._every = 30 * max(len(self._res), 1) if learnt else 10
        scales = dict(self.initial.scale_px)
        for name, d in self._res.items():
            if len(d) < self.min_views:
                continue
            s = float(np.sqrt(max(np.median(np.fromiter(d, np.float64, len(d))), 0.0)))
            base = self.initial.scale_px.get(name)
            if base is not None:
                s = min(max(s, base / self.max_ratio), base * self.max_ratio)
            else:  # no figure in the rig file: bounded by the prior's
                s = min(s, self.initial.prior_px * self.max_ratio)
            scales[name] = max(s, self.initial.floor_px)
        self._model = NoiseModel(scales, self.initial.prior_px, self.initial.corner_sigma_px, self.initial.floor_px)

    def add_estimates(self, estimates) -> None:
        """The accepted views of one frame set's estimates (JointEstimate.view_noise_px)."""
        views = [(name, r, len(e.view_noise_px), other) for e in estimates if e.view_noise_px
                 for name, (r, other) in e.view_noise_px.items()]
        if views:
            self._add(views)

    def scales_px(self) -> dict[str, float]:
        """camera -> current residual scale (px): every camera given, and any with a figure."""
        names = list(dict.fromkeys([*self.cameras, *self._model.scale_px]))
        return {n: round(float(s), 4) for n, s in zip(names, self._model.camera_scales(names))}
