# LatentDrive under docker compose: a zenoh router (zenohd + REST plugin), the replay service,
# the learner and N actors, every role a client of the router by name.
#
#   docker/build.sh                                   # build the images on this machine
#   docker compose -f docker/compose.yaml up -d --scale actor=8
#   curl -s 'http://127.0.0.1:8000/latentdrive/compose/status/**'
#   docker compose -f docker/compose.yaml down
#
# (`docker-compose` for Compose v1.) The configuration is config/compose.toml; the users and
# passwords below must match docker/zenoh/credentials.txt (change both for real deployments).

x-role: &role
  image: latentdrive:latest
  restart: unless-stopped
  init: true
  volumes:
    - ../config/compose.toml:/etc/latentdrive/config.toml:ro
    - runs:/runs
  depends_on:
    router:
      condition: service_healthy
  stop_grace_period: 30s

services:
  router:
    image: latentdrive-zenohd:1.10.2
    restart: unless-stopped
    init: true
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ./zenoh/credentials.txt:/etc/zenoh/credentials.txt:ro
    ports:
      # The REST plugin, on this host's loopback only.
      - "127.0.0.1:${LATENTDRIVE_REST_PORT:-8000}:8000"
      # zenoh, on this host's loopback (monitor and zenoh tools from the host). For actors on
      # other machines (their own router connects here) publish it on an outside address:
      # LATENTDRIVE_ZENOH_BIND=0.0.0.0.
      - "${LATENTDRIVE_ZENOH_BIND:-127.0.0.1}:${LATENTDRIVE_ZENOH_PORT:-7447}:7447"
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/7447"]
      interval: 2s
      timeout: 2s
      retries: 30

  replay:
    <<: *role
    command: ["--config", "/etc/latentdrive/config.toml", "replay"]
    environment:
      LATENTDRIVE_ZENOH_USER: replay
      LATENTDRIVE_ZENOH_PASSWORD: replay-pw-change-me
    healthcheck:
      test: ["CMD", "latentdrive", "--config", "/etc/latentdrive/config.toml", "status", "--role", "replay", "--timeout", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 10s

  learner:
    <<: *role
    command: ["--config", "/etc/latentdrive/config.toml", "learner", "--resume"]
    environment:
      LATENTDRIVE_ZENOH_USER: learner
      LATENTDRIVE_ZENOH_PASSWORD: learner-pw-change-me
    healthcheck:
      test: ["CMD", "latentdrive", "--config", "/etc/latentdrive/config.toml", "status", "--role", "learner", "--timeout", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 10s

  actor:
    <<: *role
    # Each replica derives its id from its container's host name.
    command: ["--config", "/etc/latentdrive/config.toml", "actor", "--id", "auto", "--envs", "${LATENTDRIVE_ACTOR_ENVS:-8}"]
    environment:
      LATENTDRIVE_ZENOH_USER: actor
      LATENTDRIVE_ZENOH_PASSWORD: actor-pw-change-me
    healthcheck:
      test: ["CMD", "latentdrive", "--config", "/etc/latentdrive/config.toml", "status", "--role", "actor", "--id", "auto", "--timeout", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 20s

volumes:
  runs:
