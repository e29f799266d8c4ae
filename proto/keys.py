"""Zenoh key-expression builders and parsers for edgerecon.

All keys live under ``edgerecon/v1/<site>/``. Every variable segment (site, edge id, node id,
verb) must match ``^[A-Za-z0-9_-]{1,64}$``: a ``/`` would add a level and ``* $ # ?`` are Zenoh
wildcard / reserved characters, so an id carrying one could subscribe to, or overwrite, keys that
are not its own. Builders refuse such ids; parsers refuse keys that do not have the exact shape.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from proto.errors import BadKey

__all__ = [
    "ROOT",
    "Keys",
    "edge_id_from_key",
    "node_id_from_key",
    "parse_fragment_key",
    "parse_peer_done_key",
    "parse_relay_fragment_key",
    "parse_relay_frames_key",
    "validate_segment",
]

ROOT = "edgerecon/v1"
_SEGMENT = re.compile(r"[A-Za-z0-9_-]{1,64}")
_SEQ = re.compile(r"0|[1-9][0-9]{0,19}")
_NODE_KINDS = ("telemetry", "status", "alive")
_EDGE_KINDS = ("decision", "ack")


def validate_segment(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid single key segment, else raise ``BadKey``."""
    if not isinstance(value, str) or _SEGMENT.fullmatch(value) is None:
        raise BadKey(
            f"{what} must match [A-Za-z0-9_-]{{1,64}} (no '/', '*', '$', '#', '?', not empty), got {value!r}"
        )
    return value


