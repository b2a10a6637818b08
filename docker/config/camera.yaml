# The camera hosts of `docker compose --profile zenoh up` (services camera0..2 run
# `armtrack camera --config /config/camera.yaml --camera camN`, one camera each).
scene_file: scene.json        # the tags to detect (the joints' and the world's)
cameras:
  cam0: {source: "0", width: 1280, height: 720}   # /dev/video0 of the host
  cam1: {source: "2", width: 1280, height: 720}   # USB cameras often expose two nodes each
  cam2: {source: "4", width: 1280, height: 720}   # (as configs/usb3.yaml; compose.yaml maps these)
detector: {quad_decimate: 2.0, refine_edges: true}
zenoh:
  rig: cell
  connect: ["tcp/armtrack-fusion:7447"]   # the fusion service's name on the compose network
