"""Durable fragment store: SQLite in WAL mode with full sync, keyed by ``(edge_id, seq)``.

A fragment is committed (and synced to disk) before the cloud acknowledges it, so a crash after
the ack loses nothing; inserting the same key twice is a no-op that reports a duplicate. The
payload kept is the exact wire encoding, so a restart decodes it with the same checks.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path


class FragmentStore:
    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute(
            "CREATE TABLE IF NOT EXISTS fragments ("
            " edge_id TEXT NOT NULL, seq INTEGER NOT NULL, received_unix_s REAL NOT NULL,"
            " payload BLOB NOT NULL, PRIMARY KEY (edge_id, seq))"
        )
        # A stream's end, when the fragment that carried it was already stored without it (an
        # edge restarted and re-sent its stream: same seqs, the replay's last one final).
        self._db.execute(
            "CREATE TABLE IF NOT EXISTS stream_ends ("
            " edge_id TEXT PRIMARY KEY, final_seq INTEGER NOT NULL, frames_total INTEGER)"
        )

    def put(self, edge_id: str, seq: int, payload: bytes) -> bool:
        """Store a fragment durably; False when ``(edge_id, seq)`` was already stored."""
        with self._lock:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO fragments (edge_id, seq, received_unix_s, payload) VALUES (?,?,?,?)",
                (edge_id, int(seq), time.time(), bytes(payload)),
            )
            return cur.rowcount == 1

    def contains(self, edge_id: str, seq: int) -> bool:
        with self._lock:
            row = self._db.execute(
                "SELECT 1 FROM fragments WHERE edge_id=? AND seq=?", (edge_id, int(seq))
            ).fetchone()
        return row is not None

    def _column(self, column: str, edge_id: str, seq: int) -> object | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {column} FROM fragments WHERE edge_id=? AND seq=?", (edge_id, int(seq))
            ).fetchone()
        return None if row is None else row[0]

    def get(self, edge_id: str, seq: int) -> bytes | None:
        """The stored payload of ``(edge_id, seq)``, or None."""
        payload = self._column("payload", edge_id, seq)
        return None if payload is None else bytes(payload)  # type: ignore[arg-type]

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM fragments").fetchone()[0])

    def keys(self) -> list[tuple[str, int]]:
        """Every stored ``(edge_id, seq)``, from the primary key's index alone (no payload page
        is read, so a damaged one does not hide the others)."""
        with self._lock:
            rows = self._db.execute("SELECT edge_id, seq FROM fragments").fetchall()
        return [(str(e), int(s)) for e, s in rows]

    def get_received(self, edge_id: str, seq: int) -> float | None:
        """When ``(edge_id, seq)`` was stored (Unix seconds), or None."""
        t = self._column("received_unix_s", edge_id, seq)
        return None if t is None else float(t)  # type: ignore[arg-type]

    def arrival_order(
        self, keys: list[tuple[str, int]]
    ) -> tuple[list[tuple[str, int, float]], list[tuple[str, int, str]]]:
        """``keys`` in the order they were stored, and those whose row cannot be read (with why)."""
        ok: list[tuple[str, int, float]] = []
        bad: list[tuple[str, int, str]] = []
        for edge_id, seq in keys:
            try:
                t = self.get_received(edge_id, seq)
            except sqlite3.DatabaseError as e:
                bad.append((edge_id, seq, str(e)))
                continue
            if t is not None:
                ok.append((edge_id, seq, t))
        ok.sort(key=lambda k: (k[2], k[0], k[1]))
        return ok, bad

    def put_end(self, edge_id: str, final_seq: int, frames_total: int | None) -> bool:
        """Record where ``edge_id``'s stream ends, durably; False when an end is already recorded."""
        with self._lock:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO stream_ends (edge_id, final_seq, frames_total) VALUES (?,?,?)",
                (edge_id, int(final_seq), None if frames_total is None else int(frames_total)),
            )
            return cur.rowcount == 1

    def iter_ends(self) -> Iterator[tuple[str, int, int | None]]:
        """Every recorded stream end (see :meth:`put_end`)."""
        with self._lock:
            rows = self._db.execute("SELECT edge_id, final_seq, frames_total FROM stream_ends").fetchall()
        for edge_id, final_seq, frames_total in rows:
            yield str(edge_id), int(final_seq), None if frames_total is None else int(frames_total)

    def close(self) -> None:
        with self._lock:
            self._db.close()