def _seq(seq: int) -> str:
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= MAX_SEQ:
        raise BadKey(f"seq must be an int in [0, {MAX_SEQ}], got {seq!r}")
    return str(seq)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one site (a deployment; several can share a router)."""

    site: str = "local"

    def __post_init__(self) -> None:
        validate_segment(self.site, "site")

    @property
    def prefix(self) -> str:
        """``edgerecon/v1/<site>``."""
        return f"{ROOT}/{self.site}"

    def fragment(self, edge_id: str, seq: int) -> str:
        """Where edge ``edge_id`` publishes its fragment number ``seq``."""
        return f"{self.prefix}/edge/{validate_segment(edge_id, 'edge_id')}/fragment/{_seq(seq)}"

    def stream_head(self, edge_id: str) -> str:
        """Where an edge asks the cloud how far its stream is stored (a queryable)."""
        return f"{self.prefix}/edge/{validate_segment(edge_id, 'edge_id')}/stream"

    def stream_heads_all(self) -> str:
        """Every edge's stream head (the cloud's queryable)."""
        return f"{self.prefix}/edge/*/stream"

    def fragments_all(self) -> str:
        """Every edge's fragments (the cloud subscribes here)."""
        return f"{self.prefix}/edge/*/fragment/*"

    def frames(self, edge_id: str) -> str:
        """Frames offloaded by ``edge_id`` (to a peer or the cloud)."""
        return f"{self.prefix}/edge/{validate_segment(edge_id, 'edge_id')}/frames"

    def frames_all(self) -> str:
        """Every edge's offloaded frames."""
        return f"{self.prefix}/edge/*/frames"

    def peer_frames(self, origin_id: str, peer_id: str) -> str:
        """Frames ``origin_id`` offloads to peer edge ``peer_id`` (placement ``peer:<peer_id>``).

        Under the origin's own ``edge/<origin>/`` so that the access control's "an edge puts only
        under its own keys" still holds; the cloud's ``edge/*/frames`` does not match it.
        """
        o = validate_segment(origin_id, "origin_id")
        return f"{self.prefix}/edge/{o}/peer/{validate_segment(peer_id, 'peer_id')}/frames"

    def peer_frames_for(self, peer_id: str) -> str:
        """Every edge's frames offloaded to ``peer_id`` (what that peer subscribes to)."""
        return f"{self.prefix}/edge/*/peer/{validate_segment(peer_id, 'peer_id')}/frames"

    def peer_forward(self, origin_id: str, peer_id: str) -> str:
        """Frames ``origin_id`` hands peer ``peer_id`` to forward to the cloud (placement
        ``cloud-via:<peer_id>``): under the origin's own keys, like ``peer_frames``."""
        o = validate_segment(origin_id, "origin_id")
        return f"{self.prefix}/edge/{o}/peer/{validate_segment(peer_id, 'peer_id')}/forward"

    def peer_forward_for(self, peer_id: str) -> str:
        """Every edge's frames for ``peer_id`` to forward (what that peer subscribes to)."""
        return f"{self.prefix}/edge/*/peer/{validate_segment(peer_id, 'peer_id')}/forward"

    def relay_frames(self, peer_id: str, origin_id: str) -> str:
        """``origin_id``'s offloaded frames as peer ``peer_id`` forwards them to the cloud, under
        the peer's own keys (the access control's "an edge puts only under its own keys")."""
        p = validate_segment(peer_id, "peer_id")
        return f"{self.prefix}/edge/{p}/relay/{validate_segment(origin_id, 'origin_id')}/frames"

    def relay_frames_all(self) -> str:
        """Every forwarded frame (the cloud subscribes here as well as to ``frames_all``)."""
        return f"{self.prefix}/edge/*/relay/*/frames"

    def peer_probe(self, origin_id: str) -> str:
        """Where an edge puts a probe payload to measure its local-network rate (nobody listens)."""
        return f"{self.prefix}/edge/{validate_segment(origin_id, 'origin_id')}/peer-probe"

    def peer_done(self, peer_id: str, origin_id: str) -> str:
        """Where peer ``peer_id`` tells ``origin_id`` that an offload session is closed."""
        p = validate_segment(peer_id, "peer_id")
        return f"{self.prefix}/edge/{p}/peer/{validate_segment(origin_id, 'origin_id')}/done"

    def peer_done_for(self, origin_id: str) -> str:
        """Every peer's session-closed messages for ``origin_id`` (what the origin subscribes to)."""
        return f"{self.prefix}/edge/*/peer/{validate_segment(origin_id, 'origin_id')}/done"

    def relay_fragment(self, peer_id: str, origin_id: str, seq: int) -> str:
        """Fragment ``seq`` of ``origin_id``'s stream, fused and published by peer ``peer_id``."""
        p = validate_segment(peer_id, "peer_id")
        return f"{self.prefix}/edge/{p}/relay/{validate_segment(origin_id, 'origin_id')}/fragment/{_seq(seq)}"

    def relay_grant(self, origin_id: str) -> str:
        """Where ``origin_id`` names the peer that may relay its stream (``RelayGrant``): under
        its own keys, so that (access control on) no other edge can grant itself."""
        return f"{self.prefix}/edge/{validate_segment(origin_id, 'origin_id')}/relay-grant"

    def relay_grants_all(self) -> str:
        """Every edge's relay grant (the cloud subscribes here)."""
        return f"{self.prefix}/edge/*/relay-grant"

    def relay_fragments_all(self) -> str:
        """Every relayed fragment (the cloud subscribes here as well as to ``fragments_all``)."""
        return f"{self.prefix}/edge/*/relay/*/fragment/*"

    def telemetry(self, node_id: str) -> str:
        """Telemetry of ``node_id``."""
        return f"{self.prefix}/telemetry/{validate_segment(node_id, 'node_id')}"

    def telemetry_all(self) -> str:
        """Every node's telemetry (the scheduler subscribes here)."""
        return f"{self.prefix}/telemetry/*"

    def decision(self, edge_id: str) -> str:
        """The scheduler's decisions for ``edge_id``."""
        return f"{self.prefix}/decision/{validate_segment(edge_id, 'edge_id')}"

    def decisions_all(self) -> str:
        """Every edge's decisions."""
        return f"{self.prefix}/decision/*"

    def ack(self, edge_id: str) -> str:
        """The cloud's fragment acks for ``edge_id``."""
        return f"{self.prefix}/ack/{validate_segment(edge_id, 'edge_id')}"

    def acks_all(self) -> str:
        """Every edge's acks."""
        return f"{self.prefix}/ack/*"

    def mesh(self) -> str:
        """The global mesh (queryable: latest mesh; publication: update events)."""
        return f"{self.prefix}/mesh"

    def status(self, node_id: str) -> str:
        """The status queryable of ``node_id``."""
        return f"{self.prefix}/status/{validate_segment(node_id, 'node_id')}"

    def status_all(self) -> str:
        """Every node's status queryable."""
        return f"{self.prefix}/status/*"

    def alive(self, node_id: str) -> str:
        """The liveliness token of ``node_id``."""
        return f"{self.prefix}/alive/{validate_segment(node_id, 'node_id')}"

    def alive_all(self) -> str:
        """Every node's liveliness token."""
        return f"{self.prefix}/alive/*"

    def control(self, node_id: str, verb: str) -> str:
        """Control channel ``verb`` (e.g. ``stop``) of ``node_id``."""
        node = validate_segment(node_id, "node_id")
        return f"{self.prefix}/control/{node}/{validate_segment(verb, 'verb')}"

    def control_all(self, node_id: str) -> str:
        """Every control verb of ``node_id`` (what that node subscribes to)."""
        return f"{self.prefix}/control/{validate_segment(node_id, 'node_id')}/*"


MAX_SEQ = 2**63 - 1  # the largest seq (and frame index) a message may carry: SQLite's INTEGER


