"""Zenoh transport security for edgerecon: mutual TLS settings and the router's access control.

Both are plain Zenoh 1.x configuration (checked against eclipse-zenoh 1.10); this module only
writes it, as ``KEY:JSON5`` entries for ``ZenohSection.cfg`` or as whole JSON5 files.

TLS (``transport/link/tls/...``): ``root_ca_certificate`` is the CA that both sides verify the
peer's certificate against; a listener presents ``listen_certificate`` / ``listen_private_key``,
a connecting node ``connect_certificate`` / ``connect_private_key``; ``enable_mtls: true`` makes
the listener demand a client certificate and makes the client send one (a client holding a
certificate but with ``enable_mtls`` false is refused by an mTLS router). With
``transport/link/protocols: ["tls"]`` a node neither opens nor accepts any other kind of link.

Access control (``access_control``, evaluated by the router on each link, in both directions):
the router identifies a TLS peer by its certificate's common name (``cert_common_names``; the
CA in ``services.certs`` puts the node id there) and, with ``default_permission: "deny"``, lets
through only what a rule allows. ``ingress`` is what the peer sends to the router, ``egress``
what the router forwards to the peer, so each grant below has both halves:

- an edge ``E`` may put only ``<site>/edge/E/**`` (fragments, frames) and ``<site>/telemetry/E``,
  declare only its ``status/E`` queryable and ``alive/E`` token, and subscribe to (and be sent)
  only ``decision/E``, acks (``ack/*``: a peer relays fragments of other edges and needs their
  acks), frames offloaded to it (``edge/*/peer/E/frames``), frames it forwards to the cloud
  for another edge (``edge/*/peer/E/forward``, placement ``cloud-via:E``) and its peers'
  session-closed messages (``edge/*/peer/E/done``); a peer publishes relayed fragments and
  forwarded frames under its own key (``edge/E/relay/<origin>/fragment/<seq>``,
  ``edge/E/relay/<origin>/frames``), so the put rule stays "own keys only", and the cloud
  takes them only from the peer the origin names on its own ``edge/<origin>/relay-grant``
  (``services.relay_gate``): no edge can write into another's stream through its relay keys;
- only the scheduler puts ``decision/*`` (and it reads every ``telemetry/*``);
- only the cloud puts ``ack/*`` and ``mesh`` and serves the ``mesh`` and ``control/<cloud>/*``
  queryables (it reads every ``edge/**``);
- operators (orchestrator, viewer, CLI) may query status, mesh and control, read liveliness,
  and subscribe to mesh, telemetry and decisions, but publish nothing;
- routers (router-to-router links) pass everything under the site.

A key expression in a rule must *include* the message's key (a subscription to ``decision/*``
is not included in ``decision/E``), so an edge cannot widen its view with wildcards.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from proto.keys import ROOT, validate_segment
from services.certs import node_paths

__all__ = [
    "ALL_MESSAGES",
    "access_control",
    "access_control_cfg",
    "client_config",
    "main",
    "router_config",
    "tls_cfg",
    "tls_settings",
    "write_templates",
]

#: Every message kind zenoh 1.10's ACL knows (``AclMessage``, snake_case).
ALL_MESSAGES: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
_TLS = "transport/link/tls"


def tls_settings(certs_dir: Path, node: str, *, listen: bool, tls_only: bool = True) -> dict[str, Any]:
    """The TLS settings of ``node`` as ``{config key path: value}``.

    ``listen=True`` (a router) gives both the listener's and the connector's pair, since a router
    may also connect to another router; ``listen=False`` only the connector's. Paths are made
    absolute: Zenoh resolves relative ones against the process's working directory. Raises
    ``FileNotFoundError`` naming the file when a certificate or key is missing, because Zenoh
    would only report "Unable to connect" much later.
    """
    validate_segment(node, "node")
    certs_dir = Path(certs_dir).resolve()
    pem, key = node_paths(certs_dir, node)
    ca = certs_dir / "ca.pem"
    for path in (ca, pem, key):
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: TLS file missing (make it with python -m services.certs --out {certs_dir})"
            )
    out: dict[str, Any] = {f"{_TLS}/root_ca_certificate": str(ca), f"{_TLS}/enable_mtls": True}
    if listen:
        out[f"{_TLS}/listen_certificate"] = str(pem)
        out[f"{_TLS}/listen_private_key"] = str(key)
    out[f"{_TLS}/connect_certificate"] = str(pem)
    out[f"{_TLS}/connect_private_key"] = str(key)
    if tls_only:
        out["transport/link/protocols"] = ["tls"]
    return out


def tls_cfg(certs_dir: Path, node: str, *, listen: bool, tls_only: bool = True) -> list[str]:
    """``KEY:JSON5`` entries (for ``ZenohSection.cfg`` / ``--cfg``) that put ``node`` on mTLS.

    Endpoints must then be ``tls/<host>:<port>``; the host a client connects to must be one of the
    server certificate's names (``<node>``, ``localhost`` or ``127.0.0.1``). A peer listens by
    default on TCP, which ``tls_only`` refuses: give it a ``tls/`` listen endpoint and
    ``listen=True``. A client with a bad certificate fails in ``zenoh.open`` ("Unable to connect");
    a peer opens anyway and stays alone, so services that must be on the network use client mode.
    """
    return [
        f"{k}:{json.dumps(v)}"
        for k, v in tls_settings(certs_dir, node, listen=listen, tls_only=tls_only).items()
    ]


def _rule(rid: str, flow: str, messages: Iterable[str], keys: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def access_control(
    edges: list[str],
    site: str,
    *,
    scheduler: str = "scheduler",
    cloud: str = "cloud",
    operators: Iterable[str] = ("operator",),
    routers: Iterable[str] = ("router", "router-edge", "router-cloud"),
) -> dict[str, Any]:
    """The router's ``access_control`` block (a dict) for one site; see the module docstring.

    Every name is a certificate common name and must be a valid key segment; a name may hold
    only one role (a certificate that is both an edge and the cloud would get the union).
    """
    validate_segment(site, "site")
    operators, routers = list(operators), list(routers)
    names = [*edges, scheduler, cloud, *operators, *routers]
    for n in names:
        validate_segment(n, "certificate common name")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"access_control: names given more than one role: {dupes}")
    if not edges:
        raise ValueError("access_control: at least one edge id is needed")

    P = f"{ROOT}/{site}"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def node_common(n: str) -> list[dict[str, Any]]:
        """What every service node does: its status queryable, its liveliness token."""
        # A query, and every reply to it, is matched by the query's key, so the operators'
        # ``status/*`` has to be allowed next to the node's own key.
        status = [f"{P}/status/{n}", f"{P}/status/*"]
        return [
            _rule(f"{n}-status-decl-in", "ingress", ["declare_queryable"], [f"{P}/status/{n}"]),
            _rule(f"{n}-status-reply-in", "ingress", ["reply"], status),
            _rule(f"{n}-status-out", "egress", ["query"], status),
            _rule(f"{n}-alive-in", "ingress", ["liveliness_token"], [f"{P}/alive/{n}"]),
        ]

    def alive_watch(n: str) -> list[dict[str, Any]]:
        """Watching the other nodes' liveliness: an edge notices its offload target die, the
        scheduler a node it placed work on (tokens carry only node ids)."""
        return [
            _rule(f"{n}-alive-watch-in", "ingress", ["declare_liveliness_subscriber"], [f"{P}/alive/*"]),
            _rule(f"{n}-alive-watch-out", "egress", ["liveliness_token"], [f"{P}/alive/*"]),
        ]

    def edge_reads(e: str) -> list[str]:
        """An edge's decisions; as a peer (placement ``peer:<e>``), the frames offloaded to it and
        the acks of the origins whose fragments it relays (``ack/*``: acks carry only ids and
        sequence numbers), and (placement ``cloud-via:<e>``) the frames it forwards to the cloud;
        as an origin, its peers' session-closed messages."""
        return [
            f"{P}/decision/{e}",
            f"{P}/ack/{e}",
            f"{P}/ack/*",
            f"{P}/edge/*/peer/{e}/frames",
            f"{P}/edge/*/peer/{e}/forward",
            f"{P}/edge/*/peer/{e}/done",
        ]

    def grant(n: str, own: list[dict[str, Any]]) -> None:
        rules.extend(own)
        subjects.append({"id": f"cn-{n}", "cert_common_names": [n]})
        policies.append({"id": f"policy-{n}", "rules": [r["id"] for r in own], "subjects": [f"cn-{n}"]})

    for e in edges:
        grant(
            e,
            [
                *node_common(e),
                *alive_watch(e),
                _rule(f"{e}-put-in", "ingress", ["put"], [f"{P}/edge/{e}/**", f"{P}/telemetry/{e}"]),
                _rule(f"{e}-sub-in", "ingress", ["declare_subscriber"], edge_reads(e)),
                _rule(f"{e}-put-out", "egress", ["put"], edge_reads(e)),
                # How far its stream is stored, asked of the cloud when it starts.
                _rule(f"{e}-head-query-in", "ingress", ["query"], [f"{P}/edge/{e}/stream"]),
                _rule(f"{e}-head-reply-out", "egress", ["reply"], [f"{P}/edge/{e}/stream"]),
            ],
        )
    s = scheduler
    grant(
        s,
        [
            *node_common(s),
            *alive_watch(s),
            _rule(f"{s}-put-in", "ingress", ["put"], [f"{P}/decision/*", f"{P}/telemetry/{s}"]),
            _rule(f"{s}-sub-in", "ingress", ["declare_subscriber"], [f"{P}/telemetry/*"]),
            _rule(f"{s}-put-out", "egress", ["put"], [f"{P}/telemetry/*"]),
        ],
    )
    c = cloud
    served = [f"{P}/mesh", f"{P}/control/{c}/*", f"{P}/edge/*/stream"]
    grant(
        c,
        [
            *node_common(c),
            _rule(f"{c}-put-in", "ingress", ["put"], [f"{P}/ack/*", f"{P}/mesh", f"{P}/telemetry/{c}"]),
            _rule(f"{c}-sub-in", "ingress", ["declare_subscriber"], [f"{P}/edge/**"]),
            _rule(f"{c}-put-out", "egress", ["put"], [f"{P}/edge/**"]),
            _rule(f"{c}-serve-in", "ingress", ["declare_queryable", "reply"], served),
            _rule(f"{c}-serve-out", "egress", ["query"], served),
        ],
    )
    watched = [f"{P}/mesh", f"{P}/telemetry/*", f"{P}/decision/*"]
    asked = [f"{P}/status/*", f"{P}/mesh", f"{P}/control/**"]
    for o in operators:
        grant(
            o,
            [
                _rule(f"{o}-query-in", "ingress", ["query"], asked),
                _rule(f"{o}-reply-out", "egress", ["reply"], asked),
                _rule(
                    f"{o}-alive-in",
                    "ingress",
                    ["liveliness_query", "declare_liveliness_subscriber"],
                    [f"{P}/alive/*"],
                ),
                _rule(f"{o}-alive-out", "egress", ["liveliness_token", "reply"], [f"{P}/alive/*"]),
                _rule(f"{o}-sub-in", "ingress", ["declare_subscriber"], watched),
                _rule(f"{o}-put-out", "egress", ["put"], watched),
            ],
        )
    for r in routers:
        grant(
            r,
            [
                _rule(f"{r}-all-in", "ingress", ALL_MESSAGES, [f"{P}/**"]),
                _rule(f"{r}-all-out", "egress", ALL_MESSAGES, [f"{P}/**"]),
            ],
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def access_control_cfg(edges: list[str], site: str, **roles: Any) -> list[str]:
    """``access_control`` as one ``KEY:JSON5`` entry for the router's ``ZenohSection.cfg``.

    ``roles`` are ``access_control``'s keyword arguments (scheduler, cloud, operators, routers).
    """
    return [f"access_control:{json.dumps(access_control(edges, site, **roles), separators=(',', ':'))}"]


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"a/b/c": v}`` -> ``{"a": {"b": {"c": v}}}``."""
    out: dict[str, Any] = {}
    for path, value in flat.items():
        node = out
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v
    return base


def router_config(
    certs_dir: Path | str,
    node: str,
    *,
    listen: list[str],
    connect: list[str] | None = None,
    edges: list[str] | None = None,
    site: str = "local",
    **roles: Any,
) -> dict[str, Any]:
    """A whole router configuration: mTLS on ``listen`` (and ``connect``), access control for
    ``edges`` (none when ``edges`` is None). ``certs_dir`` is used as given (not resolved), so a
    template can name the path the files have inside a container."""
    d = str(certs_dir).rstrip("/")
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect or [])},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{d}/ca.pem",
                    "listen_certificate": f"{d}/{node}.pem",
                    "listen_private_key": f"{d}/{node}.key",
                    "connect_certificate": f"{d}/{node}.pem",
                    "connect_private_key": f"{d}/{node}.key",
                    "enable_mtls": True,
                },
            }
        },
    }
    if edges is not None:
        cfg["access_control"] = access_control(edges, site, **roles)
    return cfg


def client_config(certs_dir: Path | str, node: str, *, connect: list[str]) -> dict[str, Any]:
    """A whole client configuration for ``node`` on mTLS (paths used as given, as above)."""
    d = str(certs_dir).rstrip("/")
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{d}/ca.pem",
                    "connect_certificate": f"{d}/{node}.pem",
                    "connect_private_key": f"{d}/{node}.key",
                    "enable_mtls": True,
                },
            }
        },
    }


_HEADER = (
    "// Generated by `python -m services.security`: edit services/security.py, not this file.\n// {what}\n"
)


def write_templates(
    out_dir: Path,
    *,
    certs_dir: str = "/certs",
    edges: list[str] | None = None,
    site: str = "local",
    port: int = 7447,
) -> list[Path]:
    """Write the deployment's Zenoh configs to ``out_dir`` (JSON5 = JSON with comments).

    ``router.json5`` (mTLS + access control, listening on ``tls/0.0.0.0:<port>``) and
    ``client-<node>.json5`` for the cloud, the scheduler, the operator and every edge, each
    connecting to ``tls/router:<port>`` with its own certificate from ``certs_dir``.
    """
    edges = edges if edges is not None else [f"edge{i}" for i in range(8)]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def dump(name: str, what: str, cfg: dict[str, Any]) -> None:
        path = out_dir / name
        path.write_text(_HEADER.format(what=what) + json.dumps(cfg, indent=2) + "\n")
        written.append(path)

    dump(
        "router.json5",
        f"Zenoh router: mTLS only, access control for site {site!r}, edges {', '.join(edges)}.",
        router_config(certs_dir, "router", listen=[f"tls/0.0.0.0:{port}"], edges=edges, site=site),
    )
    for node in ["cloud", "scheduler", "operator", *edges]:
        dump(
            f"client-{node}.json5",
            f"Zenoh client {node!r}: mTLS to the router with certificate CN={node}.",
            client_config(certs_dir, node, connect=[f"tls/router:{port}"]),
        )
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m services.security --out deploy/zenoh [--certs /certs] [--edges ...]``."""
    ap = argparse.ArgumentParser(prog="python -m services.security", description=write_templates.__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--certs", default="/certs", help="certificate directory as the nodes see it")
    ap.add_argument("--edges", nargs="+", default=None, help="edge ids (default edge0..edge7)")
    ap.add_argument("--site", default="local")
    ap.add_argument("--port", type=int, default=7447)
    a = ap.parse_args(argv)
    try:
        paths = write_templates(a.out, certs_dir=a.certs, edges=a.edges, site=a.site, port=a.port)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(paths)} files to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
