# vehicle, companion and ground station as three containers on one machine, over
# explicit zenoh endpoints (no multicast scouting): the vehicle listens, the others
# connect to it by service name.  docs/DEPLOY.md.
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml run --rm gcs gcs --connect tcp/vehicle:7447 status
name: vtrack

x-vtrack: &vtrack
  image: vtrack
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true            # tini as PID 1 forwards the stop signal to the process
  stop_signal: SIGINT

services:
  vehicle:
    <<: *vtrack
    command: ["sitl", "vehicle", "--listen", "tcp/0.0.0.0:7447", "--start", "air", "--no-udp"]
    ports:
      - "127.0.0.1:7447:7447"  # host loopback only (closed by default); lets a host-side `gcs --connect tcp/127.0.0.1:7447` join

  companion:
    <<: *vtrack
    command: ["sitl", "companion", "--connect", "tcp/vehicle:7447"]
    depends_on: [vehicle]

  gcs:
    <<: *vtrack
    command: ["gcs", "--connect", "tcp/vehicle:7447", "status", "--watch"]
    depends_on: [vehicle]
