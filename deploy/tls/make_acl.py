#!/usr/bin/env python3
"""Write the Zenoh router configuration of a fleet: mutual TLS plus access control.

    python3 deploy/tls/make_acl.py FLEET N [--first-id K] [--tls-dir DIR] [--listen EP] \
        > router-tls.json5

Access control is matched on the common name of the certificate each client presented
(``cert_common_names``, certificates from make_certs.sh).  A Zenoh ACL file cannot say
"robot k may publish robot/k/..." for every k at once (no capture in key expressions or
subjects), so this script writes one subject and one rule per robot.  Policy
(``default_permission: "deny"``; explicit deny > explicit allow > default):

* everyone (any valid certificate) may declare subscribers on ``zf/FLEET/**``, declare
  liveliness tokens and liveliness subscribers on ``zf/FLEET/alive/**`` and query them,
  and receive every publication under ``zf/FLEET/**`` (router egress);
* ``world`` may put ``robot/*/sense`` and ``world/*`` (truth, obstacles, events);
* ``robot-k`` may put ``robot/k/state/**`` (its state, in any cell), ``robot/k/cmd``,
  ``robot/k/links``;
* ``world`` (and ``operator``, who runs ``launch --no-world``) may also put ``run/start``
  and serve it as a queryable, which everyone may query (robots with a ROS 2 body ask it
  for the run's start);
* ``operator`` may put ``control/*`` (impair, stop);
* ``recorder`` puts nothing; it may declare the queryable ``recorder/sync`` and reply
  there, and everyone may query it (a node about to leave asks the recorder whether it
  has everything the node sent);
* with ``--ros2-domain D`` (robots with ROS 2 bodies over rmw_zenoh, in namespaces
  ``--ros2-namespace``, default ``/robot{id}``): everyone may subscribe to ``D/**`` and
  read the ROS 2 graph (liveliness subscribers and queries on ``@ros2_lv/D/**``);
  ``robot-k`` may put only under its namespace (``D/robot<k>/**``: its cmd_vel) and on
  ``D/tf/**``, and declare graph tokens only for nodes in its namespace
  (``@ros2_lv/D/*/*/*/*/*/%robot<k>/**``); ``world`` (the Gazebo stand-in) may put
  ``D/**`` but no cmd_vel, and declare any graph token of the domain; ``ros2-k``
  (robot k's own ROS 2 driver, e.g. a Husky's rmw_zenohd, if it connects here with a
  certificate of that name) may put and declare tokens under robot k's namespace but
  never its cmd_vel (an explicit deny, which wins over the allow);
* anything else (other queries, deletes, other keys, other prefixes) is denied.

The rules bind at the router, on messages from (ingress) and to (egress) its clients, so
every process of the fleet must be a *client* of this router: peers that meet each
other directly would bypass it.  Standard library only, so it runs on any machine.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

FLEET_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "messages": messages,
        "flows": flows,
        "key_exprs": key_exprs,
    }


def mangle(name: str) -> str:
    """A ROS 2 name as rmw_zenoh writes it in a graph token: "/" as "%"."""
    return name.replace("/", "%")


def ros2_access(domain: int, robot_ids: list[int], namespace: str
                ) -> tuple[list[dict], list[dict], list[dict]]:
    """(rules, subjects, policies) for ROS 2 bodies in domain `domain`."""
    graph = f"@ros2_lv/{domain}"
    rules = [
        _rule("ros2-subscribe", ["declare_subscriber"], ["ingress", "egress"], [f"{domain}/**"]),
        _rule("ros2-graph", ["declare_liveliness_subscriber", "liveliness_query"],
              ["ingress", "egress"], [f"{graph}/**"]),
        _rule("ros2-deliver", ["put", "liveliness_token"], ["egress"],
              [f"{domain}/**", f"{graph}/**"]),
        _rule("ros2-world", ["put", "liveliness_token"], ["ingress"],
              [f"{domain}/**", f"{graph}/**"]),
        {**_rule("ros2-world-no-cmd", ["put"], ["ingress"], [f"{domain}/**/cmd_vel/**"]),
         "permission": "deny"},
    ]
    subjects: list[dict] = []
    policies = [{"id": "ros2-anyone", "rules": ["ros2-subscribe", "ros2-graph", "ros2-deliver"],
                 "subjects": ["anyone"]},
                {"id": "ros2-world", "rules": ["ros2-world", "ros2-world-no-cmd"],
                 "subjects": ["world"]}]
    for k in robot_ids:
        ns = namespace.replace("{id}", str(k)).strip("/")
        own = [f"{domain}/{ns}/**", f"{graph}/*/*/*/*/*/{mangle('/' + ns)}/**"]
        rules.append(_rule(f"robot-{k}-ros2", ["put", "liveliness_token"], ["ingress"],
                           [*own, f"{domain}/tf/**"]))
        policies.append({"id": f"robot-{k}-ros2", "rules": [f"robot-{k}-ros2"],
                         "subjects": [f"robot-{k}"]})
        driver = f"ros2-{k}"
        rules.append(_rule(f"{driver}-put", ["put", "liveliness_token"], ["ingress"], own))
        rules.append({**_rule(f"{driver}-no-cmd", ["put"], ["ingress"],
                              [f"{domain}/{ns}/cmd_vel/**"]), "permission": "deny"})
        subjects.append({"id": driver, "cert_common_names": [driver]})
        policies.append({"id": driver, "rules": [f"{driver}-put", f"{driver}-no-cmd"],
                         "subjects": [driver]})
    return rules, subjects, policies


def access_control(fleet: str, robot_ids: list[int], ros2_domain: int | None = None,
                   ros2_namespace: str = "/robot{id}") -> dict:
    """The ``access_control`` section for fleet ``fleet`` with robots ``robot_ids`` (with
    ROS 2 bodies in domain `ros2_domain`, if given)."""
    root = f"zf/{fleet}"
    rules = [
        _rule(
            "subscribe",
            ["declare_subscriber"],
            ["ingress", "egress"],
            [f"{root}/**"],
        ),
        _rule(
            "liveliness",
            ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
            ["ingress", "egress"],
            [f"{root}/alive/**"],
        ),
        _rule("deliver", ["put"], ["egress"], [f"{root}/**"]),
        _rule(
            "world-put",
            ["put"],
            ["ingress"],
            [f"{root}/robot/*/sense", f"{root}/world/*"],
        ),
        _rule("operator-put", ["put"], ["ingress"], [f"{root}/control/*"]),
        _rule("sync-query", ["query", "reply"], ["ingress", "egress"],
              [f"{root}/recorder/sync", f"{root}/run/start"]),
        _rule("recorder-sync", ["declare_queryable"], ["ingress", "egress"],
              [f"{root}/recorder/sync"]),
        _rule("run-start", ["put", "declare_queryable"], ["ingress", "egress"],
              [f"{root}/run/start"]),
    ]
    subjects: list[dict] = [
        {"id": "anyone"},
        {"id": "world", "cert_common_names": ["world"]},
        {"id": "operator", "cert_common_names": ["operator"]},
        {"id": "recorder", "cert_common_names": ["recorder"]},
    ]
    policies = [
        {"id": "anyone", "rules": ["subscribe", "liveliness", "deliver", "sync-query"],
         "subjects": ["anyone"]},
        {"id": "recorder", "rules": ["recorder-sync"], "subjects": ["recorder"]},
        {"id": "world", "rules": ["world-put", "run-start"], "subjects": ["world"]},
        {"id": "operator", "rules": ["operator-put", "run-start"], "subjects": ["operator"]},
    ]
    for k in robot_ids:
        name = f"robot-{k}"
        rules.append(
            _rule(
                f"{name}-put",
                ["put"],
                ["ingress"],
                [f"{root}/robot/{k}/state/**", f"{root}/robot/{k}/cmd",
                 f"{root}/robot/{k}/links"],
            )
        )
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [f"{name}-put"], "subjects": [name]})
    if ros2_domain is not None:
        more_rules, more_subjects, more_policies = ros2_access(ros2_domain, robot_ids,
                                                               ros2_namespace)
        rules += more_rules
        subjects += more_subjects
        policies += more_policies
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(fleet: str, robot_ids: list[int], tls_dir: str, listen: str,
                  ros2_domain: int | None = None, ros2_namespace: str = "/robot{id}") -> dict:
    """A whole router configuration: TLS listener with mTLS, no scouting, the ACL."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{tls_dir}/ca.crt",
                    "listen_certificate": f"{tls_dir}/router.crt",
                    "listen_private_key": f"{tls_dir}/router.key",
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            },
        },
        "access_control": access_control(fleet, robot_ids, ros2_domain, ros2_namespace),
    }


