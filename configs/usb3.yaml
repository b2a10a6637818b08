# Three USB cameras on one machine, calibrated with `armtrack calibrate` (see README).
# Relative paths are resolved against this file's folder.
rig: rig.yaml                 # from: armtrack calibrate --dataset DIR --out configs/rig.yaml
scene_file: scene.json        # world tags (id, size_m, T_world_tag) and joints (name, tag_id, size_m)
cameras:
  cam0: {source: "0", width: 1280, height: 720}   # /dev/video0
  cam1: {source: "2", width: 1280, height: 720}   # USB cameras often expose two nodes each
  cam2: {source: "4", width: 1280, height: 720}
  # an IP camera: {source: "rtsp://user:pass@192.0.2.10/stream1"}
detector: {quad_decimate: 2.0, refine_edges: true, min_decision_margin: 20.0}
fusion: {method: nview}
sync: {mode: interpolate, timeout_s: 0.1}   # free-running cameras: corners interpolated to the first camera's frames
server: {host: 127.0.0.1, port: 8000}
