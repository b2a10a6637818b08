"""Tag detection at the camera edge: pupil-apriltags in, TagDetection (OpenCV pixels) out.

Pixel convention. AprilTag places the *corner* of the top-left pixel at (0, 0), so a pixel's
centre is at (i + 0.5, j + 0.5); OpenCV (and every other part of ArmTrack) puts the centre
at (i, j). ``APRILTAG_TO_OPENCV_PX`` is added to every coordinate the detector returns. It
was measured on rendered tags with exact truth (tests/test_detection.py pins it):
-0.5 px from the convention itself, with no further bias above 0.02 px at quad_decimate=1.
"""

from __future__ import annotations

import ctypes
import logging

import cv2
import numpy as np
import pupil_apriltags

from tracker.datatypes import TagDetection
from tracker.detect.settings import DetectorSettings

log = logging.getLogger("armtrack.detector")

APRILTAG_TO_OPENCV_PX = -0.5
NOMINAL_CONTRAST_DN = 200.0  # white - black of a well-lit print (the simulator's 25 / 225)
MIN_MARGIN_FRACTION = 0.3  # the adaptive threshold never goes below this fraction of the configured one


class _QuadThreshParams(ctypes.Structure):
    """apriltag_quad_thresh_params (apriltag.h), which pupil-apriltags does not expose."""

    _fields_ = [("min_cluster_pixels", ctypes.c_int), ("max_nmaxima", ctypes.c_int), ("critical_rad", ctypes.c_float),
                ("cos_critical_rad", ctypes.c_float), ("max_line_fit_mse", ctypes.c_float),
                ("min_white_black_diff", ctypes.c_int), ("deglitch", ctypes.c_int)]


class _DetectorWithQtp(ctypes.Structure):
    """apriltag_detector up to its quad threshold parameters (the fields pupil-apriltags
    declares, then qtp, as in apriltag.h)."""

    _fields_ = pupil_apriltags.bindings._ApriltagDetector._fields_ + [("qtp", _QuadThreshParams)]


LIBRARY_MIN_WHITE_BLACK_DIFF = 5
_LIBRARY_QTP = {"min_cluster_pixels": 5, "max_nmaxima": 10, "max_line_fit_mse": 10.0,
                "min_white_black_diff": LIBRARY_MIN_WHITE_BLACK_DIFF, "deglitch": 0}


def _quad_thresh_params(det: pupil_apriltags.Detector) -> _QuadThreshParams | None:
    """The C detector's quad threshold parameters, or None when the struct read there does
    not hold the library's defaults (another apriltag version: the layout is not ours)."""
    try:
        qtp = ctypes.cast(det.tag_detector_ptr, ctypes.POINTER(_DetectorWithQtp)).contents.qtp
    except (AttributeError, TypeError, ValueError):
        return None
    if any(abs(getattr(qtp, k) - v) > 1e-6 for k, v in _LIBRARY_QTP.items()):
        log.warning("apriltag detector: quad threshold parameters not where expected (pupil-apriltags %s); "
                    "ROI crops keep the library's min_white_black_diff", getattr(pupil_apriltags, "__version__", "?"))
        return None
    return qtp


