# The whole fleet on one Docker host, one container per process, over a Zenoh router:
#
#   docker compose -f deploy/compose.yaml up -d --build       # the fleet, in the background
#   docker compose -f deploy/compose.yaml wait recorder       # returns when the run is over
#   docker compose -f deploy/compose.yaml cp recorder:/data/paper_fig5.mcap .
#   docker compose -f deploy/compose.yaml down -v             # the router stays up until then
#
# (podman-compose: the same, with `podman wait` / `podman cp` on zformation_recorder_1.)
#
# With mutual TLS and access control: add -f deploy/compose.tls.yaml (see README.md).
# Paths here are relative to this file (deploy/); the build context is the repository.
# Robot ids are those of configs/paper_fig5.toml (0..3).
name: zformation

x-zformation: &zformation
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: zformation:latest
  networks: [zf]
  volumes:
    - ../configs:/configs:ro
    - ./zenoh:/etc/zformation/zenoh:ro
  restart: on-failure
  stop_signal: SIGTERM
  stop_grace_period: 15s

services:
  router:
    <<: *zformation
    command: ["router", "--zenoh-config", "/etc/zformation/zenoh/router.json5",
              "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped

  recorder:
    <<: *zformation
    command: ["record", "/configs/paper_fig5.toml", "--out", "/data/paper_fig5.mcap",
              "--zenoh-config", "/etc/zformation/zenoh/recorder.json5",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes:
      - ../configs:/configs:ro
      - ./zenoh:/etc/zformation/zenoh:ro
      - runs:/data
    depends_on: [router]

  robot0:
    <<: *zformation
    command: ["robot", "/configs/paper_fig5.toml", "--id", "0",
              "--zenoh-config", "/etc/zformation/zenoh/robot.json5",
              "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router]

  robot1:
    <<: *zformation
    command: ["robot", "/configs/paper_fig5.toml", "--id", "1",
              "--zenoh-config", "/etc/zformation/zenoh/robot.json5",
              "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router]

  robot2:
    <<: *zformation
    command: ["robot", "/configs/paper_fig5.toml", "--id", "2",
              "--zenoh-config", "/etc/zformation/zenoh/robot.json5",
              "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router]

  robot3:
    <<: *zformation
    command: ["robot", "/configs/paper_fig5.toml", "--id", "3",
              "--zenoh-config", "/etc/zformation/zenoh/robot.json5",
              "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on: [router]

  world:
    <<: *zformation
    command: ["world", "/configs/paper_fig5.toml", "--clock", "realtime", "--expect-recorder",
              "--zenoh-config", "/etc/zformation/zenoh/world.json5",
              "--mode", "client", "--connect", "tcp/router:7447"]
    # Started last, so that the recorder and the robots are there from its first tick.
    depends_on: [router, recorder, robot0, robot1, robot2, robot3]

networks:
  zf: {}

volumes:
  runs: {}
