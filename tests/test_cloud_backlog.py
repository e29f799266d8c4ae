"""The cloud's ingest never waits for fusion: stored fragments beyond the in-memory inbox wait as
keys and are read back from the store in arrival order (services/cloud.py)."""

from __future__ import annotations

from pathlib import Path

from proto import encode
from services.cloud import CloudNode
from services.config import Settings
from tests.test_proto import make_fragment


def _node(tmp_path: Path) -> CloudNode:
    s = Settings()
    s.cloud.store_path = tmp_path / "store.sqlite"
    s.cloud.output_dir = tmp_path / "out"
    return CloudNode(s)


def test_a_full_inbox_spills_to_the_store_and_drains_in_order(tmp_path: Path) -> None:
    node = _node(tmp_path)
    bound = node.inbox.maxsize
    n = bound + 10
    for seq in range(n):
        frag = make_fragment(seq=seq, final=False, frames_total=None)
        assert node.store.put(frag.edge_id, seq, encode(frag))
        node._enqueue(frag, float(seq))  # never blocks, whatever the inbox holds
    assert node.inbox.qsize() == bound
    assert node.backlog() == n and node.backlog_peak == 10 and node.fragments_backlogged == 10
    got: list[int] = []
    for _ in range(5):
        got.append(node.inbox.get_nowait()[0].seq)
    # A fragment arriving while others wait in the store queues behind them, not in front.
    late = make_fragment(seq=n, final=False, frames_total=None)
    node.store.put(late.edge_id, n, encode(late))
    node._enqueue(late, float(n))
    assert node.inbox.qsize() == bound - 5
    while node.backlog():
        node._refill()
        assert node.inbox.qsize() <= bound
        frag, t_recv = node.inbox.get_nowait()
        assert t_recv == float(frag.seq)
        got.append(frag.seq)
    assert got == list(range(n + 1))
    assert node.stats()["backlog"] == 0 and node.stats()["backlog_peak"] == 11
    node.store.close()
