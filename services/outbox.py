"""The edge's outbox: encoded fragments kept until the cloud acknowledges them.

Payloads stay in memory up to ``memory_limit_bytes``; past that the oldest are spilled to files
in ``spill_dir`` and read back when they are re-sent, so an edge cut off from the cloud for a long
time keeps every fragment without growing without bound in memory. Thread-safe.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path


@dataclass
class _Item:
    seq: int
    key: str
    size_bytes: int
    first_sent: float
    last_sent: float
    attempts: int = 1
    payload: bytes | None = None  # None: spilled to disk
    path: Path | None = None


class Outbox:
    def __init__(self, memory_limit_bytes: int, spill_dir: Path) -> None:
        self.memory_limit_bytes = int(memory_limit_bytes)
        self.spill_dir = Path(spill_dir)
        self._items: dict[int, _Item] = {}
        self._lock = threading.Lock()
        self.memory_bytes = 0
        self.spilled_total = 0
        self.peak_memory_bytes = 0

    def add(self, seq: int, key: str, payload: bytes, now: float) -> None:
        """Keep ``payload`` until :meth:`ack`; a seq already kept is replaced (its memory and
        spill file released first)."""
        self.ack(seq)
        with self._lock:
            self._items[seq] = _Item(seq, key, len(payload), now, now, payload=payload)
            self.memory_bytes += len(payload)
            self._spill_locked()
            self.peak_memory_bytes = max(self.peak_memory_bytes, self.memory_bytes)

    def _spill_locked(self) -> None:
        for item in sorted(self._items.values(), key=lambda i: i.seq):
            if self.memory_bytes <= self.memory_limit_bytes:
                return
            if item.payload is None:
                continue
            self.spill_dir.mkdir(parents=True, exist_ok=True)
            path = self.spill_dir / f"{item.seq:08d}.frag"
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(item.payload)
            os.replace(tmp, path)
            self.memory_bytes -= item.size_bytes
            item.payload, item.path = None, path
            self.spilled_total += 1

    def ack(self, seq: int) -> _Item | None:
        """Forget an acknowledged fragment (and its spill file); the item, or None if unknown."""
        with self._lock:
            item = self._items.pop(seq, None)
            if item is None:
                return None
            if item.payload is not None:
                self.memory_bytes -= item.size_bytes
            if item.path is not None:
                item.path.unlink(missing_ok=True)
            return item

    def due(self, now: float, timeout_s: float, max_timeout_s: float | None = None) -> list[tuple[int, str]]:
        """Items whose ack is overdue. The wait doubles with every attempt up to ``max_timeout_s``
        (exponential back-off): a cloud that is slow, not gone, is not buried under re-sends of
        everything it has not yet had time to acknowledge."""
        cap = timeout_s if max_timeout_s is None else max(timeout_s, max_timeout_s)
        with self._lock:
            return [
                (i.seq, i.key)
                for i in self._items.values()
                if now - i.last_sent >= min(cap, timeout_s * 2.0 ** min(i.attempts - 1, 16))
            ]

    def payload(self, seq: int) -> bytes | None:
        with self._lock:
            item = self._items.get(seq)
            if item is None:
                return None
            if item.payload is not None:
                return item.payload
            path = item.path
        assert path is not None
        try:
            return path.read_bytes()
        except FileNotFoundError:  # acknowledged meanwhile
            return None

    def mark_sent(self, seq: int, now: float) -> None:
        with self._lock:
            item = self._items.get(seq)
            if item is not None:
                item.last_sent = now
                item.attempts += 1

    def seqs(self) -> list[int]:
        with self._lock:
            return sorted(self._items)

    def spilled(self) -> int:
        with self._lock:
            return sum(1 for i in self._items.values() if i.payload is None)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
