"""The fusion node's Zenoh side: one session for the process, the remote cameras of its
config (remote.py) and the poses publisher (armtrack/<rig>/poses, the poses schema: the
same JSON bytes the WebSocket sends)."""

from __future__ import annotations

import logging

import zenoh

from tracker.io.config import ZenohConfig
from tracker.io.poses import to_json_bytes
from tracker.net.keys import poses_key
from tracker.net.remote import RemoteCameraSource
from tracker.net.session import open_session

log = logging.getLogger("armtrack.net")


class ZenohNode:
    def __init__(self, cfg: ZenohConfig):
        self.cfg = cfg
        self.session = open_session(cfg, "fusion")
        self._poses = (self.session.declare_publisher(poses_key(cfg.rig), encoding=zenoh.Encoding.APPLICATION_JSON)
                       if cfg.publish_poses else None)
        self.published = 0

    def remote_source(self, name: str, rig_name: str, host_camera: str) -> RemoteCameraSource:
        return RemoteCameraSource(self, name, rig_name, host_camera)

    def publish_poses(self, fs, poses, images) -> None:
        self._poses.put(to_json_bytes(poses))
        self.published += 1

    def attach(self, pipeline) -> None:
        """Poses published from the pipeline's frame sets; the session closed when it stops."""
        if self._poses is not None:
            pipeline.add_sink(self.publish_poses)
        pipeline.closers.append(self.close)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - closed twice
            pass
