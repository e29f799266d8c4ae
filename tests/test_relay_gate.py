"""The cloud takes relayed fragments and frames only from the peer their origin named
(services/relay_gate.py): a held sample is released by its grant in the order it came,
refused once it waited too long or past the held bytes, and a revoked or other peer's relay is
never taken in."""

from __future__ import annotations

from proto import RelayGrant
from services.relay_gate import Held, RelayGate


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _h(relay: str, seq: int | None, origin: str = "e0", size: int = 10) -> Held:
    key = f"edge/{relay}/relay/{origin}/" + ("frames" if seq is None else f"fragment/{seq}")
    return Held(relay, origin, seq, key, (relay, seq), size)


def _grant(
    relay: str | None,
    seq_start: int = 0,
    session: int = 1,
    origin: str = "e0",
    kind: str = "fragments",
    seq_end: int | None = None,
) -> RelayGrant:
    return RelayGrant(
        edge_id=origin, relay=relay, session=session, seq_start=seq_start, seq_end=seq_end, kind=kind
    )


def test_a_granted_relay_passes_and_an_ungranted_one_waits_for_its_grant_in_order() -> None:
    gate = RelayGate(clock=_Clock())
    assert gate.offer(_h("p1", None)) == ([], None)  # the grant has not come yet: held
    assert gate.offer(_h("p1", None)) == ([], None)
    assert gate.offer(_h("p2", None)) == ([], None)  # another peer's
    assert gate.offer(_h("p1", None, origin="e9")) == ([], None)  # another origin's
    assert gate.offer(_h("p1", 3)) == ([], None)  # a fragment: not what a cloud-via grant allows
    released = gate.grant(_grant("p1", kind="frames"))
    assert [(h.relay, h.origin, h.seq) for h in released] == [("p1", "e0", None), ("p1", "e0", None)]
    assert [(h.relay, h.origin, h.seq) for h in gate.held] == [
        ("p2", "e0", None),
        ("p1", "e9", None),
        ("p1", "e0", 3),
    ]
    assert gate.held_bytes == {"p2": 10, "p1": 20}
    ready, refused = gate.offer(_h("p1", None))
    assert len(ready) == 1 and refused is None
    assert [h.seq for h in gate.grant(_grant("p1"))] == [3]  # now a peer session: its fragments


def test_what_waits_too_long_is_refused_and_the_rest_still_waits() -> None:
    clock = _Clock()
    gate = RelayGate(wait_s=5.0, clock=clock)
    gate.offer(_h("p2", 7))
    clock.t += 3.0
    gate.offer(_h("p2", 8))
    gate.offer(_h("p3", 9))
    clock.t += 2.0
    gate.grant(_grant("p3", kind="frames"))  # (a frames grant: p3's fragment is not allowed)
    assert [[h.seq for h in part] for part in gate.expire()] == [[], [7]]
    assert (
        gate.refused == 1 and "e0 has no grant" not in gate.last_refused and "fragment/7" in gate.last_refused
    )
    assert [h.seq for h in gate.held] == [8, 9] and gate.held_bytes == {"p2": 10, "p3": 10}
    gate.grant(_grant("p1"))  # names another peer: p2's relay is not taken
    clock.t += 3.0
    assert [[h.seq for h in part] for part in gate.expire()] == [[], [8, 9]]
    assert "granted p1 (fragments; fragments 0..)" in gate.last_refused


def test_a_revoked_or_earlier_sessions_relay_is_not_taken() -> None:
    gate = RelayGate(clock=_Clock())
    gate.grant(_grant("p1", seq_start=10, session=3))
    assert gate.offer(_h("p1", 9)) == ([], None)  # before the grant's first fragment: held
    assert [h.seq for h in gate.held] == [9]
    ready, _ = gate.offer(_h("p1", 10))
    assert [h.seq for h in ready] == [10]
    # The session ended: its fragments 10..13 stay granted until stored, nothing after them.
    gate.grant(_grant("p1", seq_start=10, session=3, seq_end=14))
    assert len(gate.offer(_h("p1", 13))[0]) == 1 and gate.offer(_h("p1", 14)) == ([], None)
    assert gate.grant(_grant(None, seq_start=14, session=3)) == []  # all stored: revoked
    assert gate.offer(_h("p1", 12)) == ([], None) and not gate.allows(_h("p1", None))


def test_past_its_held_bytes_a_peers_relay_with_no_grant_is_refused_at_once() -> None:
    gate = RelayGate(max_bytes=25, clock=_Clock())
    assert gate.offer(_h("p1", 0, size=20))[1] is None
    ready, refused = gate.offer(_h("p1", 1, size=10))
    assert ready == [] and refused is not None and refused.seq == 1
    assert "p1 has too much held already" in gate.last_refused and gate.refused == 1
    assert gate.offer(_h("p2", 2, size=20))[1] is None  # another peer's share: a forger fills only its own
    gate.grant(_grant("p1"))
    assert [h.relay for h in gate.held] == ["p2"] and gate.held_bytes == {"p2": 20}
