"""One camera frame's detections as bytes on the wire, and back.

Binary, little-endian, fixed layout (struct), because it is the hot path: a frame of three
tags is 299 bytes here against ~960 bytes as JSON (benchmarks/results.md, "Cameras over Zenoh"), and
decoding is a few struct reads instead of a JSON parse per tag. Corners and centres stay
float64 so that a remote camera's detections are the very numbers a local camera process
hands the pipeline (fused positions equal to the last bit).

    header  "AT" u8 version(1) | u32 seq | f64 capture_time_s (host clock) | f64 ready_time_s
            (host clock; NaN unknown) | i32 source_index (-1 none) | u16 width_px | u16 height_px
            | u16 n_tags | u8 name length | name (UTF-8)
    n_tags  u16 tag_id | u8 hamming | f32 decision_margin | 2 f64 center_px | 8 f64 corners_px
            (bottom-left, bottom-right, top-right, top-left; x, y each)
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

from tracker.datatypes import TagDetection
from tracker.errors import DataError

MAGIC = b"AT"
VERSION = 1
_HEADER = struct.Struct("<2sBIddiHHHB")
_TAG = struct.Struct("<HBf10d")


@dataclass(frozen=True)
class WireFrame:
    """A decoded message: the frame's detections and its times on the host's clock."""

    camera: str
    seq: int
    capture_time_s: float
    ready_time_s: float | None
    source_index: int | None
    image_size: tuple[int, int]  # (width, height) px
    detections: list[TagDetection]


def encode_frame(camera: str, seq: int, capture_time_s: float, ready_time_s: float | None,
                 source_index: int | None, image_size: tuple[int, int], detections: list[TagDetection]) -> bytes:
    name = camera.encode()
    if len(name) > 255:
        raise ValueError(f"camera name longer than 255 bytes: {camera!r}")
    parts = [_HEADER.pack(MAGIC, VERSION, seq & 0xFFFFFFFF, capture_time_s,
                          math.nan if ready_time_s is None else ready_time_s,
                          -1 if source_index is None else source_index, image_size[0], image_size[1],
                          len(detections), len(name)), name]
    for d in detections:
        parts.append(_TAG.pack(d.tag_id, d.hamming, d.decision_margin, *d.center_px.tolist(),
                               *d.corners_px.reshape(8).tolist()))
    return b"".join(parts)


def decode_frame(data: bytes, camera: str | None = None) -> WireFrame:
    """The frame in data; camera: the name to give the detections (default the sender's).
    Raises DataError on a message that is not one (wrong magic, version or length)."""
    if len(data) < _HEADER.size:
        raise DataError(f"detections message of {len(data)} bytes: shorter than its {_HEADER.size}-byte header")
    magic, version, seq, t_cap, t_ready, src, w, h, n, name_len = _HEADER.unpack_from(data, 0)
    if magic != MAGIC or version != VERSION:
        raise DataError(f"detections message: expected magic {MAGIC!r} version {VERSION}, got {magic!r} {version}")
    off = _HEADER.size + name_len
    if len(data) != off + n * _TAG.size:
        raise DataError(f"detections message: {len(data)} bytes, expected {off + n * _TAG.size} for {n} tags")
    sender = data[_HEADER.size:off].decode()
    name = camera or sender
    dets = []
    for i in range(n):
        v = _TAG.unpack_from(data, off + i * _TAG.size)
        dets.append(TagDetection(name, seq, v[0], np.array(v[5:13]).reshape(4, 2), np.array(v[3:5]), v[2], v[1]))
    return WireFrame(sender, seq, t_cap, None if math.isnan(t_ready) else t_ready, None if src < 0 else src,
                     (w, h), dets)


def encode_hints(tags: dict[int, tuple[np.ndarray, float]]) -> bytes:
    """Cross-camera hints (tracker/live/hints.py: tag id -> (centre (2,) distorted px, edge
    px)) as JSON: a few a second per camera, so readable beats compact."""
    return json.dumps({str(int(t)): [float(uv[0]), float(uv[1]), float(size)] for t, (uv, size) in tags.items()}).encode()


def decode_hints(data: bytes) -> dict[int, tuple[np.ndarray, float]]:
    """encode_hints' bytes back; DataError naming what is wrong."""
    try:
        raw = json.loads(data)
        out = {int(t): (np.array(v[:2], dtype=np.float64), float(v[2])) for t, v in raw.items()}
    except (ValueError, TypeError, AttributeError, IndexError, KeyError) as exc:
        raise DataError(f"hints message: expected {{tag id: [u px, v px, edge px]}} JSON ({exc})") from None
    if not all(np.all(np.isfinite(uv)) and np.isfinite(size) and size > 0 for uv, size in out.values()):
        raise DataError("hints message: pixel positions and edges must be finite, edges > 0")
    return out