class TagDetector:
    """One pupil-apriltags detector; give each camera worker its own (not thread-safe)."""

    def __init__(self, settings: DetectorSettings = DetectorSettings()):
        self.settings = settings
        self._det = pupil_apriltags.Detector(
            families=settings.family,
            nthreads=settings.nthreads,
            quad_decimate=settings.quad_decimate,
            quad_sigma=settings.quad_sigma,
            refine_edges=int(settings.refine_edges),
            decode_sharpening=settings.decode_sharpening,
        )
        self._qtp = _quad_thresh_params(self._det)

    def set_min_white_black_diff(self, grey_levels: int) -> bool:
        """AprilTag's threshold step marks a pixel "unknown" where the grey levels of its
        neighbourhood (3x3 tiles of 4x4 px) spread less than this, and only the others are
        segmented into the edge clusters that quads are fitted to. Near a tag's edges the
        spread is the tag's contrast; on a textured arm most of a crop's pixels spread less,
        so a threshold of half the tag's contrast leaves the tag's clusters as they are (the
        same corners, bit for bit, on the simulated arm in full and poor light) at 2.5x less
        cost per crop. False if the parameter cannot be reached (nothing changed)."""
        if self._qtp is None:
            return False
        self._qtp.min_white_black_diff = int(grey_levels)
        return True

    def close(self) -> None:
        """Free the C detector. pupil-apriltags' own __del__ frees the tag families before the
        detector that still refers to them (a use-after-free that aborts the process once
        several detectors have lived and died); we free the detector first, then the
        families, as the AprilTag library's own example does, and disarm its __del__."""
        self._qtp = None  # in the C detector about to be freed
        det = getattr(self, "_det", None)
        if det is None or getattr(det, "tag_detector_ptr", None) is None:
            return
        det.libc.apriltag_detector_destroy.restype = None
        det.libc.apriltag_detector_destroy(det.tag_detector_ptr)
        det.tag_detector_ptr = None
        for family, tf in det.tag_families.items():
            destroy = getattr(det.libc, f"{family}_destroy")
            destroy.restype = None
            destroy(tf)
        det.tag_families = {}

    def __del__(self) -> None:
        self.close()

    def detect_raw(self, gray: np.ndarray):
        """The library's detections, in its own pixel convention (for convention tests)."""
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
        return self._det.detect(np.ascontiguousarray(gray, dtype=np.uint8))

    def detect(self, image: np.ndarray, camera: str = "", frame: int = 0) -> list[TagDetection]:
        """image: (H, W) uint8 grey or (H, W, 3) BGR -> detections in OpenCV pixels."""
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        s = self.settings
        out = []
        for d in self.detect_raw(gray):
            if d.hamming > s.max_hamming:
                continue
            if d.decision_margin < s.min_decision_margin and (
                    not s.adaptive_margin or d.decision_margin < margin_threshold(gray, d.corners, s.min_decision_margin)):
                continue
            corners = np.asarray(d.corners, dtype=np.float64) + APRILTAG_TO_OPENCV_PX
            center = np.asarray(d.center, dtype=np.float64) + APRILTAG_TO_OPENCV_PX
            if s.subpixel_refine:
                corners = refine_corners_subpix(gray, corners, s.subpixel_window_px)
            out.append(TagDetection(camera, frame, int(d.tag_id), corners, center,
                                    float(d.decision_margin), int(d.hamming)))
        return out


def refine_corners_subpix(gray: np.ndarray, corners_px: np.ndarray, window_px: int) -> np.ndarray:
    """cv2.cornerSubPix on (4, 2) OpenCV pixels (the sub-pixel paper's refinement)."""
    pts = corners_px.astype(np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.001)
    cv2.cornerSubPix(gray, pts, (window_px, window_px), (-1, -1), crit)
    return pts.reshape(-1, 2).astype(np.float64)


def tag_contrast_dn(gray: np.ndarray, corners_px: np.ndarray) -> float:
    """White - black grey levels of a tag: the 95th - 5th percentile of the pixels in its
    corners' bounding box grown by a third (the white border is in it). corners_px (4, 2)."""
    lo = corners_px.min(axis=0)
    hi = corners_px.max(axis=0)
    pad = (hi - lo) / 3
    h, w = gray.shape[:2]
    x0, y0 = int(max(lo[0] - pad[0], 0)), int(max(lo[1] - pad[1], 0))
    x1, y1 = int(min(hi[0] + pad[0] + 1, w)), int(min(hi[1] + pad[1] + 1, h))
    patch = gray[y0:y1, x0:x1]
    if patch.size < 4:
        return 0.0
    p5, p95 = np.percentile(patch, [5, 95])
    return float(p95 - p5)


def margin_threshold(gray: np.ndarray, corners_px, min_decision_margin: float) -> float:
    """The decision-margin threshold for one tag, scaled by its contrast (the margin is in
    grey levels of the sharpened samples, so it falls with the light): the configured one
    at NOMINAL_CONTRAST_DN or more, down to MIN_MARGIN_FRACTION of it."""
    c = tag_contrast_dn(gray, np.asarray(corners_px, dtype=np.float64))
    return min_decision_margin * float(np.clip(c / NOMINAL_CONTRAST_DN, MIN_MARGIN_FRACTION, 1.0))
