"""Frame sources at the edge: image folders, video files, live OpenCV cameras, the simulator.

A source yields frames by index (files) or the newest frame (live). A frame that cannot be
read comes back as None with a warning; the caller leaves that camera out of the set.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from tracker.errors import DataError

log = logging.getLogger("armtrack.sources")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm"}


def read_gray(path: Path) -> np.ndarray | None:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        log.warning("%s: unreadable image, skipped", path)
        return None
    return img


class FolderSource:
    """Images in a folder, ordered by name; frame k is the file whose stem is k when the
    names are numbers (000123.png), else the k-th file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DataError(f"{self.path}: image folder not found")
        files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DataError(f"{self.path}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in the folder")
        if all(p.stem.isdigit() for p in files):
            self.files = {int(p.stem): p for p in files}
        else:
            self.files = dict(enumerate(files))

    @property
    def indices(self) -> list[int]:
        return sorted(self.files)

    def read(self, index: int) -> np.ndarray | None:
        p = self.files.get(index)
        return None if p is None else read_gray(p)


class VideoSource:
    """A video file read sequentially; frame k is the k-th decoded frame."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"{self.path}: video file not found")
        self.cap = cv2.VideoCapture(str(self.path))
        if not self.cap.isOpened():
            raise DataError(f"{self.path}: OpenCV cannot open this video (truncated, or a codec it lacks)")
        n = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._count = n if n > 0 else None
        self._next = 0
        self.ended = False

    @property
    def indices(self) -> list[int]:
        return list(range(self._count)) if self._count is not None else []

    def read(self, index: int) -> np.ndarray | None:
        if self.ended:
            return None
        while self._next <= index:
            ok, img = self.cap.read()
            self._next += 1
            if not ok or img is None:
                log.warning("%s: no frame %d (truncated or undecodable video)", self.path, self._next - 1)
                self.ended = True
                return None
            if self._next - 1 == index:
                return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        return None

    @property
    def position(self) -> int:
        """The index of the next frame a sequential read gives (earlier ones need a reopen)."""
        return self._next

    def close(self) -> None:
        self.cap.release()


def open_file_source(path: str | Path) -> FolderSource | VideoSource:
    p = Path(path)
    if p.is_dir():
        return FolderSource(p)
    if p.suffix.lower() in VIDEO_SUFFIXES or p.is_file():
        return VideoSource(p)
    raise DataError(f"{p}: expected an image folder or a video file")


class OpenCVCamera:
    """A live camera through OpenCV: a USB index ("0"), or an RTSP/HTTP URL.

    grab() and retrieve() are split so that a worker can grab all cameras as close together
    as possible, then decode. Capture time is stamped at grab (monotonic seconds).
    """

    def __init__(self, source: str, width: int | None = None, height: int | None = None):
        self.source = source
        self.width, self.height = width, height
        self.cap: cv2.VideoCapture | None = None

    def open(self) -> None:
        src: int | str = int(self.source) if self.source.isdigit() else self.source
        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            raise DataError(f"camera source {self.source!r}: OpenCV cannot open it")
        if self.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        if self.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self.cap = cap

    def grab(self) -> float:
        if self.cap is None or not self.cap.grab():
            raise DataError(f"camera source {self.source!r}: grab failed")
        return time.monotonic()

    def retrieve(self) -> np.ndarray:
        ok, img = self.cap.retrieve()
        if not ok or img is None or img.size == 0:
            raise DataError(f"camera source {self.source!r}: decode failed")
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None
