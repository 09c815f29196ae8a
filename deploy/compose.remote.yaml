# Overlay of compose.yaml: publish the router's port on this host, so that robots (or a
# recorder, an operator) on other machines can join the fleet (deploy/README.md, section 2):
#
#   docker compose -f deploy/compose.yaml -f deploy/compose.remote.yaml up -d
#
# ZF_ROUTER_PORT is [ADDRESS:]PORT on the host (default 7447, every address). With TLS, add
# -f deploy/compose.tls.yaml: the router certificate must then also name this host
# (make_certs.sh OUT_DIR HOSTNAME).
services:
  router:
    ports: ["${ZF_ROUTER_PORT:-7447}:7447"]
