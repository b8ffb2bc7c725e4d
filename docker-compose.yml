# bucketfill deployment (README.md, "Deployment"). Settings: copy .env.example to .env and edit;
# every ${VAR:-default} below falls back to the value .env.example documents.
#
#   docker compose up -d                          the model service only (port 8000 on loopback)
#   docker compose --profile sim up               + the edge client on the simulated rig
#   docker compose --profile ursim up             + URSim (UR10e) and the edge client driving it
#
# Compose file format: the Compose Specification (docker compose v2; Debian's docker-compose
# 1.29 validates it with `docker-compose config -q`).

x-edge-build: &edge-build
  context: .
  dockerfile: docker/edge.Dockerfile

services:
  # The model service: bundle sets from the `models` volume, seeded on first start with the
  # bundle set the image's builder stage trained from simulator data.
  service:
    build:
      context: .
      dockerfile: docker/service.Dockerfile
      target: service
      args:
        BUNDLE_TRIALS: ${BUNDLE_TRIALS:-250}
        BUNDLE_FILL_POINTS: ${BUNDLE_FILL_POINTS:-200}
        BUNDLE_SOIL_POINTS: ${BUNDLE_SOIL_POINTS:-500}
        BUNDLE_SEED: ${BUNDLE_SEED:-0}
    image: ${BUCKETFILL_SERVICE_IMAGE:-bucketfill-service:latest}
    command: ["bucketfill", "serve", "--model-dir", "/models", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      BUCKETFILL_AUTH_TOKENS: ${BUCKETFILL_AUTH_TOKENS:-}
      BUCKETFILL_WORKERS: ${BUCKETFILL_WORKERS:-1}
      BUCKETFILL_LOG_LEVEL: ${BUCKETFILL_LOG_LEVEL:-info}
      BUCKETFILL_TORCH_THREADS: ${BUCKETFILL_TORCH_THREADS:-1}
      BUCKETFILL_SOLO_TORCH_THREADS: ${BUCKETFILL_SOLO_TORCH_THREADS:-1}
      BUCKETFILL_THREAD_POOL_SIZE: ${BUCKETFILL_THREAD_POOL_SIZE:-8}
      BUCKETFILL_MAX_BODY_BYTES: ${BUCKETFILL_MAX_BODY_BYTES:-1048576}
      BUCKETFILL_MAX_BATCH: ${BUCKETFILL_MAX_BATCH:-256}
      BUCKETFILL_MAX_SAMPLES: ${BUCKETFILL_MAX_SAMPLES:-256}
      BUCKETFILL_MAX_DRAG_OPTIONS: ${BUCKETFILL_MAX_DRAG_OPTIONS:-64}
      BUCKETFILL_MAX_TRAJECTORY_POINTS: ${BUCKETFILL_MAX_TRAJECTORY_POINTS:-1000}
      BUCKETFILL_REQUEST_TIMEOUT_S: ${BUCKETFILL_REQUEST_TIMEOUT_S:-30.0}
      BUCKETFILL_LOAD_IN_BACKGROUND: ${BUCKETFILL_LOAD_IN_BACKGROUND:-true}
      BUCKETFILL_KEEP_ALIVE_S: ${BUCKETFILL_KEEP_ALIVE_S:-5}
      BUCKETFILL_MODEL_CONCURRENCY: ${BUCKETFILL_MODEL_CONCURRENCY:-2}
      BUCKETFILL_MODEL_QUEUE: ${BUCKETFILL_MODEL_QUEUE:-8}
      BUCKETFILL_MODEL_PROCESSES: ${BUCKETFILL_MODEL_PROCESSES:-1}
      BUCKETFILL_MODEL_QUEUE_WAIT_S: ${BUCKETFILL_MODEL_QUEUE_WAIT_S:-0.5}
      BUCKETFILL_LIGHT_CONCURRENCY: ${BUCKETFILL_LIGHT_CONCURRENCY:-2}
      BUCKETFILL_LIGHT_QUEUE: ${BUCKETFILL_LIGHT_QUEUE:-8}
      BUCKETFILL_DECISION_SAMPLER: ${BUCKETFILL_DECISION_SAMPLER:-quadrature}
      BUCKETFILL_DECISION_HESSIAN: ${BUCKETFILL_DECISION_HESSIAN:-analytic}
      BUCKETFILL_DECISION_WARM_START: ${BUCKETFILL_DECISION_WARM_START:-predicted}
      BUCKETFILL_DECISION_STARTS: ${BUCKETFILL_DECISION_STARTS:-amortised}
      BUCKETFILL_DECISION_ENGINE: ${BUCKETFILL_DECISION_ENGINE:-compiled}
      BUCKETFILL_DECISION_QUADRATURE_RULE: ${BUCKETFILL_DECISION_QUADRATURE_RULE:-degree7}
      BUCKETFILL_DECISION_LOOKAHEAD_PRECISION: ${BUCKETFILL_DECISION_LOOKAHEAD_PRECISION:-float32}
      BUCKETFILL_PREPARE_TARGETS: ${BUCKETFILL_PREPARE_TARGETS:-}
      BUCKETFILL_RETRY_AFTER_S: ${BUCKETFILL_RETRY_AFTER_S:-1}
      BUCKETFILL_MAX_HEADER_BYTES: ${BUCKETFILL_MAX_HEADER_BYTES:-32768}
      BUCKETFILL_HEADER_TIMEOUT_S: ${BUCKETFILL_HEADER_TIMEOUT_S:-10.0}
      BUCKETFILL_BODY_TIMEOUT_S: ${BUCKETFILL_BODY_TIMEOUT_S:-10.0}
      BUCKETFILL_MAX_CONNECTIONS: ${BUCKETFILL_MAX_CONNECTIONS:-512}
    ports:
      - "${BUCKETFILL_PUBLISH_ADDR:-127.0.0.1}:${BUCKETFILL_PUBLISH_PORT:-8000}:8000"
    volumes:
      - models:/models
    restart: unless-stopped

  # The edge client on the simulated rig (sim robot + sim camera), against the service. It waits
  # for the service's /readyz itself (--wait-ready, EDGE_WAIT_READY s): `depends_on` below
  # orders the start where the engine honours `service_healthy` (docker compose), and
  # podman-compose, which ignores it, starts both at once.
  edge:
    profiles: ["sim"]
    build: *edge-build
    image: ${BUCKETFILL_EDGE_IMAGE:-bucketfill-edge:latest}
    depends_on:
      service:
        condition: service_healthy
    environment:
      BUCKETFILL_TOKEN: ${BUCKETFILL_TOKEN:-}
    command: ["run", "--robot", "sim", "--camera", "sim",
              "--service", "http://service:8000",
              "--target", "${EDGE_TARGET:-0.65}", "--trials", "${EDGE_TRIALS:-3}",
              "--seed", "${EDGE_SEED:-0}", "--fallback", "${EDGE_FALLBACK:-stop}",
              "--wait-ready", "${EDGE_WAIT_READY:-120}",
              "--log", "/data/sim-trials.sqlite", "--no-progress"]
    volumes:
      - edge-data:/data

  # URSim e-Series as a UR10e. Its ports are published on loopback only (6080: web VNC of the
  # pendant, http://127.0.0.1:6080/vnc.html).
  ursim:
    profiles: ["ursim"]
    image: universalrobots/ursim_e-series:5.12.4
    environment:
      ROBOT_MODEL: UR10
    volumes:
      - ${URSIM_PROGRAMS:-ursim-programs}:/ursim/programs
      - ${URSIM_URCAPS:-ursim-urcaps}:/urcaps
    ports:
      - "${URSIM_PUBLISH_ADDR:-127.0.0.1}:29999:29999"
      - "${URSIM_PUBLISH_ADDR:-127.0.0.1}:30001-30004:30001-30004"
      - "${URSIM_PUBLISH_ADDR:-127.0.0.1}:6080:6080"

  # The edge client driving URSim: it shares URSim's network namespace, so it reaches the
  # controller on 127.0.0.1 (ur_rtde skips its remote-control check for loopback only; URSim
  # reports local control) and the service by its name. The entry point powers the arm on and
  # releases the brakes through the dashboard before the trials. URSim has no camera: the
  # depth frames are a recording of the simulated soil bin (docker/record_sim_depth.py).
  edge-ursim:
    profiles: ["ursim"]
    build: *edge-build
    image: ${BUCKETFILL_EDGE_IMAGE:-bucketfill-edge:latest}
    network_mode: "service:ursim"
    depends_on:
      service:
        condition: service_healthy
      ursim:
        condition: service_started
    environment:
      BUCKETFILL_TOKEN: ${BUCKETFILL_TOKEN:-}
      URSIM_HOST: 127.0.0.1
      URSIM_BOOT_TIMEOUT: ${URSIM_BOOT_TIMEOUT:-300}
      URSIM_MODE_TIMEOUT: ${URSIM_MODE_TIMEOUT:-60}
    entrypoint: ["/bin/sh", "/opt/bucketfill/edge-ursim-entrypoint.sh"]
    command: ["bucketfill-edge", "run", "--robot", "ur10e", "--robot-host", "127.0.0.1",
              "--camera", "replay", "--replay", "/opt/bucketfill/replay/sim-soil.npz",
              "--start-pose", "${EDGE_URSIM_START_POSE:-0.12,0.1937,0.0}",
              "--service", "http://service:8000",
              "--target", "${EDGE_TARGET:-0.65}", "--trials", "${EDGE_URSIM_TRIALS:-1}",
              "--seed", "${EDGE_SEED:-0}", "--fallback", "${EDGE_FALLBACK:-stop}",
              "--wait-ready", "${EDGE_WAIT_READY:-120}",
              "--log", "/data/ursim-trials.sqlite", "--no-progress"]
    volumes:
      - edge-data:/data

volumes:
  models:
  edge-data:
  ursim-programs:
  ursim-urcaps:
