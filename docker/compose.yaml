# ModeWatch on one Docker host, every service in its own container, all connected
# through the official Zenoh router. From the repository root:
#
#     docker compose -f docker/compose.yaml up --build      (or: docker-compose ...)
#
# Containers have no multicast between them: every service is a Zenoh *client* with an
# explicit endpoint, tcp/zenohd:7447. Other machines join the same network by connecting
# to this host's port 7447 (published below), e.g. `afm record -m client -e tcp/HOST:7447`.
# Recordings land in the named volume `recordings`.
#
# shm_size: Zenoh puts payloads above 3 KiB in a 256 MiB shared-memory pool (transport.py);
# Docker's default /dev/shm is 64 MiB. Containers do not share /dev/shm with each other,
# so between containers everything goes over TCP through the router anyway.

x-service: &service
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: modewatch:latest
  restart: unless-stopped
  shm_size: "512m"
  depends_on:
    - zenohd
  stop_signal: SIGTERM
  stop_grace_period: 20s

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["-l", "tcp/[::]:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"

  fpga_sim:
    <<: *service
    command: ["fpga-sim", "-m", "client", "-e", "tcp/zenohd:7447", "-q"]

  featurizer:
    <<: *service
    command: ["featurizer", "-m", "client", "-e", "tcp/zenohd:7447"]

  inference:
    <<: *service
    command: ["inference", "-m", "client", "-e", "tcp/zenohd:7447"]

  recorder:
    <<: *service
    command: ["record", "-m", "client", "-e", "tcp/zenohd:7447", "--out", "/recordings"]
    volumes:
      - recordings:/recordings

volumes:
  recordings:
