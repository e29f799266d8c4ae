"""The cloud's ingest never waits for fusion: stored fragments beyond the in-memory inbox wait as
keys and are read back from the store in arrival order (services/cloud.py)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from proto import encode
from services.cloud import CloudNode
from services.config import Settings
from tests.test_proto import make_fragment


def _node(tmp_path: Path) -> CloudNode:
    s = Settings()
    s.cloud.store_path = tmp_path / "store.sqlite"
    s.cloud.output_dir = tmp_path / "out"
    return CloudNode(s)


def _full_inbox_and_three_backlogged(
    tmp_path: Path, unstored_last: bool = False
) -> tuple[CloudNode, list[int], int]:
    """A node whose inbox is full with three fragments backlogged behind it; ``fused`` collects
    the seqs it fuses (``unstored_last``: the last backlogged payload was never stored)."""
    node = _node(tmp_path)
    fused: list[int] = []
    node._fuse = lambda frag, t_recv: fused.append(frag.seq)  # type: ignore[method-assign]
    n = node.inbox.maxsize + 3
    for seq in range(n):
        frag = make_fragment(seq=seq, final=False, frames_total=None)
        if not (unstored_last and seq == n - 1):
            node.store.put(frag.edge_id, seq, encode(frag))
        node._enqueue(frag, float(seq))
    return node, fused, n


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


def test_finalize_fuses_the_inbox_and_the_backlog_and_ends(tmp_path: Path) -> None:
    """At finalize every fragment received is fused: those in memory, those waiting in the
    store behind them, in order; one the store cannot give back is skipped, not waited for."""
    node, fused, n = _full_inbox_and_three_backlogged(tmp_path, unstored_last=True)
    assert node.backlog() == n and len(node._backlog) == 3
    node._fuse_all_received()
    assert fused == list(range(n - 1)) and node.backlog() == 0 and node.inbox.empty()
    # Defensive (by design a backlogged fragment is in the store): an empty inbox with only an
    # unreadable entry behind it ends the drain, where a blocking get would wait for ever.
    node._backlog.append(("edge0", 10_000, 0.0))
    node._fuse_all_received()
    assert node.backlog() == 0 and fused == list(range(n - 1))
    node.store.close()


def test_a_store_read_error_is_tried_again_then_left_in_the_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A backlogged fragment the store fails to read (a disk error) does not end the main loop:
    it stays first in line and is read again after a wait; one that never reads is given up
    after the last try (logged, counted) and those behind it are fused. It is still stored, so
    the restarted cloud reloads it."""
    import services.cloud as cloud_mod

    monkeypatch.setattr(cloud_mod, "READ_RETRY_S", (0.01, 0.01))
    node, fused, n = _full_inbox_and_three_backlogged(tmp_path)
    real_get = node.store.get
    fails = {n - 3: 1, n - 2: 99}  # the first backlogged read fails once, the second always

    def flaky_get(edge_id: str, seq: int) -> bytes | None:
        if fails.get(seq, 0) > 0:
            fails[seq] -= 1
            raise sqlite3.OperationalError("disk I/O error")
        return real_get(edge_id, seq)

    node.store.get = flaky_get  # type: ignore[method-assign]
    while not node.inbox.empty():
        fused.append(node.inbox.get_nowait()[0].seq)
    node._refill()  # as the main loop calls it: the error is caught, the entry kept first
    assert node.store_read_errors == 1 and node.inbox.empty() and len(node._backlog) == 3
    node._refill()  # within the wait: not read again yet
    assert node.store_read_errors == 1
    node._fuse_all_received()
    assert fused == [*range(n - 2), n - 1]
    st = node.stats()
    assert st["fragments_store_read_errors"] == 1 + 3 and st["fragments_unread"] == 1
    assert node.backlog() == 0
    node.store.close()
    again = _node(tmp_path)
    reloaded: list[int] = []
    again.fusion.add_fragment = lambda frag: reloaded.append(frag.seq)  # type: ignore[method-assign]
    again._reload_fuse(again._reload())
    assert reloaded == list(range(n)) and again.reloaded == n
    again.store.close()


def test_a_replayed_stream_end_on_a_stored_seq_completes_the_stream(tmp_path: Path) -> None:
    """A restarted edge re-sends its stream under the same seqs; when its last fragment, final,
    lands on a seq the cloud stored before without the end, the cloud acks it as a duplicate
    (the first copy stays) but records where the stream ends, durably: the stream is complete,
    and still is after a restart."""
    import zenoh

    class Session:
        def __init__(self) -> None:
            self.acks: list[bytes] = []

        def put(self, key: str, payload: bytes, **_: object) -> None:
            self.acks.append(payload)

    class Sample:
        def __init__(self, data: bytes) -> None:
            self.payload = zenoh.ZBytes(data)

    node = _node(tmp_path)
    node.session = Session()  # type: ignore[assignment]
    frags = [make_fragment(seq=s, final=False, frames_total=None) for s in range(3)]
    edge = frags[0].edge_id
    for f in frags:
        node._ingest_fragment(Sample(encode(f)), f"k/{f.seq}", edge, f.seq, 0.0)  # type: ignore[arg-type]
    while not node.inbox.empty():
        node.fusion.add_fragment(node.inbox.get_nowait()[0])
    assert not node.fusion.edges[edge].complete()
    # The replay: the same seqs, its last one final (other content, same key).
    end = make_fragment(seq=2, final=True, frames_total=30)
    node._ingest_fragment(Sample(encode(end)), "k/2", edge, 2, 0.0)  # type: ignore[arg-type]
    assert node.duplicates == 1 and node.inbox.empty()
    node._apply_ends()
    em = node.fusion.edges[edge]
    assert em.complete() and (em.final_seq, em.frames_total) == (2, 30)
    # A second replayed end does not move the first.
    node._ingest_fragment(
        Sample(encode(make_fragment(seq=1, final=True, frames_total=20))), "k/1", edge, 1, 0.0
    )  # type: ignore[arg-type]
    node._apply_ends()
    assert (em.final_seq, em.frames_total) == (2, 30)
    node.store.close()
    again = _node(tmp_path)  # restart: the end is in the store
    again._reload_fuse(again._reload())
    assert again.fusion.edges[edge].complete() and again.fusion.edges[edge].frames_total == 30
    assert again.reloaded == 3
    again.store.close()


def test_the_ack_goes_out_only_after_the_fragment_is_durable_and_queued(tmp_path: Path) -> None:
    """When the edge reads an ack, the fragment (or a replayed stream end) is in the store and
    in the fusion queue; an ack that cannot be sent loses nothing: the edge's re-send is acked
    as a duplicate and the fragment, queued the first time, is fused once."""
    import sqlite3

    import zenoh

    from proto import Ack, decode

    node = _node(tmp_path)
    seen: list[tuple[str, bool, bool, int]] = []  # (status, stored, queued, ends stored) at the ack

    class Session:
        fail = True

        def put(self, key: str, payload: bytes, **_: object) -> None:
            ack = decode(payload, Ack)
            ends = sum(1 for _ in node.store.iter_ends())
            seen.append((ack.status, node.store.contains(ack.edge_id, ack.seq), not node.inbox.empty(), ends))
            if Session.fail:
                Session.fail = False
                raise zenoh.ZError("link down")

    class Sample:
        def __init__(self, data: bytes) -> None:
            self.payload = zenoh.ZBytes(data)

    node.session = Session()  # type: ignore[assignment]
    f0 = make_fragment(seq=0, final=False, frames_total=None)
    edge = f0.edge_id
    node._ingest_fragment(Sample(encode(f0)), "k/0", edge, 0, 0.0)  # type: ignore[arg-type]
    node._ingest_fragment(Sample(encode(f0)), "k/0", edge, 0, 0.0)  # type: ignore[arg-type]
    assert seen == [("stored", True, True, 0), ("duplicate", True, True, 0)]
    assert node.inbox.qsize() == 1 and node.duplicates == 1
    # A replayed end on a stored seq: recorded before the duplicate's ack.
    node._ingest_fragment(
        Sample(encode(make_fragment(seq=0, final=True, frames_total=10))), "k/0", edge, 0, 0.0
    )  # type: ignore[arg-type]
    assert seen[-1] == ("duplicate", True, True, 1)
    # The store failing (a disk error): nothing acked, nothing queued; the re-send is stored.
    f1 = make_fragment(seq=1, final=False, frames_total=None)
    real_put = node.store.put

    def failing_put(*_: object) -> bool:
        raise sqlite3.OperationalError("disk I/O error")

    node.store.put = failing_put  # type: ignore[method-assign]
    node._ingest_fragment(Sample(encode(f1)), "k/1", edge, 1, 0.0)  # type: ignore[arg-type]
    assert len(seen) == 3 and node.store_errors == 1 and node.inbox.qsize() == 1
    node.store.put = real_put  # type: ignore[method-assign]
    node._ingest_fragment(Sample(encode(f1)), "k/1", edge, 1, 0.0)  # type: ignore[arg-type]
    assert seen[-1] == ("stored", True, True, 1) and node.inbox.qsize() == 2
    node.store.close()


def test_a_replayed_end_before_the_stored_stream_ends_keeps_what_is_stored(tmp_path: Path) -> None:
    """The stopped run's peer fused more fragments than the replay made: the stream ends at the
    last fragment stored in a row, not at the replay's final seq (nothing stored past the end)."""
    from cloud_node.fusion import CloudFusion

    cf = CloudFusion()
    for s in range(5):
        cf.add_fragment(make_fragment(seq=s, final=False, frames_total=None))
    edge = make_fragment().edge_id
    assert cf.mark_end(edge, 2, 30)
    em = cf.edges[edge]
    assert em.final_seq == 4 and em.complete() and len(em.fragments) == em.final_seq + 1
    assert not cf.mark_end(edge, 3, 40) and em.final_seq == 4  # the first end stands
    assert not cf.mark_end("unknown", 1, 10)


def test_zenoh_callback_threads_take_the_fast_paths_priority(tmp_path: Path) -> None:
    """Storing and acking a fragment runs on Zenoh's callback threads: each one that calls in is
    put at cloud.fast_path_nice once (where the process may raise its priority)."""
    import os
    import threading

    import pytest

    if not hasattr(os, "getpriority"):
        pytest.skip("no per-thread priorities on this platform")
    node = _node(tmp_path)
    node.settings.cloud.fast_path_nice = -3 if os.geteuid() == 0 else 3  # (lowering needs no right)
    seen: list[int] = []

    def callback_thread() -> None:
        node._fast_thread()
        node._fast_thread()  # a second call changes nothing
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))

    t = threading.Thread(target=callback_thread)
    t.start()
    t.join()
    node.store.close()
    assert seen == [node.settings.cloud.fast_path_nice]
    assert threading.get_native_id() not in node._fast_tids  # the caller's thread only


def test_a_stream_that_goes_on_past_its_end_is_open_again() -> None:
    """A camera's edge started again after its stream ended numbers on after the final fragment:
    the stream is not complete until its next final one."""
    from cloud_node.fusion import CloudFusion

    cf = CloudFusion()
    cf.add_fragment(make_fragment(seq=0, final=False, frames_total=None))
    cf.add_fragment(make_fragment(seq=1, final=True, frames_total=20))
    em = cf.edges[make_fragment().edge_id]
    assert em.complete() and em.final_seq == 1
    cf.add_fragment(make_fragment(seq=2, final=False, frames_total=None))
    assert not em.complete() and em.final_seq is None and em.frames_total is None
    cf.add_fragment(make_fragment(seq=3, final=True, frames_total=40))
    assert em.complete() and (em.final_seq, em.frames_total) == (3, 40)


def test_the_stream_head_names_the_unbroken_run_and_the_newest_fragment(tmp_path: Path) -> None:
    node = _node(tmp_path)
    for seq in (0, 1, 2, 4):
        node._note_stored(make_fragment(seq=seq, final=False, frames_total=None))
    edge = make_fragment().edge_id
    head = node.stream_head(edge)
    last = make_fragment(seq=4)
    assert head.next_seq == 3 and head.max_seq == 4
    assert head.max_frame_index == int(last.frame_indices[-1])
    assert head.max_timestamp_s == float(last.frame_timestamps_s[-1])
    assert np.allclose(head.T_edge_cam_max, last.T_edge_frag @ last.T_frag_cam[-1])
    assert node.stream_head("nobody").max_seq is None
    node.store.close()
