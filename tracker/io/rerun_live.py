"""Rerun logging of a live pipeline from a process of its own (LiveRerun): the tracking loop
packs each frame set compactly and writes it down a pipe that never blocks it; the logging
process unpacks it and logs it with tracker/io/rerun_log.py's RerunLogger."""

from __future__ import annotations

import logging
import pickle

import numpy as np

from tracker.datatypes import FrameSet, TagDetection
from tracker.errors import ConfigError
from tracker.io.poses import PosesFrame, to_json_bytes
from tracker.io.rerun_log import RerunLogger, check_target
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec

log = logging.getLogger("armtrack.rerun")


def _rerun_process_main(rig: CameraRig, scene: SceneSpec, mode: str, target: str | None, sim_settings, kwargs: dict,
                        conn, data) -> None:
    """The child of LiveRerun: one RerunLogger fed from the pipe until None or EOF."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us (after the last frame set)
    try:
        world = None
        if sim_settings is not None:
            from tracker.sim.scene import SimWorld

            world = SimWorld(sim_settings)
        # images arrive downscaled by LiveRerun already
        logger = RerunLogger(rig, scene, mode, target, world_truth=world, **{**kwargs, "image_scale": 1.0})
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", logger.endpoints))
    images, images_frame = {}, None
    while True:
        try:
            msg = data.recv_bytes()
        except (EOFError, OSError):
            break
        if msg == b"":
            break
        if msg[:1] == b"I":  # an image: it comes before its frame set
            camera, frame, image = pickle.loads(msg[1:])
            if images_frame != frame:
                images, images_frame = {}, frame
            images[camera] = image
            continue
        fs, poses = unpack_frame_set(msg)
        if images_frame != fs.frame:
            images = {}
        truth = None
        src = poses.source_frame
        if world is not None and src is not None:
            centres = world.true_centers(src)
            truth = {j.name: centres[j.tag_id] for j in scene.joints if j.tag_id in centres}
        try:
            logger.log_frame_set(fs, poses, images, truth)
        except Exception:  # noqa: BLE001 - the viewer going away must not stop anything
            log.exception("Rerun logging failed")
    logger.close()


IMAGE_BYTES = 200_000  # an image goes to the Rerun process in one pipe message of at most this


def pack_frame_set(fs: FrameSet, poses: PosesFrame) -> bytes:
    """A frame set as the Rerun process needs it, compactly: the poses' JSON and each
    camera's tag ids and corners (float32). ~20x cheaper to pickle than the FrameSet and
    PosesFrame objects themselves. Images go in messages of their own (pack_image)."""
    dets = {c: (np.array([d.tag_id for d in ds], dtype=np.int32),
                np.array([d.corners_px for d in ds], dtype=np.float32).reshape(-1, 4, 2))
            for c, ds in fs.detections.items()}
    return b"F" + pickle.dumps((to_json_bytes(poses), fs.frame, fs.timestamp, dets), protocol=5)


def pack_image(camera: str, frame: int, image: np.ndarray, scale: float) -> bytes:
    """One camera's image of frame set `frame`, downscaled by `scale`, or further so that it
    stays under IMAGE_BYTES (a larger message would not fit the pipe's free space)."""
    import cv2

    scale = min(scale, float(np.sqrt(IMAGE_BYTES / max(image.nbytes, 1))))
    small = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return b"I" + pickle.dumps((camera, frame, small), protocol=5)


def unpack_frame_set(msg: bytes) -> tuple[FrameSet, PosesFrame]:
    poses_json, frame, timestamp, dets = pickle.loads(msg[1:])
    detections = {c: [TagDetection(c, frame, int(i), k, k.mean(axis=0)) for i, k in zip(ids, corners.astype(np.float64))]
                  for c, (ids, corners) in dets.items()}
    return FrameSet(frame, timestamp, detections), PosesFrame.model_validate_json(poses_json)


class LiveRerun:
    """Rerun logging of a live pipeline from a process of its own.

    Logging a frame set costs ~1.6 ms of Python; in the tracking process, whose interpreter
    fusion and the server share, that took >10% of the maximum rate once the cameras ran
    in processes of their own. The tracking loop packs each frame set (pack_frame_set: the
    poses' JSON and the tag corners, ~50 us) and writes it down a pipe to the logging
    process without ever waiting (PipeWriter: when Rerun falls behind by the pipe's buffer,
    frame sets are skipped and counted). Images, when asked for, go on every camera_every-th
    set only, downscaled here by image_scale, one message per camera (pack_image)."""

    def __init__(self, rig: CameraRig, scene: SceneSpec, mode: str = "save", target: str | None = None,
                 sim_settings=None, **kwargs):
        from tracker.live.worker import MP_CONTEXT

        check_target(mode, target)
        self._images = bool(kwargs.get("images", False))
        self._image_scale = float(kwargs.get("image_scale", 0.5))
        self._camera_every = max(int(kwargs.get("camera_every", 1)), 1)
        self._conn, child = MP_CONTEXT.Pipe()  # the hand-shake
        data_r, self._data = MP_CONTEXT.Pipe(duplex=False)  # frame sets: a one-way pipe (PipeWriter)
        self._proc = MP_CONTEXT.Process(target=_rerun_process_main, name="armtrack-rerun", daemon=True,
                                        args=(rig, scene, mode, target, sim_settings, kwargs, child, data_r))
        self._proc.start()
        child.close()
        data_r.close()
        self._writer = None
        self.sent = 0
        self.skipped = 0
        self.endpoints: dict = {"mode": mode}
        # wait for the recording to exist: a bad target is the caller's error, raised here
        if not self._conn.poll(60.0):
            self._proc.kill()
            raise RuntimeError("Rerun logging process did not start within 60 s")
        try:
            kind, why = self._conn.recv()
        except EOFError:
            self._proc.join(5)
            kind, why = "error", f"the Rerun logging process exited (code {self._proc.exitcode})"
        if kind != "ready":
            self._proc.join(5)
            raise ConfigError(f"--rerun {mode}{' ' + target if target else ''}: {why}")
        self.endpoints = why  # the hand-shake's payload: where the stream goes

    def attach(self, pipeline) -> None:
        from tracker.live.handoff import PipeWriter

        self._writer = PipeWriter(self._data)
        n = 0

        def sink(fs, poses, images):
            nonlocal n
            if self._images and images and n % self._camera_every == 0:
                for c, img in images.items():  # first: the frame set message completes them
                    self._writer.send(pack_image(c, fs.frame, img, self._image_scale))
            n += 1
            if self._writer.send(pack_frame_set(fs, poses)):
                self.sent += 1
            else:
                self.skipped += 1

        pipeline.add_sink(sink)

    def close(self, timeout_s: float = 20.0) -> None:
        """Let the logging process log what it was sent, flush its recording and exit."""
        try:
            self._data.send_bytes(b"")  # the end: after everything sent before it
        except (BrokenPipeError, OSError):
            pass
        self._data.close()
        self._conn.close()
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            log.warning("Rerun logging process did not finish within %.0f s; stopped", timeout_s)
            self._proc.kill()
