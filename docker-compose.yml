# comply on one host in containers: a Zenoh router (zenohd from the official image, the same
# 1.x as the eclipse-zenoh Python package of pyproject.toml) and one container per service,
# all from the one Dockerfile. Across machines: deploy/README.md (one router per host, TLS).
#
#   docker compose up --build          # the demo scenario; the recording lands in runs/
#   docker compose run --rm --entrypoint comply supervisor models list
#
# Every service is a Zenoh client of the router (deploy/zenoh/docker/service.json5) and starts
# only once the router answers its REST health check.

x-service: &service
  build: .
  image: comply:latest
  environment:
    ZENOH_CONFIG: /opt/comply/deploy/zenoh/docker/service.json5
  volumes:
    - ./models:/opt/comply/models
    - ./runs:/opt/comply/runs
  depends_on:
    zenoh:
      condition: service_healthy
  init: true
  stop_signal: SIGINT

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/comply/router.json5"]
    volumes:
      - ./deploy/zenoh/docker/router.json5:/etc/comply/router.json5:ro
    ports:
      - "7447:7447"
    healthcheck:
      # The REST plugin (port 8000, router.json5) lists the router in the admin space once
      # the router runs.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 2s
      timeout: 2s
      retries: 15
      start_period: 2s

  sim:
    <<: *service
    command: ["sim", "--scenario", "deploy/scenarios/demo.toml",
              "--await", "controller,supervisor,predictor,recorder", "--decision-every", "11"]

  controller:
    <<: *service
    command: ["controller", "--controller", "adaptive"]
    # Real-time hints: the 1 kHz loop may be given a real-time priority, e.g. with
    # `entrypoint: ["chrt", "-f", "80", "python", "-m", "services"]`, where the host's kernel
    # and Docker allow real-time scheduling for containers.
    cap_add:
      - SYS_NICE
    ulimits:
      rtprio:
        soft: 99
        hard: 99
      memlock:
        soft: -1
        hard: -1

  predictor:
    <<: *service
    command: ["predictor", "--models", "wipe,recovery", "--models-dir", "models",
              "--score-every-ticks", "11"]

  supervisor:
    <<: *service
    command: ["supervisor", "--scenario", "deploy/scenarios/demo.toml"]

  recorder:
    <<: *service
    command: ["recorder", "--scenario", "deploy/scenarios/demo.toml", "--out", "runs"]
