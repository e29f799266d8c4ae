"""Certificates, Zenoh mutual TLS and the router's access control, on real Zenoh over loopback.

Each test starts an in-process router on a free port and clients connecting to it; every
session is closed explicitly. "Never delivered" is asserted without long sleeps: the denied
message is followed by an allowed one from the same sender on the same link (a barrier), and
Zenoh delivers one sender's reliable messages in order, so once the barrier is in, the denied
message would have been too.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from proto import Keys
from services.certs import DEFAULT_NODES, CertError, make_certs
from services.security import (
    ALL_MESSAGES,
    access_control,
    access_control_cfg,
    client_config,
    router_config,
    tls_cfg,
    write_templates,
)

REPO = Path(__file__).resolve().parents[1]
SITE = "sec"
K = Keys(SITE)
NODES = ["router", "edge0", "edge1", "cloud", "scheduler", "operator", "intruder"]
DELIVERY_TIMEOUT_S = 5.0


# ------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    make_certs(d, NODES, days=2)
    return d


@pytest.fixture(scope="module")
def rogue_certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another CA, with certificates that carry the very same names."""
    d = tmp_path_factory.mktemp("rogue")
    make_certs(d, ["edge0", "router"], days=2)
    return d


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def config(mode: str, entries: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for item in entries:
        key, value = item.split(":", 1)
        conf.insert_json5(key, value)
    return conf


@contextlib.contextmanager
def tls_router(certs: Path, *, acl: bool = False) -> Iterator[int]:
    port = free_port()
    entries = [f'listen/endpoints:["tls/127.0.0.1:{port}"]', *tls_cfg(certs, "router", listen=True)]
    if acl:
        entries += access_control_cfg(["edge0", "edge1"], SITE)
    session = zenoh.open(config("router", entries))
    try:
        yield port
    finally:
        session.close()


def client_entries(port: int, certs: Path, node: str, *, proto: str = "tls") -> list[str]:
    return [f'connect/endpoints:["{proto}/127.0.0.1:{port}"]', *tls_cfg(certs, node, listen=False)]


@contextlib.contextmanager
def clients(port: int, certs: Path, names: list[str]) -> Iterator[dict[str, zenoh.Session]]:
    sessions: dict[str, zenoh.Session] = {}
    try:
        for n in names:
            sessions[n] = zenoh.open(config("client", client_entries(port, certs, n)))
        yield sessions
    finally:
        for s in sessions.values():
            s.close()


class Inbox:
    """What one subscriber received (keys, payloads), with a bounded wait."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cv = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cv:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cv.notify_all()

    def wait_for(
        self, pred: Callable[[list[tuple[str, bytes]]], bool], timeout_s: float = DELIVERY_TIMEOUT_S
    ) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not pred(self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def wait_payload(self, payload: bytes) -> bool:
        return self.wait_for(lambda items: any(p == payload for _, p in items))

    def payloads(self) -> set[bytes]:
        with self._cv:
            return {p for _, p in self.items}


def subscribe(session: zenoh.Session, key: str, inbox: Inbox | None = None) -> tuple[zenoh.Subscriber, Inbox]:
    inbox = inbox if inbox is not None else Inbox()
    return session.declare_subscriber(key, inbox), inbox


def wait_routed(sender: zenoh.Session, key: str, inbox: Inbox) -> None:
    """Subscriptions propagate asynchronously: put probes until one arrives."""
    deadline = time.monotonic() + DELIVERY_TIMEOUT_S
    n = 0
    while time.monotonic() < deadline:
        sender.put(key, f"probe-{n}".encode())
        n += 1
        if inbox.wait_for(lambda items: any(p.startswith(b"probe-") for _, p in items), timeout_s=0.1):
            return
    raise AssertionError(f"nothing arrived on {key} within {DELIVERY_TIMEOUT_S} s")


# ----------------------------------------------------------------------------------- certificates


def test_make_certs_layout_names_and_permissions(certs: Path) -> None:
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for node in NODES:
        cert = x509.load_pem_x509_certificate((certs / f"{node}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == node
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {node, "localhost"}
        assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE((certs / f"{node}.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((certs / "ca.key").stat().st_mode) == 0o600
    assert {"router", "router-edge", "router-cloud", "cloud", "scheduler", "edge", "edge7"} <= set(
        DEFAULT_NODES
    )


def test_make_certs_is_idempotent_and_extends(tmp_path: Path) -> None:
    first = make_certs(tmp_path, ["edge0"])
    assert first["created"] == ["ca", "edge0"]
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    again = make_certs(tmp_path, ["edge0", "edge1"])
    assert again["created"] == ["edge1"]
    assert all((tmp_path / name).read_bytes() == data for name, data in before.items())
    assert again["nodes"]["edge0"] == {"cert": tmp_path / "edge0.pem", "key": tmp_path / "edge0.key"}
    forced = make_certs(tmp_path, ["edge0"], overwrite=True)
    assert forced["created"] == ["ca", "edge0"]
    assert (tmp_path / "ca.pem").read_bytes() != before["ca.pem"]


def test_make_certs_refuses_foreign_and_bad_input(tmp_path: Path, rogue_certs: Path) -> None:
    make_certs(tmp_path, ["edge0"])
    shutil.copy(rogue_certs / "edge0.pem", tmp_path / "edge0.pem")
    with pytest.raises(CertError, match=r"edge0\.pem was not issued by"):
        make_certs(tmp_path, ["edge0"])
    shutil.copy(rogue_certs / "edge0.key", tmp_path / "edge0.key")
    make_certs(tmp_path, ["edge1"])  # other nodes are unaffected
    for bad in (["a/b"], ["edge*"], [""], ["ca"], []):
        with pytest.raises(CertError):
            make_certs(tmp_path / "x", bad)
    with pytest.raises(CertError, match="days"):
        make_certs(tmp_path / "y", ["edge0"], days=0)
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "ca.pem").write_bytes((tmp_path / "ca.pem").read_bytes())
    with pytest.raises(CertError, match="without its pair"):
        make_certs(lone, ["edge0"])
    (tmp_path / "edge1.pem").write_text("not a certificate")
    with pytest.raises(CertError, match="not a PEM certificate"):
        make_certs(tmp_path, ["edge1"])


def test_certs_command_line(tmp_path: Path) -> None:
    py = sys.executable
    out = tmp_path / "c"
    r = subprocess.run(
        [py, "-m", "services.certs", "--out", str(out), "--nodes", "router", "edge0"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert "created ca, router, edge0" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "ca.key",
        "ca.pem",
        "edge0.key",
        "edge0.pem",
        "router.key",
        "router.pem",
    ]
    r = subprocess.run(
        [py, "-m", "services.certs", "--out", str(out), "--nodes", "bad/name"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert r.returncode == 2
    assert r.stderr.startswith("error: node name must match") and "Traceback" not in r.stderr


def test_tls_cfg_entries(certs: Path) -> None:
    listen = dict(e.split(":", 1) for e in tls_cfg(certs, "router", listen=True))
    assert json.loads(listen["transport/link/tls/listen_certificate"]) == str(certs.resolve() / "router.pem")
    assert json.loads(listen["transport/link/tls/listen_private_key"]) == str(certs.resolve() / "router.key")
    assert json.loads(listen["transport/link/tls/enable_mtls"]) is True
    assert json.loads(listen["transport/link/protocols"]) == ["tls"]
    conn = dict(e.split(":", 1) for e in tls_cfg(certs, "edge0", listen=False, tls_only=False))
    assert set(conn) == {
        "transport/link/tls/root_ca_certificate",
        "transport/link/tls/enable_mtls",
        "transport/link/tls/connect_certificate",
        "transport/link/tls/connect_private_key",
    }
    with pytest.raises(FileNotFoundError, match=r"nobody\.pem"):
        tls_cfg(certs, "nobody", listen=False)


# ------------------------------------------------------------------------------------------ TLS


def test_valid_client_round_trip_over_mtls(certs: Path) -> None:
    with tls_router(certs) as port, clients(port, certs, ["edge0", "cloud"]) as s:
        assert len(list(s["edge0"].info.routers_zid())) == 1
        sub, inbox = subscribe(s["cloud"], K.fragments_all())
        wait_routed(s["edge0"], K.fragment("edge0", 1), inbox)
        s["edge0"].put(K.fragment("edge0", 2), b"fragment-2")
        assert inbox.wait_payload(b"fragment-2")
        sub.undeclare()


def _open_fails(entries: list[str]) -> str:
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError) as err:
        zenoh.open(config("client", entries)).close()
    assert time.monotonic() - t0 < 10.0
    return str(err.value)


def test_client_without_certificate_cannot_connect(certs: Path) -> None:
    with tls_router(certs) as port:
        ca = f"transport/link/tls/root_ca_certificate:{json.dumps(str(certs / 'ca.pem'))}"
        endpoint = f'connect/endpoints:["tls/127.0.0.1:{port}"]'
        for mtls in ("false", "true"):
            msg = _open_fails([endpoint, ca, f"transport/link/tls/enable_mtls:{mtls}"])
            assert "Unable to connect" in msg
        # Holding a certificate is not enough: without enable_mtls the client never sends it.
        entries = [*client_entries(port, certs, "edge0"), "transport/link/tls/enable_mtls:false"]
        assert "Unable to connect" in _open_fails(entries)


def test_certificate_from_another_ca_cannot_connect(certs: Path, rogue_certs: Path) -> None:
    with tls_router(certs) as port:
        # The same name under a different CA: the router refuses the client's certificate.
        assert "Unable to connect" in _open_fails(client_entries(port, rogue_certs, "edge0"))
        # A valid client certificate, but trusting another CA: the client refuses the router.
        entries = [
            *client_entries(port, certs, "edge0"),
            f"transport/link/tls/root_ca_certificate:{json.dumps(str(rogue_certs / 'ca.pem'))}",
        ]
        assert "Unable to connect" in _open_fails(entries)
        with clients(port, certs, ["edge1"]) as s:  # and the router still serves valid clients
            assert len(list(s["edge1"].info.routers_zid())) == 1
        # A peer does not fail at open (peers retry in the background): it just has no router.
        peer = zenoh.open(
            config(
                "peer",
                [
                    f'connect/endpoints:["tls/127.0.0.1:{port}"]',
                    'listen/endpoints:["tls/127.0.0.1:0"]',
                    *tls_cfg(rogue_certs, "edge0", listen=True),
                ],
            )
        )
        try:
            assert list(peer.info.routers_zid()) == [] and list(peer.info.peers_zid()) == []
        finally:
            peer.close()


def test_plain_tcp_client_cannot_join_tls_router(certs: Path) -> None:
    with tls_router(certs) as port:
        plain = [f'connect/endpoints:["tcp/127.0.0.1:{port}"]']
        assert "Unable to connect" in _open_fails(plain)
        # The TLS-only client refuses to even open a TCP link.
        assert "Unable to connect" in _open_fails(client_entries(port, certs, "edge0", proto="tcp"))


# ------------------------------------------------------------------------------ access control


def test_access_control_block_shape() -> None:
    acl = access_control(["edge0", "edge1"], SITE)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    for r in acl["rules"]:
        assert r["permission"] == "allow" and set(r["messages"]) <= set(ALL_MESSAGES)
        assert all(k.startswith(f"edgerecon/v1/{SITE}/") for k in r["key_exprs"])
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["cn-edge0"] == ["edge0"]
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(ids) and set(p["subjects"]) <= set(subjects)
    edge_put = next(r for r in acl["rules"] if r["id"] == "edge0-put-in")
    assert edge_put["key_exprs"] == [
        f"edgerecon/v1/{SITE}/edge/edge0/**",
        f"edgerecon/v1/{SITE}/telemetry/edge0",
    ]
    puts_decision = [
        r["id"]
        for r in acl["rules"]
        if r["flows"] == ["ingress"]
        and "put" in r["messages"]
        and any("/decision/" in k for k in r["key_exprs"])
    ]
    assert puts_decision == ["scheduler-put-in"]
    with pytest.raises(ValueError, match="more than one role"):
        access_control(["cloud"], SITE)
    with pytest.raises(ValueError, match="at least one edge"):
        access_control([], SITE)
    with pytest.raises(ValueError):
        access_control(["edge/0"], SITE)


def test_edge_may_publish_only_under_its_own_keys(certs: Path) -> None:
    names = ["edge0", "edge1", "cloud", "scheduler", "operator"]
    with tls_router(certs, acl=True) as port, clients(port, certs, names) as s:
        frag_sub, frags = subscribe(s["cloud"], f"{K.prefix}/edge/**")
        tel_sub, tels = subscribe(s["scheduler"], K.telemetry_all())
        wait_routed(s["edge0"], K.fragment("edge0", 0), frags)
        wait_routed(s["edge1"], K.telemetry("edge1"), tels)

        e0 = s["edge0"]
        e0.put(K.fragment("edge1", 5), b"forged-fragment")  # another edge's key
        e0.put(K.frames("edge1"), b"forged-frames")
        e0.put(K.telemetry("edge1"), b"forged-telemetry")
        e0.put(K.fragment("edge0", 5), b"own-fragment")  # barrier on the same link
        e0.put(K.telemetry("edge0"), b"own-telemetry")
        assert frags.wait_payload(b"own-fragment")
        assert tels.wait_payload(b"own-telemetry")
        assert not {b"forged-fragment", b"forged-frames"} & frags.payloads()
        assert b"forged-telemetry" not in tels.payloads()
        frag_sub.undeclare()
        tel_sub.undeclare()


def test_only_scheduler_publishes_decisions_and_only_cloud_acks(certs: Path) -> None:
    names = ["edge0", "edge1", "cloud", "scheduler", "operator"]
    with tls_router(certs, acl=True) as port, clients(port, certs, names) as s:
        dec_sub, decisions = subscribe(s["edge1"], K.decision("edge1"))
        ack_sub, acks = subscribe(s["edge1"], K.ack("edge1"))
        spy_sub, spied = subscribe(s["edge0"], K.decision("edge1"))  # someone else's decisions
        watch_sub, watched = subscribe(s["operator"], K.decisions_all())
        tel_sub, _ = subscribe(s["operator"], K.telemetry_all(), watched)  # one inbox, one link
        wait_routed(s["scheduler"], K.decision("edge1"), decisions)
        wait_routed(s["cloud"], K.ack("edge1"), acks)
        wait_routed(s["edge0"], K.telemetry("edge0"), watched)

        e0 = s["edge0"]
        e0.put(K.decision("edge1"), b"forged-decision")
        e0.put(K.ack("edge1"), b"forged-ack")
        e0.put(K.telemetry("edge0"), b"barrier")
        assert watched.wait_payload(b"barrier")  # the router has handled edge0's puts
        s["scheduler"].put(K.decision("edge1"), b"real-decision")
        s["cloud"].put(K.ack("edge1"), b"real-ack")
        assert decisions.wait_payload(b"real-decision")
        assert acks.wait_payload(b"real-ack")
        assert b"forged-decision" not in decisions.payloads() | watched.payloads()
        assert b"forged-ack" not in acks.payloads()
        assert watched.wait_payload(b"real-decision")  # operators may watch decisions (may lag)
        assert not {p for p in spied.payloads() if not p.startswith(b"forged")}  # edge0 sees none of edge1's
        for sub in (dec_sub, ack_sub, spy_sub, watch_sub, tel_sub):
            sub.undeclare()


def test_unknown_common_name_gets_nothing_and_status_works(certs: Path) -> None:
    names = ["edge0", "edge1", "cloud", "operator", "intruder"]
    with tls_router(certs, acl=True) as port, clients(port, certs, names) as s:
        queryables = [
            s[n].declare_queryable(K.status(n), lambda q, n=n: q.reply(q.key_expr, n.encode()))
            for n in ("edge0", "cloud")
        ]
        fake = s["edge1"].declare_queryable(K.status("edge0"), lambda q: q.reply(q.key_expr, b"fake"))
        tokens = [s[n].liveliness().declare_token(K.alive(n)) for n in ("edge0", "cloud")]
        tokens.append(s["edge1"].liveliness().declare_token(K.alive("edge9")))
        spy_sub, spied = subscribe(s["intruder"], f"{K.prefix}/**")
        frag_sub, frags = subscribe(s["cloud"], f"{K.prefix}/edge/**")
        wait_routed(s["edge0"], K.fragment("edge0", 0), frags)

        s["intruder"].put(K.fragment("edge0", 1), b"intruder-fragment")
        s["edge0"].put(K.fragment("edge0", 2), b"after")
        assert frags.wait_payload(b"after")
        assert b"intruder-fragment" not in frags.payloads()
        assert spied.payloads() == {b"intruder-fragment"}  # only its own put, delivered locally

        def ask(who: str) -> list[bytes]:
            replies = s[who].get(
                K.status_all(),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=1.0,
            )
            return sorted(r.ok.payload.to_bytes() for r in replies if r.ok is not None)

        assert ask("operator") == [b"cloud", b"edge0"]  # edge1's forged queryable was refused
        assert ask("intruder") == []
        alive = {
            str(r.ok.key_expr) for r in s["operator"].liveliness().get(K.alive_all(), timeout=1.0) if r.ok
        }
        assert alive == {K.alive("edge0"), K.alive("cloud")}
        for x in (*queryables, fake, *tokens, spy_sub, frag_sub):
            x.undeclare()


# ------------------------------------------------------------------------------------ templates


def test_templates_are_current_and_parse(tmp_path: Path) -> None:
    written = write_templates(tmp_path / "zenoh")
    committed = REPO / "deploy" / "zenoh"
    assert sorted(p.name for p in written) == sorted(p.name for p in committed.glob("*.json5"))
    for path in written:
        stale = f"deploy/zenoh/{path.name} is stale: run python -m services.security --out deploy/zenoh"
        assert path.read_text() == (committed / path.name).read_text(), stale
        conf = zenoh.Config.from_file(str(committed / path.name))
        assert json.loads(str(conf))["transport"]["link"]["tls"]["enable_mtls"] is True
    router = json.loads(str(zenoh.Config.from_file(str(committed / "router.json5"))))
    assert router["access_control"]["enabled"] is True
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert router_config("/certs", "router", listen=["tls/0.0.0.0:7447"])["transport"]["link"][
        "protocols"
    ] == ["tls"]
    assert (
        client_config("/c/", "edge0", connect=["tls/router:7447"])["transport"]["link"]["tls"][
            "connect_certificate"
        ]
        == "/c/edge0.pem"
    )


@pytest.mark.integration
def test_a_tls_run_gives_each_node_only_its_own_key(tmp_path: Path) -> None:
    """``run --tls`` made one folder with every node's key and the CA's and gave it to every
    node: an edge that read ``cloud.key`` could be the cloud, and ``ca.key`` mints any name (the
    security review). Each node now gets ``ca.pem`` and its own pair only, the shared folder keeps
    only the operator's; the run still works."""
    from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
    from edge_node.sources.tum import write_tum_folder
    from services.config import Settings
    from services.orchestrator import free_port, run_local

    src = SyntheticSource(SyntheticConfig.from_preset("room", frames=30, width=160, height=120, laps=0.3))
    write_tum_folder(tmp_path / "scene", src, fps_hz=src.fps_hz)
    settings = Settings()
    settings.run.quiet = True
    settings.run.tls = True
    settings.run.port = free_port()
    report = run_local(settings, str(tmp_path / "scene"), tmp_path / "out", n_edges=2)
    assert report["cloud"]["fragments_fused"] >= 2
    configs = sorted((tmp_path / "out" / "run" / "configs").glob("*.json"))
    assert {c.stem for c in configs} == {"router", "scheduler", "cloud", "edge0", "edge1"}
    for c in configs:
        folder = Path(json.loads(c.read_text())["zenoh"]["tls_certs_dir"])
        assert sorted(p.name for p in folder.iterdir()) == sorted(
            ["ca.pem", f"{c.stem}.pem", f"{c.stem}.key"]
        )
        assert stat.S_IMODE((folder / f"{c.stem}.key").stat().st_mode) == 0o600
    shared = tmp_path / "out" / "run" / "certs"  # the operator's: no other key, nor the CA's
    assert sorted(p.name for p in shared.glob("*.key")) == ["operator.key"]
