# edgerecon on one host as containers: two Zenoh routers (edge site, cloud site), the cloud,
# the scheduler and two edges replaying a synthetic scene. See docs/COMPOSE.md.
#
#   deploy/build.sh                 # base image, wheelhouse, image (no registry needed)
#   docker-compose up -d            # or `docker compose up -d`
#   docker-compose --profile inspect run --rm zenoh-cli
#   docker-compose --profile scale up -d --scale edge=3
#   docker-compose down -v
#
# Valid for Compose v1 (docker-compose 1.29) and v2: no `version` key (the Compose
# specification), nothing newer than profiles and service_completed_successfully.
# Configuration is only EDGERECON_* variables (services/config.py; nested names with `__`,
# lists as JSON).

x-edgerecon: &edgerecon
  image: ${EDGERECON_IMAGE:-edgerecon:local}
  # Build with deploy/build.sh (base image, wheelhouse, wheel, then this): its base is the
  # debootstrap image it makes, so no registry is needed; BASE_IMAGE=python:3.11-slim where one is.
  build:
    context: ./deploy
    args:
      BASE_IMAGE: ${BASE_IMAGE:-edgerecon-base:bookworm}
  restart: on-failure
  stop_grace_period: 20s
  init: false # the service is PID 1: SIGTERM reaches it and the healthcheck reads its flags

x-common-env: &common-env
  EDGERECON_SITE: ${EDGERECON_SITE:-local}
  EDGERECON_LOG_LEVEL: ${EDGERECON_LOG_LEVEL:-INFO}
  OPENBLAS_NUM_THREADS: "1"

x-edge-env: &edge-env
  <<: *common-env
  EDGERECON_ZENOH__CONNECT: '["tcp/router-edge:7447"]'
  EDGERECON_EDGE__DATASET: /data/scene
  EDGERECON_EDGE__REALTIME: "false"

x-edge-deps: &edge-deps
  scene:
    condition: service_completed_successfully
  router-edge:
    condition: service_healthy

services:
  # One-shot: renders the synthetic room into the `scene` volume (skipped when already there).
  scene:
    <<: *edgerecon
    entrypoint: ["edgerecon-render-scene"]
    command: ["--out", "/data/scene", "--frames", "${SCENE_FRAMES:-240}", "--laps", "${SCENE_LAPS:-2.0}"]
    network_mode: none
    healthcheck:
      disable: true
    volumes:
      - scene:/data/scene

  router-cloud:
    <<: *edgerecon
    command: ["router", "--id", "router-cloud", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      <<: *common-env
    networks: [cloud-net]
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 3s
      timeout: 8s
      retries: 10

  # The edge site's router: edges talk only to it; it forwards to the cloud's router.
  router-edge:
    <<: *edgerecon
    command:
      ["router", "--id", "router-edge", "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/router-cloud:7447"]
    environment:
      <<: *common-env
    networks: [edge-net, cloud-net]
    depends_on:
      router-cloud:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 3s
      timeout: 8s
      retries: 10

  cloud:
    <<: *edgerecon
    command: ["cloud"]
    # cloud.fast_path_nice: the fast path and the offload worker may raise their priority.
    cap_add: [SYS_NICE]
    environment:
      <<: *common-env
      EDGERECON_ZENOH__CONNECT: '["tcp/router-cloud:7447"]'
      EDGERECON_CLOUD__STORE_PATH: /data/cloud/store/fragments.sqlite
      EDGERECON_CLOUD__OUTPUT_DIR: /data/cloud/out
    networks: [cloud-net]
    volumes:
      - cloud:/data/cloud
    depends_on:
      router-cloud:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  scheduler:
    <<: *edgerecon
    command: ["scheduler"]
    environment:
      <<: *common-env
      EDGERECON_ZENOH__CONNECT: '["tcp/router-cloud:7447"]'
      # The scheduler decides every edge's placement (local, peer:<edge> or cloud) by default.
      # FIXED_PLACEMENT=local, cloud or peer:edge0 pins one placement for every edge instead.
      EDGERECON_SCHEDULER__FIXED_PLACEMENT: ${FIXED_PLACEMENT:-}
    networks: [cloud-net]
    depends_on:
      router-cloud:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  # Two edges of different kinds, each with its own CPU share and its own part of the scene.
  edge0:
    <<: *edgerecon
    command: ["edge"]
    cpus: ${EDGE0_CPUS:-1.0}
    environment:
      <<: *edge-env
      EDGERECON_EDGE__ID: edge0
      EDGERECON_EDGE__PROFILE: laptop-cpu
      EDGERECON_EDGE__START: "0"
      EDGERECON_EDGE__STOP: ${EDGE_SPLIT:-120}
    networks: [edge-net]
    volumes:
      - scene:/data/scene:ro
    depends_on: *edge-deps
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  edge1:
    <<: *edgerecon
    command: ["edge"]
    cpus: ${EDGE1_CPUS:-0.75}
    environment:
      <<: *edge-env
      EDGERECON_EDGE__ID: edge1
      EDGERECON_EDGE__PROFILE: raspberry-pi-5
      EDGERECON_EDGE__START: ${EDGE_SPLIT:-120}
    networks: [edge-net]
    volumes:
      - scene:/data/scene:ro
    depends_on: *edge-deps
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  # More edges for load: `docker-compose --profile scale up -d --scale edge=N`. Each replica
  # takes its container's hostname as its id and replays the whole scene.
  edge:
    <<: *edgerecon
    profiles: [scale]
    entrypoint: ["/bin/sh", "-c", 'exec edgerecon serve edge --id "edge-$$(hostname)"']
    command: []
    cpus: ${SCALE_EDGE_CPUS:-0.5}
    environment:
      <<: *edge-env
      EDGERECON_EDGE__PROFILE: ${SCALE_EDGE_PROFILE:-raspberry-pi-5}
    networks: [edge-net]
    volumes:
      - scene:/data/scene:ro
    depends_on: *edge-deps
    healthcheck:
      test: ["CMD", "edgerecon-healthcheck"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  # `docker-compose --profile inspect run --rm zenoh-cli [ARGS]`: the Zenoh CLI on the edge
  # network; by default it prints every node's status, one JSON line each (`--decoder
  # edgerecon`, edgerecon's zenoh-cli plugin).
  zenoh-cli:
    <<: *edgerecon
    profiles: [inspect]
    restart: "no"
    entrypoint: ["zenoh", "--mode", "client", "--connect", "tcp/router-edge:7447"]
    command: ["get", "-s", "edgerecon/**/status/**", "--decoder", "edgerecon"]
    networks: [edge-net]
    healthcheck:
      disable: true
    depends_on:
      router-edge:
        condition: service_healthy

networks:
  edge-net: {}
  cloud-net: {}

volumes:
  scene: {}
  cloud: {}
