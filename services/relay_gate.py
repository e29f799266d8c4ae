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
``wait_s`` and ``max_bytes`` in all; one still not granted then is refused: logged and counted,
never acknowledged (a forged relay must not make the true peer let go of a good fragment). A
refused relayed fragment stays in its peer's outbox; the origin's own copy, once stored and
acknowledged, takes it out.

Pure bookkeeping, no I/O and no lock: the caller serialises the calls and hands released frames
on in the order they are returned (a session's frames must keep their order).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from proto import RelayGrant

__all__ = ["Held", "RelayGate"]

#: How long a relayed sample waits for its origin's grant (the origin refreshes it every
#: telemetry interval, 1 s by default).
RELAY_GRANT_WAIT_S = 5.0
#: The held samples' bytes in all; past it a sample with no grant is refused at once.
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
        self.held_bytes = 0
        self.refused = 0
        self.last_refused = ""

    def allows(self, h: Held) -> bool:
        g = self.grants.get(h.origin)
        return g is not None and g.relay == h.relay and (h.seq is None or h.seq >= g.seq_start)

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
        if self.held_bytes + h.size > self.max_bytes:
            return [], self._refuse(h, "too much held already")
        h.t_s = self.clock()
        self.held.append(h)
        self.held_bytes += h.size
        return [], None

    def expire(self) -> list[Held]:
        """Refuse the held samples that waited ``wait_s`` for a grant; they are returned."""
        now = self.clock()
        old = self._take(lambda h: now - h.t_s >= self.wait_s)
        for h in old:
            self._refuse(h, f"no grant within {self.wait_s:g} s")
        return old

    def _take(self, pick: Callable[[Held], bool]) -> list[Held]:
        out = [h for h in self.held if pick(h)]
        if out:
            self.held = [h for h in self.held if not pick(h)]
            self.held_bytes = sum(h.size for h in self.held)
        return out

    def _refuse(self, h: Held, why: str) -> Held:
        g = self.grants.get(h.origin)
        named = "no grant" if g is None else f"granted {g.relay or 'no peer'} from fragment {g.seq_start}"
        self.refused += 1
        self.last_refused = f"{h.key}: {h.origin} has {named} ({why})"
        return h
