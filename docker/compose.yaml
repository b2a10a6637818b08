# docker compose -f docker/compose.yaml up            three USB cameras, config in ./config
# docker compose -f docker/compose.yaml --profile sim up armtrack-sim   the simulated rig
# docker compose -f docker/compose.yaml --profile zenoh up   one fusion node + three camera hosts over Zenoh
#   (config in ./config: the examples fusion.yaml, zenoh://cell/camN sources, zenoh.listen tcp/0.0.0.0:7447,
#    and camera.yaml, the hosts' cameras, zenoh.connect tcp/armtrack-fusion:7447; add rig.yaml and scene.json)
services:
  armtrack:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: armtrack:latest
    command: ["armtrack", "serve", "--config", "/config/armtrack.yaml", "--record", "/recordings/session"]
    devices:  # configs/usb3.yaml's sources "0", "2", "4" (each USB camera exposes two nodes)
      - /dev/video0:/dev/video0
      - /dev/video2:/dev/video2
      - /dev/video4:/dev/video4
    group_add:
      - video
    environment:
      ARMTRACK_HOST: 0.0.0.0
      ARMTRACK_PORT: "8000"
      ARMTRACK_TOKEN: "${ARMTRACK_TOKEN:?set ARMTRACK_TOKEN, the API is exposed beyond loopback}"
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - ./config:/config:ro
      - recordings:/recordings
    restart: unless-stopped

  armtrack-sim:
    profiles: ["sim"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: armtrack:latest
    command: ["armtrack", "serve", "--config", "configs/sim.yaml"]
    environment:
      ARMTRACK_HOST: 0.0.0.0
      ARMTRACK_TOKEN: "${ARMTRACK_TOKEN:-}"
    ports:
      - "127.0.0.1:8001:8000"

  armtrack-fusion:
    profiles: ["zenoh"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: armtrack:latest
    command: ["armtrack", "serve", "--config", "/config/fusion.yaml"]
    environment:
      ARMTRACK_HOST: 0.0.0.0
      ARMTRACK_TOKEN: "${ARMTRACK_TOKEN:?set ARMTRACK_TOKEN, the API is exposed beyond loopback}"
    ports:
      - "127.0.0.1:8002:8000"
    volumes:
      - ./config:/config:ro
    restart: unless-stopped

  camera0: &camera-host
    profiles: ["zenoh"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: armtrack:latest
    depends_on: [armtrack-fusion]
    command: ["armtrack", "camera", "--config", "/config/camera.yaml", "--camera", "cam0"]
    devices:
      - /dev/video0:/dev/video0
    group_add:
      - video
    volumes:
      - ./config:/config:ro
    restart: unless-stopped

  camera1:
    <<: *camera-host
    command: ["armtrack", "camera", "--config", "/config/camera.yaml", "--camera", "cam1"]
    devices:  # camera.yaml's cam1 source "2"
      - /dev/video2:/dev/video2

  camera2:
    <<: *camera-host
    command: ["armtrack", "camera", "--config", "/config/camera.yaml", "--camera", "cam2"]
    devices:  # camera.yaml's cam2 source "4"
      - /dev/video4:/dev/video4

volumes:
  recordings:
