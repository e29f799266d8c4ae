"""Runtime shared by every service: Zenoh session set-up, logging, liveliness, status, shutdown."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from proto import Keys, NodeStatus, Telemetry, encode
from services.config import Settings, ZenohSection

BLOCK = zenoh.CongestionControl.BLOCK
RELIABLE = zenoh.Reliability.RELIABLE
ROUTER_RETRY_S = 1.0  # a client node's wait between tries to reach its router at start-up


class ZenohConfigError(ValueError):
    """The zenoh settings cannot make a session config (a bad endpoint, key or JSON5 value)."""


def zenoh_config(z: ZenohSection, node_id: str = "operator", site: str = "local") -> zenoh.Config:
    """A zenoh.Config from the config section (file first, then TLS and access control, then the
    explicit keys). ``node_id`` picks the TLS certificate (its common name is who the router's
    access control sees); tools that only watch use ``operator``."""
    from services.security import access_control_cfg, tls_cfg

    try:
        conf = zenoh.Config.from_file(str(z.config_file)) if z.config_file else zenoh.Config()
    except zenoh.ZError as e:
        raise ZenohConfigError(f"zenoh.config_file {z.config_file}: {zenoh_error_text(e)}") from None

    def put(what: str, key: str, value: str) -> None:
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as e:
            raise ZenohConfigError(f"{what}: {zenoh_error_text(e)}") from None

    put(f"zenoh.mode {z.mode}", "mode", json.dumps(z.mode))
    if z.connect:
        put(f"zenoh.connect {z.connect}", "connect/endpoints", json.dumps(z.connect))
    if z.listen:
        put(f"zenoh.listen {z.listen}", "listen/endpoints", json.dumps(z.listen))
    put("zenoh.multicast_scouting", "scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    # Read only: what it routes, never a way to change it; a zenoh.config_file decides itself.
    if z.mode == "router" and z.adminspace and z.config_file is None:
        put("zenoh.adminspace", "adminspace/enabled", "true")
        put("zenoh.adminspace", "adminspace/permissions", json.dumps({"read": True, "write": False}))
    extra: list[str] = []
    if z.tls_certs_dir is not None:
        extra += tls_cfg(z.tls_certs_dir, node_id, listen=z.mode == "router")
        if z.mode == "router" and z.access_control_edges is not None:
            extra += access_control_cfg(z.access_control_edges, site)
    for item in extra:
        key, value = item.split(":", 1)
        put(f"zenoh {key} (from zenoh.tls_certs_dir / access_control_edges)", key, value)
    for item in z.cfg:
        key, value = item.split(":", 1)
        put(f"zenoh.cfg entry {item!r}", key, value)
    return conf


def zenoh_error_text(e: BaseException) -> str:
    """Zenoh's own message out of a ZError, without its Rust debug wrapping and source paths."""
    text = str(e)
    m = re.search(r'msg: "(.*?)", location', text, flags=re.S) or re.match(r'Str\("(.*)"\)', text)
    if m:
        text = m.group(1)
    text = re.split(r" at /\S+", text)[0]
    return " ".join(text.replace("\\n", " ").split()) or type(e).__name__


def setup_logging(node_id: str, level: str = "INFO") -> None:
    """Logs carry the node id on every line."""
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s %(levelname)s [{node_id}] %(name)s: %(message)s",
        force=True,
    )


