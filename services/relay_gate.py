"""Which peer may relay an edge's stream to the cloud: the cloud's check of relayed samples.

A peer edge publishes what it relays under its own keys (``edge/<peer>/relay/<origin>/...``:
the fragments it fused from the origin's frames, placement ``peer:<peer>``, or the origin's
frames, ``cloud-via:<peer>``), so the access control's "an edge puts only under its own keys"
holds, but that rule alone lets any edge write into any other edge's stream through its own
relay keys. The origin therefore names its relay itself (``RelayGrant`` on its own
``edge/<origin>/relay-grant``, which no other node may put), and the cloud takes a relayed
sample in only from the peer its origin currently names, from the grant's first fragment on.

A relayed sample with no grant for it yet is held (the grant and the relay travel different
ways, and a restarted cloud has no grant until the origin's next refresh), for at most
``wait_s`` and ``max_bytes`` per relaying peer (a forger fills only its own share); one still
not granted then is refused: logged and counted, never acknowledged (a forged relay must not
make the true peer let go of a good fragment). A grant names the kind it allows (a peer's
fragments, or frames it forwards) and, once its session ended, the seqs the peer made: its
re-sends of those are taken until they are stored. A refused relayed fragment stays in its
peer's outbox until an ack of that seq (the origin's own copy, say) takes it out.

Pure bookkeeping, no I/O and no lock: the caller serialises the calls and hands released frames
on in the order they are returned (a session's frames must keep their order).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from proto import RelayGrant

__all__ = ["RELAY_GRANT_WAIT_S", "RELAY_HELD_MAX_BYTES", "Held", "RelayGate"]

#: How long a relayed sample waits for its origin's grant (the origin refreshes it every
#: telemetry interval, 1 s by default).
RELAY_GRANT_WAIT_S = 5.0
#: The held samples' bytes per relaying peer; past it its sample with no grant is refused at once.
RELAY_HELD_MAX_BYTES = 64 << 20


@dataclass
class Held:
    """One relayed sample: ``relay`` carries ``origin``'s fragment ``seq`` (None: a frame)."""

    relay: str
    origin: str
    seq: int | None
    key: str
    item: Any
    size: int
    t_s: float = 0.0


class RelayGate:
    def __init__(
        self,
        wait_s: float = RELAY_GRANT_WAIT_S,
        max_bytes: int = RELAY_HELD_MAX_BYTES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.wait_s, self.max_bytes, self.clock = wait_s, max_bytes, clock
        self.grants: dict[str, RelayGrant] = {}
        self.held: list[Held] = []
        self.held_bytes: dict[str, int] = {}  # per relaying peer
        self.refused = 0
        self.last_refused = ""

    def allows(self, h: Held) -> bool:
        g = self.grants.get(h.origin)
        if g is None or g.relay != h.relay:
            return False
        if h.seq is None:  # a forwarded frame: an open cloud-via session's
            return g.kind == "frames" and g.seq_end is None
        return g.kind == "fragments" and g.seq_start <= h.seq and (g.seq_end is None or h.seq < g.seq_end)

    def grant(self, g: RelayGrant) -> list[Held]:
        """Record ``g`` (it replaces the origin's last one); the held samples it allows, in the
        order they came."""
        self.grants[g.edge_id] = g
        return self._take(lambda h: h.origin == g.edge_id and self.allows(h))

    def offer(self, h: Held) -> tuple[list[Held], Held | None]:
        """A relayed sample came: (to hand on now, refused). Allowed: handed on; else held, or
        refused if the held bytes would pass ``max_bytes``."""
        if self.allows(h):
            return [h], None
        if self.held_bytes.get(h.relay, 0) + h.size > self.max_bytes:
            return [], self._refuse(h, f"{h.relay} has too much held already")
        h.t_s = self.clock()
        self.held.append(h)
        self.held_bytes[h.relay] = self.held_bytes.get(h.relay, 0) + h.size
        return [], None

    def expire(self) -> tuple[list[Held], list[Held]]:
        """(allowed by now, refused): the held samples a grant allows (it came meanwhile) are
        handed on; those that waited ``wait_s`` without one are refused."""
        now = self.clock()
        ready = self._take(self.allows)
        old = self._take(lambda h: now - h.t_s >= self.wait_s)
        for h in old:
            self._refuse(h, f"no grant within {self.wait_s:g} s")
        return ready, old

    def _take(self, pick: Callable[[Held], bool]) -> list[Held]:
        out = [h for h in self.held if pick(h)]
        if out:
            self.held = [h for h in self.held if not pick(h)]
            self.held_bytes = {}
            for h in self.held:
                self.held_bytes[h.relay] = self.held_bytes.get(h.relay, 0) + h.size
        return out

    def _refuse(self, h: Held, why: str) -> Held:
        g = self.grants.get(h.origin)
        if g is None:
            named = "no grant"
        else:
            span = f"fragments {g.seq_start}.." + ("" if g.seq_end is None else str(g.seq_end - 1))
            named = f"granted {g.relay or 'no peer'} ({g.kind}; {span})"
        self.refused += 1
        self.last_refused = f"{h.key}: {h.origin} has {named} ({why})"
        return h
