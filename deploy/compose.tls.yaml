# Overlay of compose.yaml: mutual TLS and access control (router-tls.json5, client-tls.json5).
#
#   deploy/tls/make_certs.sh deploy/tls/fleet router 0 1 2 3   # once; fleet/ is git-ignored
#   sudo chown -R 10001 deploy/tls/fleet                       # the containers' user reads the keys
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up -d --build
#   (then wait recorder, cp, down -v, with both -f, as in compose.yaml)
#
# Each container gets the CA and only its own certificate, as node.crt/node.key; the
# router grants rights by the certificate's common name. The router certificate must name
# "router" (the service name the clients dial): make_certs.sh's ROUTER_HOST argument.
# No port is published: publish 7447 on the router to let other machines in.
x-tls-ca: &ca ./tls/fleet/ca.crt:/etc/zformation/tls/ca.crt:ro

services:
  router:
    # The fleet's config: the router sheds floods on its keys (zformation router-config)
    command: ["router", "/configs/paper_fig5.toml",
              "--zenoh-config", "/etc/zformation/zenoh/router-tls.json5"]
    volumes:
      - ../configs:/configs:ro
      - *ca
      - ./tls/fleet/router.crt:/etc/zformation/tls/router.crt:ro
      - ./tls/fleet/router.key:/etc/zformation/tls/router.key:ro

  recorder:
    command: ["record", "/configs/paper_fig5.toml", "--out", "/data/paper_fig5.mcap",
              "--zenoh-config", "/etc/zformation/zenoh/client-tls.json5",
              "--mode", "client", "--connect", "tls/router:7447"]
    volumes:
      - *ca
      - ./tls/fleet/recorder.crt:/etc/zformation/tls/node.crt:ro
      - ./tls/fleet/recorder.key:/etc/zformation/tls/node.key:ro

  robot0:
    command: ["robot", "/configs/paper_fig5.toml", "--id", "0",
              "--zenoh-config", "/etc/zformation/zenoh/client-tls.json5",
              "--mode", "client", "--connect", "tls/router:7447"]
    volumes:
      - *ca
      - ./tls/fleet/robot-0.crt:/etc/zformation/tls/node.crt:ro
      - ./tls/fleet/robot-0.key:/etc/zformation/tls/node.key:ro

  robot1:
    command: ["robot", "/configs/paper_fig5.toml", "--id", "1",
              "--zenoh-config", "/etc/zformation/zenoh/client-tls.json5",
              "--mode", "client", "--connect", "tls/router:7447"]
    volumes:
      - *ca
      - ./tls/fleet/robot-1.crt:/etc/zformation/tls/node.crt:ro
      - ./tls/fleet/robot-1.key:/etc/zformation/tls/node.key:ro

  robot2:
    command: ["robot", "/configs/paper_fig5.toml", "--id", "2",
              "--zenoh-config", "/etc/zformation/zenoh/client-tls.json5",
              "--mode", "client", "--connect", "tls/router:7447"]
    volumes:
      - *ca
      - ./tls/fleet/robot-2.crt:/etc/zformation/tls/node.crt:ro
      - ./tls/fleet/robot-2.key:/etc/zformation/tls/node.key:ro

  robot3:
    command: ["robot", "/configs/paper_fig5.toml", "--id", "3",
              "--zenoh-config", "/etc/zformation/zenoh/client-tls.json5",
              "--mode", "client", "--connect", "tls/router:7447"]
    volumes:
      - *ca
      - ./tls/fleet/robot-3.crt:/etc/zformation/tls/node.crt:ro
      - ./tls/fleet/robot-3.key:/etc/zformation/tls/node.key:ro

  world:
    command: ["world", "/configs/paper_fig5.toml", "--clock", "realtime", "--expect-recorder",
              "--zenoh-config", "/etc/zformation/zenoh/client-tls.json5",
              "--mode", "client", "--connect", "tls/router:7447"]
    volumes:
      - *ca
      - ./tls/fleet/world.crt:/etc/zformation/tls/node.crt:ro
      - ./tls/fleet/world.key:/etc/zformation/tls/node.key:ro
