# docker compose -f docker/compose.yaml up            three USB cameras, config in ./config
# docker compose -f docker/compose.yaml --profile sim up armtrack-sim   the simulated rig
services:
  armtrack:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: armtrack:latest
    command: ["armtrack", "serve", "--config", "/config/armtrack.yaml", "--record", "/recordings/session"]
    devices:
      - /dev/video0:/dev/video0
      - /dev/video1:/dev/video1
      - /dev/video2:/dev/video2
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

volumes:
  recordings:
