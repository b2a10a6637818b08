"""Recording a live session for replay: the poses and the detections of every frame set,
append-only and flushed line by line (a crash loses nothing already written), plus the rig
and scene so that `armtrack track --replay DIR` can fuse the session again later."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from tracker.datatypes import FrameSet, TagDetection
from tracker.errors import DataError
from tracker.io.poses import PosesFrame, PosesWriter
from tracker.io.rig import CameraRig, write_rig
from tracker.io.scene import SceneSpec, write_scene
from tracker.io.timestamps import TimestampsAppender

log = logging.getLogger("armtrack.recorder")


def detections_line(fs: FrameSet) -> str:
    return json.dumps({
        "frame": fs.frame,
        "timestamp": round(fs.timestamp, 6),
        "capture_times": {c: round(t, 6) for c, t in fs.capture_times.items()},
        "missing_cameras": list(fs.missing),
        "cameras": {c: [_detection(d) for d in dets] for c, dets in fs.detections.items()},
    }, separators=(",", ":"))


def _detection(d: TagDetection) -> dict:
    out = {"tag_id": d.tag_id, "corners_px": np.round(d.corners_px, 4).tolist(),
           "center_px": np.round(d.center_px, 4).tolist(), "decision_margin": round(d.decision_margin, 2)}
    if d.alignment_sigma_px > 0:
        out["alignment_sigma_px"] = round(d.alignment_sigma_px, 4)  # brought to the set's instant
    return out


class Recorder:
    """A sink: call it with (FrameSet, PosesFrame) for every fused set."""

    def __init__(self, folder: str | Path, rig: CameraRig, scene: SceneSpec, frames: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        write_rig(self.folder / "rig.yaml", rig)
        write_scene(self.folder / "scene.json", scene)
        self.poses = PosesWriter(self.folder / "poses.jsonl")
        self._det = open(self.folder / "detections.jsonl", "a", encoding="utf-8")
        self.frames = frames
        self._times: dict[str, TimestampsAppender] = {}  # frames/<camera>/timestamps.csv
        self._last_t: dict[str, float] = {}
        self.count = 0

    def __call__(self, fs: FrameSet, poses: PosesFrame, images: dict[str, np.ndarray] | None = None) -> None:
        self._det.write(detections_line(fs) + "\n")
        self._det.flush()
        self.poses.write(poses)
        if self.frames and images:
            for cam, img in images.items():
                # each camera's frame nearest the instant, at its own capture time; a frame
                # that was also the nearest to the previous instant is written once
                t = fs.capture_times.get(cam, fs.timestamp)
                if t <= self._last_t.get(cam, -np.inf):
                    continue
                d = self.folder / "frames" / cam
                d.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(d / f"{fs.frame:06d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if cam not in self._times:
                    self._times[cam] = TimestampsAppender(d / "timestamps.csv")
                self._times[cam].add(fs.frame, t)
                self._last_t[cam] = t
        self.count += 1

    def close(self) -> None:
        self.poses.close()
        self._det.close()
        for ts in self._times.values():
            ts.close()


def read_detections(path: str | Path) -> Iterator[FrameSet]:
    """Frame sets of a recording's detections.jsonl; a line cut by a crash ends the read."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: recording has no detections.jsonl")
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                if not line.endswith("\n"):
                    log.warning("%s: line %d was cut short (the recorder was killed); ignored", path, n)
                    return
                raise DataError(f"{path}: line {n} is not JSON") from None
            dets = {c: [TagDetection(c, d["frame"], x["tag_id"], np.array(x["corners_px"]), np.array(x["center_px"]),
                                     x.get("decision_margin", 0.0), 0, x.get("alignment_sigma_px", 0.0))
                        for x in lst] for c, lst in d["cameras"].items()}
            yield FrameSet(d["frame"], d["timestamp"], dets, tuple(d.get("missing_cameras", [])), d.get("capture_times", {}))
