# ArmTrack service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t armtrack .
FROM python:3.11-slim

# OpenCV headless still needs libGL-free runtime libs; pupil-apriltags ships its own C library.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libglib2.0-0 libgomp1 curl \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 armtrack
WORKDIR /app

COPY pyproject.toml README.md ./
COPY tracker ./tracker
COPY calibration ./calibration
COPY server ./server
COPY configs ./configs

# the package and its runtime dependencies, exactly as pyproject.toml lists them
RUN pip install --no-cache-dir .

# fusion's numba code compiled at build time (~30 s), not on the first frame set
ENV NUMBA_CACHE_DIR=/app/numba-cache
RUN mkdir -p /app/numba-cache && python -m tracker.fuse.warm && chown -R armtrack /app/numba-cache

USER armtrack
ENV ARMTRACK_HOST=0.0.0.0 ARMTRACK_PORT=8000
EXPOSE 8000
VOLUME ["/config", "/recordings"]

HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS -H "Authorization: Bearer ${ARMTRACK_TOKEN}" http://127.0.0.1:8000/v1/health || exit 1

# default: the simulated rig (override with: serve --config /config/armtrack.yaml --record /recordings/...)
CMD ["armtrack", "serve", "--config", "configs/sim.yaml"]
