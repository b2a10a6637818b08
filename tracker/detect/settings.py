"""The detection stage's settings: the `detector` block of a config file, validated into the
frozen type the detectors use (tracker/detect/detector.py, roi.py, research.py)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from tracker.io.scene import TagFamily


class DetectorSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    family: TagFamily = "tag36h11"
    nthreads: int = Field(default=1, ge=1)
    quad_decimate: float = Field(default=2.0, ge=1.0)
    quad_sigma: float = Field(default=0.0, ge=0.0)
    refine_edges: bool = True
    # 1.0, not the library's 0.25: it only sharpens the bit samples that decoding reads (corners
    # are unchanged) and lifts the margins of dim, blurred tags from ~25 to > 100 (poor-light
    # scene, benchmarks/results.md poor_light)
    decode_sharpening: float = Field(default=1.0, ge=0.0)
    max_hamming: int = Field(default=0, ge=0, le=3)
    min_decision_margin: float = Field(default=20.0, ge=0.0)
    subpixel_refine: bool = Field(default=False, description="cv2.cornerSubPix on the corners (see "
                                  "benchmarks/results.md)")
    subpixel_window_px: int = Field(default=3, ge=2)
    # of NOMINAL_CONTRAST_DN (tracker/detect/detector.py) at full light: a dim tag's margins are
    # proportionally lower
    adaptive_margin: bool = Field(default=True, description="the margin threshold scales with each tag's contrast")
    research: bool = Field(default=True, description="a wanted tag missing where it was predicted is searched for "
                           "again there with settings for weak tags (full resolution, sharpening 2, low margin)")
    # see TagDetector.set_min_white_black_diff
    crop_contrast_fraction: float = Field(
        default=0.5, ge=0.0, lt=1.0, description="ROI crops of tags whose contrast is known skip the pixels whose "
        "neighbourhood spreads less than this fraction of it (AprilTag's min_white_black_diff; 1.6x cheaper "
        "detection per frame, the same corners); a tag missed so is searched again at the library's value; 0: always the library's")
    # half the contrast under which a tag is "too dark" (research.MIN_CONTRAST_DN); 140 -> 10 ms a
    # full-resolution search of a simulated frame (flat background, noise 2 DN)
    search_min_white_black_dn: int = Field(
        default=15, ge=0, le=255, description="the ROI tracker's full-frame searches skip pixels whose neighbourhood "
        "spreads fewer grey levels than this (AprilTag's min_white_black_diff, library 5): half the contrast of a tag "
        "too dark to read (30); 10x cheaper searches on a flat background")
