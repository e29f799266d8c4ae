"""Per-event figures of a long-running node, in bounded memory.

A camera's edge runs for days: a list of every frame's time grows by tens of megabytes a day
and makes each status query slower. ``Samples`` keeps the count and the sum of every value
(totals, energy) and only the latest ``keep`` values themselves (telemetry windows, medians
and percentiles, which are then of the latest ``keep`` events).
"""

from __future__ import annotations

import itertools
from collections import deque

__all__ = ["SAMPLES_KEPT", "Samples"]

#: Values kept per figure: at 30 frames a second about 11 minutes, and every frame of a bench run.
SAMPLES_KEPT = 20_000


class Samples:
    def __init__(self, keep: int = SAMPLES_KEPT) -> None:
        if keep < 1:
            raise ValueError(f"keep must be at least 1, got {keep}")
        self._kept: deque[float] = deque(maxlen=keep)
        self.count = 0  # every value appended
        self.total = 0.0  # their sum

    def append(self, value: float) -> None:
        self._kept.append(value)
        self.count += 1
        self.total += value

    def __len__(self) -> int:
        """How many values were appended (not how many are kept)."""
        return self.count

    def last(self, n: int) -> list[float]:
        """The latest ``n`` values (fewer if fewer are kept), oldest first."""
        return list(itertools.islice(reversed(self._kept), max(0, n)))[::-1]

    def values(self) -> list[float]:
        """The kept values, oldest first."""
        return list(self._kept)

    def __repr__(self) -> str:
        return f"Samples(count={self.count}, kept={len(self._kept)}, total={self.total:.6g})"