class Node:
    """A service process: a Zenoh session, a liveliness token, a status queryable, a stop event.

    Subclasses fill ``stats()`` and run their work in ``main_loop()``; SIGINT/SIGTERM set
    ``stop`` and the session is closed on the way out (an unclosed session can hang exit).
    """

    role = "edge"

    def __init__(self, settings: Settings, node_id: str, profile: str = "") -> None:
        self.settings = settings
        self.node_id = node_id
        self.profile = profile
        self.keys = Keys(settings.site)
        self.stop = threading.Event()
        self.state = "starting"
        self.started_unix_s = time.time()
        self.log = logging.getLogger(f"edgerecon.{self.role}")
        self.session: zenoh.Session | None = None
        self._token = None
        self._status_q = None

    # -- lifecycle ---------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            self.log.info("signal %s: shutting down", signal.Signals(signum).name)
            self.stop.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def open(self) -> zenoh.Session | None:
        """Join Zenoh. A client whose router is not up yet (a container started before the
        router, a router restarting) waits for it: it retries every ``ROUTER_RETRY_S`` seconds
        until the router answers or ``stop`` is set (then None). Zenoh's own client gives up at
        once with "Unable to connect". A router or peer that cannot open fails at once."""
        z = self.settings.zenoh
        conf = zenoh_config(z, self.node_id, self.settings.site)
        tries = 0
        while True:
            try:
                self.session = zenoh.open(conf)
                break
            except zenoh.ZError as e:
                if z.mode != "client":
                    raise
                tries += 1
                if tries == 1 or tries % 30 == 0:
                    self.log.warning(
                        "router %s not reachable (%s); retrying every %.0f s (%d tries so far)",
                        ",".join(z.connect) or "(scouted)",
                        str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__,
                        ROUTER_RETRY_S,
                        tries,
                    )
                if self.stop.wait(ROUTER_RETRY_S):
                    self.log.info("stopped while waiting for the router")
                    return None
                conf = zenoh_config(z, self.node_id, self.settings.site)
        if tries:
            self.log.info("router reachable after %d failed tries", tries)
        self._status_q = self.session.declare_queryable(self.keys.status(self.node_id), self._on_status)
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.node_id))
        self.log.info("joined zenoh as %s (zid %s)", self.settings.zenoh.mode, self.session.zid())
        return self.session

    def close(self) -> None:
        if self.session is not None:
            try:
                if self._token is not None:
                    self._token.undeclare()
                self.session.close()
            finally:
                self.session = None

    def run(self) -> int:
        self.install_signal_handlers()
        if self.open() is None:
            return 0
        try:
            self.state = "running"
            self.main_loop()
            return 0
        except Exception:
            self.state = "error"
            self.log.exception("fatal error")
            return 1
        finally:
            self.close()

    def main_loop(self) -> None:  # pragma: no cover - overridden
        self.stop.wait()

    # -- status ------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        return {}

    def status(self) -> NodeStatus:
        return NodeStatus(
            node_id=self.node_id,
            role=self.role,
            state=self.state,
            unix_s=time.time(),
            stats=_jsonable(self.stats()),
        )

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            # Under our own key: replies to a wildcard query then stay apart under Zenoh's default
            # consolidation (what `zenoh get 'edgerecon/**/status/**'` uses).
            query.reply(self.keys.status(self.node_id), encode(self.status()))
        except Exception as e:  # a status query must never take the node down
            self.log.warning("status reply failed: %s", e)

    def publish_telemetry(self, tel: Telemetry) -> None:
        assert self.session is not None
        self.session.put(self.keys.telemetry(self.node_id), encode(tel))

    def every(self, interval_s: float, fn: Callable[[], object]) -> threading.Thread:
        """Run ``fn`` every ``interval_s`` until stop (a daemon thread)."""

        def loop() -> None:
            while not self.stop.wait(interval_s):
                try:
                    fn()
                except Exception as e:
                    self.log.warning("periodic task failed: %s", e)

        t = threading.Thread(target=loop, daemon=True, name=f"{self.node_id}-periodic")
        t.start()
        return t


def _jsonable(v: Any) -> Any:
    """Plain JSON values for status stats (numpy scalars and tuples become floats and lists)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, int):
        return int(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f if f == f and abs(f) != float("inf") else None


def cpu_load() -> float:
    """1-minute load average per core (0 where unavailable)."""
    try:
        return os.getloadavg()[0] / max(1, os.cpu_count() or 1)
    except OSError:
        return 0.0


def query_statuses(session: zenoh.Session, keys: Keys, timeout_s: float = 2.0) -> dict[str, NodeStatus]:
    """Ask every node for its status; undecodable replies are skipped."""
    from proto import decode

    out: dict[str, NodeStatus] = {}
    # Every queryable must answer, not only the best-matching one (Zenoh's default target).
    replies = session.get(
        keys.status_all(),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for rep in replies:
        if rep.ok is None:
            continue
        try:
            st = decode(rep.ok.payload.to_bytes(), NodeStatus)
        except ValueError:
            continue
        out[st.node_id] = st
    return out
