"""Per-camera capture times of a data set (conventions.md): `frames/<camera>/timestamps.csv`
or `video/<camera>.timestamps.csv`, header `frame,timestamp_s`, one row per frame, each
frame's capture time (middle of its exposure) in seconds on a clock common to all cameras,
strictly increasing. Without the file a camera is taken as triggered: frame k at k / fps.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from tracker.errors import DataError

HEADER = ["frame", "timestamp_s"]


def timestamps_path(dataset: Path, camera: str) -> Path | None:
    """The timestamps file of a camera in a data set, or None when it has none."""
    for p in (dataset / "frames" / camera / "timestamps.csv", dataset / "video" / f"{camera}.timestamps.csv"):
        if p.is_file():
            return p
    return None


def read_timestamps(path: str | Path, frames: list[int] | None = None) -> dict[int, float]:
    """frame index -> capture time (s). frames: the frame indices the camera has (its
    images); every one must have a row, and no row may name a frame it lacks. Any defect
    is a DataError naming the file and the row (line number)."""
    path = Path(path)
    out: dict[int, float] = {}
    with open(path, newline="") as fh:
        rd = csv.reader(fh)
        header = next(rd, None)
        if header is None or [h.strip() for h in header] != HEADER:
            raise DataError(f"{path}: expected the header {','.join(HEADER)}, got {header}")
        last: tuple[int, float] | None = None
        for n, row in enumerate(rd, 2):
            if not row or not "".join(row).strip():
                continue
            try:
                k, t = int(row[0]), float(row[1])
            except (IndexError, ValueError):
                raise DataError(f"{path}: line {n}: expected 'frame,timestamp_s' (an integer and seconds), "
                                f"got {','.join(row)!r}") from None
            if not np.isfinite(t):
                raise DataError(f"{path}: line {n}: timestamp_s {row[1]!r} is not a finite number of seconds")
            if last is not None and k <= last[0]:
                raise DataError(f"{path}: line {n}: frame {k} does not follow frame {last[0]} (rows must be in "
                                "increasing frame order, one per frame)")
            if last is not None and t <= last[1]:
                raise DataError(f"{path}: line {n}: timestamp_s {t} s of frame {k} is not after {last[1]} s of frame "
                                f"{last[0]} (capture times must be strictly increasing)")
            out[k] = t
            last = (k, t)
    if not out:
        raise DataError(f"{path}: no rows (expected one 'frame,timestamp_s' row per frame)")
    if frames is not None:
        have = set(frames)
        lacking = sorted(have - set(out))
        if lacking:
            raise DataError(f"{path}: no row for frame {lacking[0]} ({len(lacking)} of the camera's {len(have)} "
                            "frames have no capture time)")
        extra = sorted(set(out) - have)
        if extra:
            raise DataError(f"{path}: row for frame {extra[0]}, which the camera does not have ({len(out)} rows for "
                            f"{len(have)} frames)")
    return out


def write_timestamps(path: str | Path, times: dict[int, float]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(HEADER)
        for k in sorted(times):
            wr.writerow([k, f"{times[k]:.7f}"])


class TimestampsAppender:
    """A timestamps.csv written row by row as frames are recorded (flushed: a crash keeps
    every row written)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.is_file() or self.path.stat().st_size == 0
        self._fh = open(self.path, "a", newline="")
        if new:
            self._fh.write(",".join(HEADER) + "\n")
        self._last = -np.inf

    def add(self, frame: int, t: float) -> None:
        if t <= self._last:
            return  # never write a row that would make the file invalid
        self._fh.write(f"{frame},{t:.7f}\n")
        self._fh.flush()
        self._last = t

    def close(self) -> None:
        self._fh.close()
