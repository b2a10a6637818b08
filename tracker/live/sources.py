"""Frame sources at the edge: image folders, video files, live OpenCV cameras, the simulator.

A source yields frames by index (files) or the newest frame (live). A frame that cannot be
read comes back as None with a warning; the caller leaves that camera out of the set.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from tracker.errors import DataError

log = logging.getLogger("armtrack.sources")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm"}


def read_gray(path: Path) -> np.ndarray | None:
    """The image as grey levels, or None (with one warning naming it) when unreadable; OpenCV's
    own line about a corrupt file ("[ERROR:0@5.0] ... IHDR chunk") is kept quiet."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    finally:
        cv2.utils.logging.setLogLevel(level)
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


NETWORK_SCHEMES = ("rtsp://", "rtsps://", "http://", "https://")
NETWORK_OPEN_TIMEOUT_S = 10.0  # a camera that does not answer is reported (retrying), not waited for
NETWORK_READ_TIMEOUT_S = 5.0  # a stream silent for longer is closed and reopened
# FFmpeg's RTSP default is UDP, which can drop packets of large frames when the reader falls
# behind (a grey smear, then wrong corners); TCP cannot. nobuffer + a short probe: no burst of
# stale frames at open (measured without them: ~3 s of frames, all stamped at once).
FFMPEG_NETWORK_OPTIONS = "rtsp_transport;tcp|fflags;nobuffer|analyzeduration;200000|probesize;200000"


def is_network_source(source: str) -> bool:
    return source.lower().startswith(NETWORK_SCHEMES)


class OpenCVCamera:
    """A live camera through OpenCV: a USB index ("0"), or an RTSP/HTTP URL.

    grab() and retrieve() are split so that a worker can grab all cameras as close together
    as possible, then decode. Capture time is stamped at grab (monotonic seconds).

    A network camera is read by a thread of its own as fast as frames arrive, each stamped
    on arrival, and grab() takes the newest: a consumer slower than the stream then skips
    frames (as with a USB camera) instead of reading ever older frames from FFmpeg's and
    the socket's buffers with timestamps ever later than their capture. The stream is
    opened over TCP (RTSP) with FFMPEG_NETWORK_OPTIONS unless OPENCV_FFMPEG_CAPTURE_OPTIONS
    is set, and times out after NETWORK_OPEN_TIMEOUT_S / NETWORK_READ_TIMEOUT_S.
    """

    def __init__(self, source: str, width: int | None = None, height: int | None = None):
        self.source = source
        self.width, self.height = width, height
        self.cap: cv2.VideoCapture | None = None
        self._reader: threading.Thread | None = None
        self._cond = threading.Condition()
        self._newest: tuple[int, np.ndarray, float] | None = None  # (seq, image, arrival time)
        self._taken = 0  # the seq of the frame grab() took last
        self._error: str | None = None
        self._stop = threading.Event()
        self._img: np.ndarray | None = None

    @property
    def network(self) -> bool:
        return is_network_source(self.source)

    def open(self) -> None:
        if self.network:
            self._open_network()
            return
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

    def _open_network(self) -> None:
        os.environ.setdefault("OPENCV_FFMPEG_CAPTURE_OPTIONS", FFMPEG_NETWORK_OPTIONS)
        # FFmpeg's and OpenCV's own lines about a stream that drops ("Stream ends prematurely",
        # "can't be used to capture by name") would repeat at every retry: the worker says it once, plainly
        os.environ.setdefault("OPENCV_FFMPEG_DEBUG", "1")
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            cap = cv2.VideoCapture(self.source, cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(NETWORK_OPEN_TIMEOUT_S * 1000),
                                    cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(NETWORK_READ_TIMEOUT_S * 1000)])
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not cap.isOpened():
            cap.release()
            raise DataError(f"camera source {self.source!r}: no video stream there (refused, not a stream, or no "
                            f"answer within {NETWORK_OPEN_TIMEOUT_S:.0f} s)")
        self.cap = cap
        self._stop.clear()
        self._error, self._newest, self._taken = None, None, 0
        self._reader = threading.Thread(target=self._read_stream, args=(cap,), name=f"stream-{self.source}",
                                        daemon=True)
        self._reader.start()

    def _read_stream(self, cap: cv2.VideoCapture) -> None:
        """The reader thread: owns cap (released here, never while a read is in progress)."""
        seq = 0
        try:
            while not self._stop.is_set():
                ok = cap.grab()
                t = time.monotonic()
                img = cap.retrieve()[1] if ok else None
                if img is None or img.size == 0:
                    with self._cond:
                        self._error = (f"camera source {self.source!r}: the stream ended (or sent nothing for "
                                       f"{NETWORK_READ_TIMEOUT_S:.0f} s)")
                        self._cond.notify_all()
                    return
                seq += 1
                with self._cond:
                    self._newest = (seq, img, t)
                    self._cond.notify_all()
        finally:
            cap.release()

    def grab(self) -> float:
        if self.cap is None:
            raise DataError(f"camera source {self.source!r}: not open")
        if not self.network:
            if not self.cap.grab():
                raise DataError(f"camera source {self.source!r}: grab failed")
            return time.monotonic()
        with self._cond:
            self._cond.wait_for(lambda: self._error is not None or (self._newest and self._newest[0] > self._taken),
                                NETWORK_READ_TIMEOUT_S + 1.0)
            if self._newest is not None and self._newest[0] > self._taken:
                self._taken, self._img, t = self._newest
                return t
            raise DataError(self._error or f"camera source {self.source!r}: no frame for "
                                           f"{NETWORK_READ_TIMEOUT_S + 1.0:.0f} s")

    def retrieve(self) -> np.ndarray:
        if self.network:
            img = self._img
        else:
            ok, img = self.cap.retrieve()
            img = img if ok else None
        if img is None or img.size == 0:
            raise DataError(f"camera source {self.source!r}: decode failed")
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img

    def close(self) -> None:
        if self._reader is not None:
            self._stop.set()
            self._reader.join(NETWORK_READ_TIMEOUT_S + 1.0)  # a read blocked in FFmpeg ends by its timeout
            self._reader = None
        elif self.cap is not None:
            self.cap.release()
        self.cap = None
        self._img = None

    def __getstate__(self) -> dict:
        """Sent to a camera process before it is opened: the settings only."""
        return {"source": self.source, "width": self.width, "height": self.height}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["source"], state["width"], state["height"])