def _split(key: str) -> list[str]:
    if not isinstance(key, str):
        raise BadKey(f"key must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 4 or f"{parts[0]}/{parts[1]}" != ROOT:
        raise BadKey(f"key {key!r} is not under {ROOT}/<site>/")
    validate_segment(parts[2], "site")
    return parts


def parse_fragment_key(key: str) -> tuple[str, str, int]:
    """``edgerecon/v1/<site>/edge/<edge_id>/fragment/<seq>`` -> ``(site, edge_id, seq)``."""
    parts = _split(key)
    if len(parts) != 7 or parts[3] != "edge" or parts[5] != "fragment":
        raise BadKey(f"key {key!r} is not a fragment key ({ROOT}/<site>/edge/<edge_id>/fragment/<seq>)")
    edge_id = validate_segment(parts[4], "edge_id")
    if _SEQ.fullmatch(parts[6]) is None:
        raise BadKey(f"fragment key {key!r} has seq {parts[6]!r}, not a canonical non-negative integer")
    return parts[2], edge_id, _parsed_seq(parts[6], key)


def parse_relay_fragment_key(key: str) -> tuple[str, str, str, int]:
    """``edgerecon/v1/<site>/edge/<peer>/relay/<origin>/fragment/<seq>`` -> ``(site, peer, origin, seq)``."""
    parts = _split(key)
    if len(parts) != 9 or parts[3] != "edge" or parts[5] != "relay" or parts[7] != "fragment":
        raise BadKey(
            f"key {key!r} is not a relayed fragment key "
            f"({ROOT}/<site>/edge/<peer>/relay/<origin>/fragment/<seq>)"
        )
    peer_id = validate_segment(parts[4], "peer_id")
    origin_id = validate_segment(parts[6], "origin_id")
    if _SEQ.fullmatch(parts[8]) is None:
        raise BadKey(
            f"relayed fragment key {key!r} has seq {parts[8]!r}, not a canonical non-negative integer"
        )
    return parts[2], peer_id, origin_id, _parsed_seq(parts[8], key)


def parse_peer_done_key(key: str) -> tuple[str, str, str]:
    """``edgerecon/v1/<site>/edge/<peer>/peer/<origin>/done`` -> ``(site, peer, origin)``."""
    parts = _split(key)
    if len(parts) != 8 or parts[3] != "edge" or parts[5] != "peer" or parts[7] != "done":
        raise BadKey(f"key {key!r} is not a peer's answer key ({ROOT}/<site>/edge/<peer>/peer/<origin>/done)")
    return parts[2], validate_segment(parts[4], "peer_id"), validate_segment(parts[6], "origin_id")


def parse_relay_frames_key(key: str) -> tuple[str, str, str]:
    """``edgerecon/v1/<site>/edge/<peer>/relay/<origin>/frames`` -> ``(site, peer, origin)``."""
    parts = _split(key)
    if len(parts) != 8 or parts[3] != "edge" or parts[5] != "relay" or parts[7] != "frames":
        raise BadKey(
            f"key {key!r} is not a forwarded frames key ({ROOT}/<site>/edge/<peer>/relay/<origin>/frames)"
        )
    return parts[2], validate_segment(parts[4], "peer_id"), validate_segment(parts[6], "origin_id")


def _parsed_seq(text: str, key: str) -> int:
    """A key's canonical seq as an int, below ``MAX_SEQ`` (the store's signed 64-bit keys)."""
    seq = int(text)
    if seq > MAX_SEQ:
        raise BadKey(f"key {key!r} has seq {seq}, above the largest one stored ({MAX_SEQ})")
    return seq


def node_id_from_key(key: str) -> str:
    """The node id of a ``telemetry``, ``status`` or ``alive`` key."""
    parts = _split(key)
    if len(parts) != 5 or parts[3] not in _NODE_KINDS:
        raise BadKey(f"key {key!r} is not a {'/'.join(_NODE_KINDS)} key ({ROOT}/<site>/<kind>/<node_id>)")
    return validate_segment(parts[4], "node_id")


def edge_id_from_key(key: str) -> str:
    """The edge id of a ``decision``, ``ack``, ``frames``, ``stream`` or ``fragment`` key."""
    parts = _split(key)
    if len(parts) == 5 and parts[3] in _EDGE_KINDS:
        return validate_segment(parts[4], "edge_id")
    if len(parts) == 6 and parts[3] == "edge" and parts[5] in ("frames", "stream"):
        return validate_segment(parts[4], "edge_id")
    if len(parts) == 7 and parts[3] == "edge" and parts[5] == "fragment":
        return parse_fragment_key(key)[1]
    raise BadKey(f"key {key!r} is not a decision/ack/frames/fragment key")