def render(fleet: str, robot_ids: list[int], tls_dir: str, listen: str,
           ros2_domain: int | None = None, ros2_namespace: str = "/robot{id}") -> str:
    ros2 = ("" if ros2_domain is None else
            f" --ros2-domain {ros2_domain} --ros2-namespace '{ros2_namespace}'")
    header = (
        "// Zenoh router of fleet '{fleet}', robots {ids}: mutual TLS + access control.\n"
        "// GENERATED by: python3 deploy/tls/make_acl.py {fleet} {n}{first}"
        " --tls-dir {tls_dir} --listen {listen}{ros2}\n"
        "// Do not edit by hand; rerun the script for another fleet size.\n"
        "// Certificates: deploy/tls/make_certs.sh. Every other process is a client.\n"
    ).format(
        fleet=fleet,
        ids=", ".join(str(k) for k in robot_ids) or "none",
        n=len(robot_ids),
        first=f" --first-id {robot_ids[0]}" if robot_ids and robot_ids[0] != 0 else "",
        tls_dir=tls_dir,
        listen=listen,
        ros2=ros2,
    )
    body = json.dumps(router_config(fleet, robot_ids, tls_dir, listen, ros2_domain,
                                    ros2_namespace), indent=2)
    return header + body + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("fleet", help="fleet name: keys are zf/FLEET/...")
    parser.add_argument("n", type=int, help="number of robots")
    parser.add_argument(
        "--first-id", type=int, default=0, help="id of the first robot (default 0, as in configs/)"
    )
    parser.add_argument(
        "--tls-dir",
        default="/etc/zformation/tls",
        help="directory holding ca.crt, router.crt, router.key (default /etc/zformation/tls)",
    )
    parser.add_argument("--listen", default="tls/0.0.0.0:7447", help="router endpoint")
    parser.add_argument("--ros2-domain", type=int, default=None,
                        help="also the rules of ROS 2 bodies over rmw_zenoh in this domain")
    parser.add_argument("--ros2-namespace", default="/robot{id}",
                        help="their namespaces ({id}: the robot id; default /robot{id})")
    args = parser.parse_args(argv)
    if not FLEET_RE.match(args.fleet):
        parser.error(f"fleet name {args.fleet!r} must be letters, digits, '_' or '-'")
    if args.n < 0 or args.first_id < 0:
        parser.error("N and --first-id must be >= 0")
    ids = list(range(args.first_id, args.first_id + args.n))
    if args.ros2_domain is not None and not 0 <= args.ros2_domain <= 232:
        parser.error("--ros2-domain must be a ROS 2 domain id, 0 to 232")
    if not args.ros2_namespace.startswith("/") or "*" in args.ros2_namespace:
        parser.error("--ros2-namespace must be an absolute ROS 2 namespace such as /robot{id}")
    sys.stdout.write(render(args.fleet, ids, args.tls_dir.rstrip("/") or "/", args.listen,
                            args.ros2_domain, args.ros2_namespace))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
