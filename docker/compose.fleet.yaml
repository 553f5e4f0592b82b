# A fleet through a zenoh router: `sitl fleet` (the formation's three vehicles in one world,
# one clock, sysids 1-3) and one companion per vehicle, every process connecting only to
# the router.  Between machines only the router's endpoint changes: replace `router` by
# the router machine's address (docs/DEPLOY.md, "A fleet across machines").
#   docker compose -f docker/compose.fleet.yaml up --build
name: vtrack-fleet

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
      - "${VTRACK_PUBLISH:-127.0.0.1}:7447:7447"

  fleet:
    <<: *vtrack
    command: ["sitl", "fleet", "--scenario", "formation", "--listen", "tcp/0.0.0.0:7448",
              "--connect", "tcp/router:7447", "--start", "air", "--no-udp"]
    depends_on: [router]

  companion-1:
    <<: *vtrack
    command: ["sitl", "companion", "--sysid", "1", "--scenario", "formation",
              "--connect", "tcp/router:7447"]
    depends_on: [router]

  companion-2:
    <<: *vtrack
    command: ["sitl", "companion", "--sysid", "2", "--scenario", "formation",
              "--connect", "tcp/router:7447"]
    depends_on: [router]

  companion-3:
    <<: *vtrack
    command: ["sitl", "companion", "--sysid", "3", "--scenario", "formation",
              "--connect", "tcp/router:7447"]
    depends_on: [router]

  gcs:
    <<: *vtrack
    command: ["gcs", "--connect", "tcp/router:7447", "status", "--all", "--watch"]
    depends_on: [router]
