# The fusion node of `docker compose --profile zenoh up` (docker/compose.yaml): three cameras
# on edge hosts (services camera0..2, docker/config/camera.yaml), measured here.
# Relative paths are resolved against this file's folder (/config in the container).
rig: rig.yaml                 # from: armtrack calibrate --dataset DIR --out config/rig.yaml
scene_file: scene.json        # world tags and joints (README "Scene file")
cameras:
  cam0: {source: zenoh://cell/cam0, width: 1280, height: 720}
  cam1: {source: zenoh://cell/cam1, width: 1280, height: 720}
  cam2: {source: zenoh://cell/cam2, width: 1280, height: 720}
fusion: {method: nview}
sync: {mode: interpolate, timeout_s: 0.1}
zenoh:
  rig: cell
  listen: ["tcp/0.0.0.0:7447"]   # the compose network; default tcp/127.0.0.1:7447 (this computer only)
  clock: estimate                # each host's clock offset measured over Zenoh
server: {host: 0.0.0.0, port: 8000}   # ARMTRACK_TOKEN is required by compose.yaml
