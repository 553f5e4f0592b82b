# The multi-machine recipe in one file: a zenoh router (`sitl router`) and the three
# processes each connecting to it, as they would from separate machines (replace
# `router` by the router machine's address there).  docs/DEPLOY.md.
#   docker compose -f docker/compose.router.yaml up --build
name: vtrack-router

x-vtrack: &vtrack
  image: vtrack
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  stop_signal: SIGINT

services:
  router:
    <<: *vtrack
    command: ["sitl", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "${VTRACK_PUBLISH:-127.0.0.1}:7447:7447"  # loopback unless VTRACK_PUBLISH=0.0.0.0 (other machines: --connect tcp/<this host>:7447)

  vehicle:
    <<: *vtrack
    command: ["sitl", "vehicle", "--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/router:7447",
              "--start", "air", "--no-udp"]
    depends_on: [router]

  companion:
    <<: *vtrack
    command: ["sitl", "companion", "--connect", "tcp/router:7447"]
    depends_on: [router]

  gcs:
    <<: *vtrack
    command: ["gcs", "--connect", "tcp/router:7447", "status", "--watch"]
    depends_on: [router]
