# The same network secured: TLS on the router, user/password identities, access rules
# (Zenoh's own; see README "Security"). Over docker/compose.yaml, from the repository root:
#
#     afm secure init docker/secure --host zenohd --host localhost --seen-at /secure
#     sudo chown -R 1000 docker/secure/instrument.json5 docker/secure/ca.pem  # the image's user
#     docker compose -f docker/compose.yaml -f docker/compose.secure.yaml up --build
#
# zenohd listens on TLS only, with router.json5 (its certificate, users.txt, the rules).
# Each service mounts only what it joins with: the CA and instrument.json5. A controller
# elsewhere joins with controller.json5 and ca.pem:
#     afm alerts -m client -e tls/HOST:7447 -c controller.json5   (made with --host HOST)
# and afm hold (user operator: also modes, periods and the drive queryable) with operator.json5.
# docker/secure/ holds passwords and keys: keep it out of images and version control.

x-instrument-files: &instrument_files
  volumes:
    - ./secure/ca.pem:/secure/ca.pem:ro
    - ./secure/instrument.json5:/secure/instrument.json5:ro

services:
  zenohd:
    command: ["-c", "/secure/router.json5", "-l", "tls/[::]:7447", "--no-multicast-scouting"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/router.pem:/secure/router.pem:ro
      - ./secure/router-key.pem:/secure/router-key.pem:ro
      - ./secure/users.txt:/secure/users.txt:ro
      - ./secure/router.json5:/secure/router.json5:ro

  fpga_sim:
    <<: *instrument_files
    command: ["fpga-sim", "-m", "client", "-e", "tls/zenohd:7447",
              "-c", "/secure/instrument.json5", "-q"]

  featurizer:
    <<: *instrument_files
    command: ["featurizer", "-m", "client", "-e", "tls/zenohd:7447",
              "-c", "/secure/instrument.json5"]

  inference:
    <<: *instrument_files
    command: ["inference", "-m", "client", "-e", "tls/zenohd:7447",
              "-c", "/secure/instrument.json5"]

  recorder:
    command: ["record", "-m", "client", "-e", "tls/zenohd:7447",
              "-c", "/secure/instrument.json5", "--out", "/recordings"]
    volumes:
      - recordings:/recordings
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/instrument.json5:/secure/instrument.json5:ro
