# The `armtrack` service of docker/compose.yaml (`docker compose up armtrack`): configs/usb3.yaml,
# three USB cameras on the Docker host. compose.yaml maps the devices these sources open
# (/dev/video0, 2 and 4): change both together. Add rig.yaml and scene.json beside this file.
rig: rig.yaml                 # from: armtrack calibrate --dataset DIR --out docker/config/rig.yaml
scene_file: scene.json        # world tags (id, size_m, T_world_tag) and joints (name, tag_id, size_m)
cameras:
  cam0: {source: "0", width: 1280, height: 720}   # /dev/video0
  cam1: {source: "2", width: 1280, height: 720}   # USB cameras often expose two nodes each
  cam2: {source: "4", width: 1280, height: 720}
detector: {quad_decimate: 2.0, refine_edges: true, min_decision_margin: 20.0}
fusion: {method: nview}
sync: {mode: interpolate, timeout_s: 0.1}   # free-running cameras: corners interpolated to the first camera's frames
server: {host: 0.0.0.0, port: 8000}   # ARMTRACK_TOKEN is required by compose.yaml
