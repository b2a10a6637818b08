# Recorded image folders (or videos) played back as live cameras at `fps`, looping; the same
# files can be tracked offline with: armtrack track --config configs/replay.yaml --out poses.jsonl
rig: ../out/ds/rig_true.yaml
scene_file: ../out/ds/scene.json
fps: 30.0
cameras:
  cam0: {source: ../out/ds/frames/cam0}
  cam1: {source: ../out/ds/frames/cam1}
  cam2: {source: ../out/ds/frames/cam2}
server: {host: 127.0.0.1, port: 8000}
