"""Second look for a wanted tag that is missing where it was predicted, and why tags are missed.

A tag the normal detection missed (dim light, motion blur: its decision margin fell under the
threshold, or its quad was not found) is searched for again in a small box around where it
was predicted (its own track in this camera, or, offline, the other cameras' fused position
projected into this one) with settings that recover weak tags: full resolution, stronger
decode sharpening, a low margin threshold and a little quad smoothing against noise. Only a
tag of the wanted id found within ``max_offset_px`` of the prediction is used; one further
off is counted (``far_rejections``) and dropped: a weak detection far from where the track
and the other cameras put the tag is more likely wrong than the track.

Diagnostics: for each tag, its size (edge, px), decision margin, contrast (grey levels) and
blur (Gaussian sigma, px, from its sharpest edge), and for a missing one the likely reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tracker.datatypes import TagDetection
from tracker.detect.detector import LIBRARY_MIN_WHITE_BLACK_DIFF, TagDetector, tag_contrast_dn
from tracker.detect.settings import DetectorSettings

RESCUE_SHARPENING = 2.0
RESCUE_MARGIN = 5.0
RESCUE_QUAD_SIGMA = 0.8
MIN_TAG_EDGE_PX = 14.0  # smaller than this, 36h11's cells are < 2 px: too small to decode
MIN_CONTRAST_DN = 30.0  # white - black under this: too dark
MAX_BLUR_SIGMA_PX = 2.5  # edges softer than this: too blurred
SQRT_2PI = float(np.sqrt(2 * np.pi))


def rescue_settings(s: DetectorSettings) -> DetectorSettings:
    return s.model_copy(update=dict(quad_decimate=1.0, decode_sharpening=max(s.decode_sharpening, RESCUE_SHARPENING),
                                    min_decision_margin=min(s.min_decision_margin, RESCUE_MARGIN),
                                    adaptive_margin=False, quad_sigma=max(s.quad_sigma, RESCUE_QUAD_SIGMA)))


def blur_sigma_px(gray: np.ndarray, box: tuple[int, int, int, int], contrast_dn: float) -> float:
    """Gaussian blur sigma (px) of the patch's sharpest edges: a step of height C blurred by
    sigma has a largest gradient of C / (sqrt(2 pi) sigma)."""
    x0, y0, x1, y1 = box
    patch = gray[y0:y1, x0:x1].astype(np.float32)
    if patch.shape[0] < 3 or patch.shape[1] < 3 or contrast_dn <= 0:
        return float("nan")
    patch = cv2.GaussianBlur(patch, (0, 0), 0.5)  # noise would pass for sharp edges
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    g = float(_quantile(np.hypot(gx, gy).ravel(), 0.99))
    if g <= 0:
        return float("inf")
    # the 0.5 px smoothing above adds in quadrature
    return float(np.sqrt(max((contrast_dn / (SQRT_2PI * g)) ** 2 - 0.25, 0.0)))


def _quantile(v: np.ndarray, q: float) -> float:
    """The q-quantile of v (nearest rank; np.partition: ~5x cheaper than np.percentile)."""
    k = int(round(q * (v.size - 1)))
    return float(np.partition(v, k)[k])


def _spread(v: np.ndarray, lo: float, hi: float) -> float:
    ks = [int(round(lo * (v.size - 1))), int(round(hi * (v.size - 1)))]
    p = np.partition(v, ks)
    return float(p[ks[1]]) - float(p[ks[0]])


@dataclass(frozen=True)
class TagDiagnostic:
    tag_id: int
    size_px: float  # mean edge length of the tag's square, pixels
    margin: float  # decision margin (nan when not decoded)
    contrast_dn: float
    blur_px: float
    found: bool
    reason: str  # "ok" | "too small" | "too dark" | "too blurred" | "not found"

    def as_dict(self) -> dict:
        r = lambda v: None if not np.isfinite(v) else round(float(v), 2)  # noqa: E731
        return {"tag_id": self.tag_id, "size_px": r(self.size_px), "margin": r(self.margin),
                "contrast_dn": r(self.contrast_dn), "blur_px": r(self.blur_px), "found": self.found,
                "reason": self.reason}


def _box(center_px: np.ndarray, half_px: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    h, w = shape
    cx, cy = float(center_px[0]), float(center_px[1])
    return (int(max(cx - half_px, 0)), int(max(cy - half_px, 0)), int(min(cx + half_px + 1, w)),
            int(min(cy + half_px + 1, h)))


def diagnose(gray: np.ndarray, tag_id: int, center_px: np.ndarray, size_px: float, margin: float,
             found: bool) -> TagDiagnostic:
    """Why a tag of about size_px (edge, px) at center_px is, or would be, hard to detect."""
    box = _box(center_px, max(0.8 * size_px, 8.0), gray.shape[:2])
    x0, y0, x1, y1 = box
    patch = gray[y0:y1, x0:x1]
    contrast = _spread(patch.ravel(), 0.05, 0.95) if patch.size >= 4 else 0.0
    blur = blur_sigma_px(gray, box, contrast)
    if found:
        reason = "ok"
    elif size_px < MIN_TAG_EDGE_PX:
        reason = "too small"
    elif contrast < MIN_CONTRAST_DN:
        reason = "too dark"
    elif np.isfinite(blur) and blur > MAX_BLUR_SIGMA_PX:
        reason = "too blurred"
    else:
        reason = "not found"
    return TagDiagnostic(tag_id, float(size_px), float(margin), contrast, blur, found, reason)


def tag_size_px(corners_px: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(corners_px - np.roll(corners_px, 1, axis=0), axis=1)))


class Researcher:
    """The second look of one camera: a detector with rescue settings and its counters."""

    def __init__(self, settings: DetectorSettings):
        # passes tried in turn until one finds the tag (measured on motion-blurred wrist tags:
        # each finds some the others miss): smoothed quads, plain, and the crop upsampled x2
        rs = rescue_settings(settings)
        smoothed = TagDetector(rs)
        plain = TagDetector(rs.model_copy(update={"quad_sigma": 0.0}))  # one detector for both plain passes (~0.1 s to make)
        self._detectors = (smoothed, plain)
        self.passes = [(smoothed, 1), (plain, 1), (plain, 2)]
        self.detector = smoothed
        self.searches = 0
        self.recovered = 0
        self.far_rejections = 0

    def close(self) -> None:
        for det in self._detectors:
            det.close()

    def search(self, image: np.ndarray, tag_id: int, center_px: np.ndarray, size_px: float, camera: str,
               frame: int, max_offset_px: float | None = None,
               min_white_black_dn: int = LIBRARY_MIN_WHITE_BLACK_DIFF) -> TagDetection | None:
        """The tag near center_px (distorted px), expected about size_px on a side, or None.
        max_offset_px: how far from center_px its centre may be (default half its size + 6 px).
        min_white_black_dn: AprilTag's min_white_black_diff for the passes (TagDetector.
        set_min_white_black_diff), e.g. a quarter of the tag's last measured contrast."""
        for det in self._detectors:
            det.set_min_white_black_diff(min_white_black_dn)
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        max_off = max_offset_px if max_offset_px is not None else 0.5 * size_px + 6.0
        x0, y0, x1, y1 = _box(center_px, size_px * 1.2 + max_off, gray.shape[:2])
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        self.searches += 1
        off = np.array([x0, y0], dtype=np.float64)
        best = None
        far = False
        crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
        for det, up in self.passes:
            img = crop if up == 1 else cv2.resize(crop, None, fx=up, fy=up, interpolation=cv2.INTER_LINEAR)
            for d in det.detect(img, camera, frame):
                if d.tag_id != tag_id:
                    continue
                # upsampled: pixel centres map as x = (X + 0.5) / up - 0.5
                corners = (d.corners_px + 0.5) / up - 0.5 + off
                c = (d.center_px + 0.5) / up - 0.5 + off
                if np.linalg.norm(c - center_px) > max_off:
                    far = True
                    continue
                if best is None or d.decision_margin > best.decision_margin:
                    best = TagDetection(camera, frame, tag_id, corners, c, d.decision_margin, d.hamming)
            if best is not None:
                break
        if best is not None:
            self.recovered += 1
        elif far:
            self.far_rejections += 1  # the wanted id, but only far from where it should be
        return best

    def counters(self) -> dict:
        return {"searches": self.searches, "recovered": self.recovered, "far_rejections": self.far_rejections}


__all__ = ["Researcher", "TagDiagnostic", "diagnose", "rescue_settings", "tag_contrast_dn", "tag_size_px"]
