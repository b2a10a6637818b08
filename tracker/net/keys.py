"""The key expressions of one rig on Zenoh (all under armtrack/<rig>/):

    camera/<name>/detections   every frame's detections (encoding.py, binary), published by the host
    camera/<name>/state        the camera's status as JSON (the /v1/cameras fields), every state_interval_s
    camera/<name>/info         queryable: image size, source, detector settings, intrinsics when known (JSON)
    camera/<name>/clock        queryable: the host's capture clock now (8 bytes, float64 seconds)
    camera/<name>/preview      queryable: a downscaled JPEG of the newest frame, rate-limited
    camera/<name>/alive        liveliness token, held while the host runs the camera
    camera/<name>/hints        where the fusion node puts joint tags this camera lost (JSON,
                               encoding.encode_hints), published by the fusion node
    poses                      each fused frame set, the poses schema as JSON (the WebSocket's bytes)
"""

from __future__ import annotations

PREFIX = "armtrack"


def camera_key(rig: str, camera: str, what: str) -> str:
    return f"{PREFIX}/{rig}/camera/{camera}/{what}"


def poses_key(rig: str) -> str:
    return f"{PREFIX}/{rig}/poses"
