#!/usr/bin/env bash
# Issue the TLS material of one zformation fleet with openssl.
#
#   make_certs.sh OUT_DIR [ROUTER_HOST] [ROBOT_ID ...]
#
#   OUT_DIR      where the files go (created if missing).
#   ROUTER_HOST  DNS name (or IP address) by which the machines reach the router;
#                put in the router certificate's subjectAltName beside localhost and
#                127.0.0.1. Default: router (the compose service name).
#   ROBOT_ID...  the robots to issue a certificate for. Default: 0 1 2 3 (the ids of configs/).
#
# Files made (PEM, keys are PKCS#8 EC P-256, mode 600):
#   ca.crt  ca.key                the fleet's certificate authority (kept if already there,
#                                 so a rerun adds robots to the same fleet)
#   router.crt  router.key        serverAuth+clientAuth, SAN DNS:localhost, IP:127.0.0.1, ROUTER_HOST
#   world.crt  world.key          clientAuth, CN=world
#   recorder.crt  recorder.key    clientAuth, CN=recorder
#   operator.crt  operator.key    clientAuth, CN=operator (may put control/*: impair, stop)
#   robot-<id>.crt  robot-<id>.key  clientAuth, CN=robot-<id>
#   ros2-<id>.crt  ros2-<id>.key    with ROS2=1: clientAuth, CN=ros2-<id>, for robot <id>'s own
#                                 ROS 2 driver (a rmw_zenohd joining the router; make_acl.py
#                                 --ros2-domain: it may publish in the robot's namespace, but
#                                 not its cmd_vel)
#
# The router's access control matches these common names (deploy/tls/make_acl.py), so
# the CN of a certificate *is* the role of whoever holds its key. Copy to each machine
# only ca.crt and that machine's own .crt/.key; ca.key stays with whoever issues certs.
#
# A certificate already in OUT_DIR is kept, so a rerun with more ids adds robots without
# re-keying the others; FORCE=1 reissues every leaf certificate (the CA is always kept).
# Environment: DAYS (validity of the leaf certificates, default 365), CA_DAYS (default 3650).
set -euo pipefail

if [[ $# -lt 1 || "$1" == "-h" || "$1" == "--help" ]]; then
    sed -n '2,30p' "$0" | sed 's/^# \{0,1\}//'
    if [[ $# -ge 1 ]]; then exit 0; else exit 2; fi
fi

out="$1"
router_host="${2:-router}"
shift $(( $# >= 2 ? 2 : 1 ))
robots=("$@")
if [[ ${#robots[@]} -eq 0 ]]; then robots=(0 1 2 3); fi
days="${DAYS:-365}"
ca_days="${CA_DAYS:-3650}"

command -v openssl >/dev/null || { echo "make_certs.sh: openssl not found" >&2; exit 1; }
for id in "${robots[@]}"; do
    [[ "$id" =~ ^[0-9]+$ ]] || { echo "make_certs.sh: robot id '$id' is not a non-negative integer" >&2; exit 2; }
done

mkdir -p "$out"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

new_key() {  # new_key FILE
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

if [[ -f "$out/ca.key" && -f "$out/ca.crt" ]]; then
    echo "make_certs.sh: reusing the CA in $out" >&2
else
    new_key "$out/ca.key"
    cat >"$tmp/ca.ext" <<'EOF'
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
    openssl req -new -key "$out/ca.key" -subj "/CN=zformation fleet CA" -out "$tmp/ca.csr"
    openssl x509 -req -in "$tmp/ca.csr" -signkey "$out/ca.key" -days "$ca_days" -sha256 \
        -extfile "$tmp/ca.ext" -out "$out/ca.crt" 2>/dev/null
fi

issue() {  # issue NAME CN EKU [SAN]
    local name="$1" cn="$2" eku="$3" san="${4:-}"
    if [[ -f "$out/$name.crt" && -f "$out/$name.key" && -z "${FORCE:-}" ]]; then
        echo "$out/$name.crt  CN=$cn (kept; FORCE=1 reissues)"
        return
    fi
    new_key "$out/$name.key"
    {
        echo "basicConstraints = critical, CA:FALSE"
        echo "keyUsage = critical, digitalSignature, keyEncipherment"
        echo "extendedKeyUsage = $eku"
        echo "subjectKeyIdentifier = hash"
        echo "authorityKeyIdentifier = keyid"
        if [[ -n "$san" ]]; then echo "subjectAltName = $san"; fi
    } >"$tmp/$name.ext"
    openssl req -new -key "$out/$name.key" -subj "/CN=$cn" -out "$tmp/$name.csr"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" \
        -set_serial "0x$(openssl rand -hex 16)" -days "$days" -sha256 \
        -extfile "$tmp/$name.ext" -out "$out/$name.crt" 2>/dev/null
    echo "$out/$name.crt  CN=$cn"
}

if [[ "$router_host" =~ ^[0-9]+(\.[0-9]+){3}$ || "$router_host" == *:* ]]; then
    host_san="IP:$router_host"
else
    host_san="DNS:$router_host"
fi
san="DNS:localhost, IP:127.0.0.1"
if [[ "$router_host" != "localhost" && "$router_host" != "127.0.0.1" ]]; then
    san="$san, $host_san"
fi
issue router router "serverAuth, clientAuth" "$san"
issue world world clientAuth
issue recorder recorder clientAuth
issue operator operator clientAuth
for id in "${robots[@]}"; do
    issue "robot-$id" "robot-$id" clientAuth
    if [[ "${ROS2:-0}" == 1 ]]; then issue "ros2-$id" "ros2-$id" clientAuth; fi
done
chmod 644 "$out"/*.crt
