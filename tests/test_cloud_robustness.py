"""The cloud keeps its promise under bad input and damage (services/cloud.py, cloud_node/store.py):
nothing is acknowledged "stored" that it can never fuse, one bad fragment or a damaged store row
does not stop the others, a failed send does not end a worker, and a restarted cloud answers
its edges before it has re-fused its store."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from proto import Ack, Fragment, OffloadDone, OffloadEnd, RelayGrant, decode, encode
from proto.errors import ProtoError
from proto.keys import MAX_SEQ, parse_fragment_key
from services.cloud import CloudNode
from services.config import Settings
from tests.test_proto import fragment_fields, pose


class _Session:
    """Records what the node puts; ``fail`` puts raise first (a link that went down)."""

    def __init__(self, fail: int = 0) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.fail = fail
        self.declared: list[str] = []

    def put(self, key: Any, payload: bytes, **_: Any) -> None:
        if self.fail:
            self.fail -= 1
            raise zenoh.ZError("link down")
        self.puts.append((str(key), bytes(payload)))

    def acks(self) -> list[tuple[str, int, str]]:
        out = []
        for _k, p in self.puts:
            try:
                a = decode(p, Ack)
            except ProtoError:
                continue
            out.append((a.edge_id, a.seq, a.status))
        return out

    def declare_subscriber(self, key: Any, _cb: Any) -> _Entity:
        self.declared.append(str(key))
        return _Entity()

    def declare_queryable(self, key: Any, _cb: Any) -> _Entity:
        self.declared.append(str(key))
        return _Entity()


class _Entity:
    def undeclare(self) -> None:
        pass


class _Sample:
    def __init__(self, data: bytes, key: str) -> None:
        self.payload = zenoh.ZBytes(data)
        self.key_expr = key


def _node(tmp_path: Path, session: _Session | None = None) -> CloudNode:
    s = Settings()
    s.cloud.store_path = tmp_path / "store.sqlite"
    s.cloud.output_dir = tmp_path / "out"
    node = CloudNode(s)
    node.session = session or _Session()  # type: ignore[assignment]
    return node


def _frag(seq: int, edge: str = "edge-1", **kw: Any) -> Fragment:
    return Fragment(
        **{**fragment_fields(), "edge_id": edge, "seq": seq, "final": False, "frames_total": None, **kw}
    )


def _send(node: CloudNode, frag: Fragment | None, key: str | None = None, data: bytes | None = None) -> None:
    assert frag is not None or (key is not None and data is not None)
    key = key or node.keys.fragment(frag.edge_id, frag.seq)  # type: ignore[union-attr]
    node._on_fragment(_Sample(encode(frag) if data is None else data, key))  # type: ignore[arg-type]


def test_a_seq_beyond_the_stores_integers_is_refused_not_raised(tmp_path: Path) -> None:
    """seq 2**63 fits msgpack but not SQLite's INTEGER: refused at the key, before the store (it
    used to pass and raise OverflowError out of the Zenoh callback: no ack, no count)."""
    node = _node(tmp_path)
    key = f"{node.keys.fragment('edge-1', 0)[:-1]}{MAX_SEQ + 1}"
    with pytest.raises(ProtoError, match="above the largest"):
        parse_fragment_key(key)
    _send(node, None, key=key, data=encode(_frag(0)))
    assert node.rejected == 1 and node.store.count() == 0
    with pytest.raises(ValueError, match="less than or equal"):
        _frag(MAX_SEQ + 1)
    node.store.close()


def test_a_fragment_on_another_grid_is_rejected_not_acked_stored(tmp_path: Path) -> None:
    """The world takes the first stored fragment's grid. A fragment on another one can never be
    fused here: it is refused (a "rejected" ack with the reason), not stored and acked "stored"
    while it and, once it had set the world's grid, every later fragment went unfused."""
    node = _node(tmp_path)
    sess = node.session
    _send(node, _frag(0, edge="edge-1"))
    _send(node, _frag(0, edge="edge-9", voxel_size_m=0.04, sdf_trunc_m=0.16))  # valid, other voxels
    _send(node, _frag(1, edge="edge-1"))
    assert sess.acks() == [("edge-1", 0, "stored"), ("edge-9", 0, "rejected"), ("edge-1", 1, "stored")]  # type: ignore[union-attr]
    assert "voxel 0.04 m" in node.last_reject_reason and "edge.params.fusion" in node.last_reject_reason
    assert node.store.count() == 2
    node._fuse_all_received()
    assert node.fusion.stats()["fragments_fused"] == 2 and node.stats()["fragments_not_fused"] == 0
    # A truncation below one voxel is no grid at all: refused at decode, whoever comes first.
    with pytest.raises(ValueError, match="at least one voxel"):
        _frag(0, sdf_trunc_m=0.001)
    node.store.close()


def test_fragments_made_here_from_offloaded_frames_take_the_same_grid_check(tmp_path: Path) -> None:
    """The cloud's own fragments (its offload worker's) set the world's grid, or are refused on
    another one (the worker then fails the session and the origin re-makes its frames): an edge
    fragment that came second on another grid was acked "stored" and never fused."""
    node = _node(tmp_path)
    node._ingest_local(_frag(0, edge="edge-2"))  # made here: the world's grid now
    _send(node, _frag(0, edge="edge-1", voxel_size_m=0.04, sdf_trunc_m=0.16))
    assert node.session.acks() == [("edge-1", 0, "rejected")]  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="made here: its grid"):
        node._ingest_local(_frag(1, edge="edge-2", voxel_size_m=0.04, sdf_trunc_m=0.16))
    assert node.store.count() == 1
    node.store.close()


def test_a_restart_takes_the_stored_grid_and_skips_a_fragment_off_it(tmp_path: Path) -> None:
    """Stored before the grid check (an older cloud): the restart refuses the off-grid fragment
    (counted, logged) and reloads the others; the world is on the first stored fragment's grid."""
    node = _node(tmp_path)
    node.store.put("edge-1", 0, encode(_frag(0)))
    node.store.put("edge-9", 0, encode(_frag(0, edge="edge-9", voxel_size_m=0.04, sdf_trunc_m=0.16)))
    node.store.put("edge-1", 1, encode(_frag(1)))
    todo = node._reload()
    assert todo == [("edge-1", 0), ("edge-1", 1)] and node.store_corrupt == 1
    node._reload_fuse(todo)
    assert node.reloaded == 2 and node.fusion.stats()["fragments_fused"] == 2
    assert node.stats()["fragments_store_corrupt"] == 1
    node.store.close()


def test_a_fragment_whose_fusion_fails_is_not_half_added(tmp_path: Path) -> None:
    """A pose that puts the blocks beyond the grid's coordinates (within the schema's 100 km)
    fails fusion: counted and logged as not fused, and not in the map's bookkeeping, so its
    frames stay out of the trajectory (they were there at the bogus pose before)."""
    node = _node(tmp_path)
    base = fragment_fields()["T_edge_frag"]
    for s in range(3):
        _send(node, _frag(s, T_edge_frag=pose(0.0, (9e4, 0.0, 0.0)) if s == 1 else base))
    node._fuse_all_received()
    st = node.stats()
    assert st["fragments_not_fused"] == 1 and "edge-1/1" in st["last_not_fused_reason"]
    em = node.fusion.edges["edge-1"]
    assert sorted(em.fragments) == [0, 2] and node.fusion.stats()["fragments_received"] == 2
    _ts, poses, _ids = node.fusion.trajectory()
    assert np.abs(poses[:, :3, 3]).max() < 100.0
    with pytest.raises(ValueError, match="beyond"):
        _frag(3, T_edge_frag=pose(0.0, (2e5, 0.0, 0.0)))
    node.store.close()


def test_the_offload_worker_outlives_a_failed_send(tmp_path: Path) -> None:
    """An OffloadDone whose put fails (the link went down) is logged; the worker goes on and
    answers the edge's re-sent end (it used to die on the error, and no session was served
    after it)."""
    node = _node(tmp_path, _Session(fail=1))
    worker = threading.Thread(target=node._offload_loop, daemon=True)
    worker.start()
    try:
        end = OffloadEnd(edge_id="edge-1", session=1, frames_sent=0)
        node.frames_inbox.put(end)  # answered; the put fails
        node.frames_inbox.put(end)  # the edge's re-sent end: answered again
        deadline = time.time() + 10
        while time.time() < deadline and not node.session.puts:  # type: ignore[union-attr]
            time.sleep(0.02)
        assert worker.is_alive()
        (key, payload), *_ = node.session.puts  # type: ignore[union-attr]
        assert key == node.keys.ack("edge-1") and decode(payload, OffloadDone).session == 1
    finally:
        node.stop.set()
        worker.join(5)
        node.store.close()


def _zero_a_leaf_page(path: Path) -> None:
    db = sqlite3.connect(path)
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    pages = db.execute(
        "SELECT pageno FROM dbstat WHERE name='fragments' AND pagetype='leaf' ORDER BY pageno"
    ).fetchall()
    size = db.execute("PRAGMA page_size").fetchone()[0]
    db.close()
    assert len(pages) >= 3, pages
    page = pages[len(pages) // 2][0]
    with open(path, "r+b") as fh:
        fh.seek((page - 1) * size)
        fh.write(b"\0" * size)


def test_a_damaged_store_page_skips_its_rows_and_reloads_the_rest(tmp_path: Path) -> None:
    """One zeroed page of the store (a torn write, a bad sector): the restart reads row by row,
    skips (logs, counts) the rows it cannot read and reloads every other one; it used to read
    all in one query, fail on that page and reload nothing."""
    node = _node(tmp_path)
    n = 40
    for s in range(n):
        node.store.put("edge-1", s, encode(_frag(s)))
    node.store.close()
    _zero_a_leaf_page(tmp_path / "store.sqlite")
    again = _node(tmp_path)
    todo = again._reload()
    again._reload_fuse(todo)
    assert again.store_corrupt >= 1 and again.reloaded == len(todo) == n - again.store_corrupt
    assert again.reloaded >= n // 2
    again.store.close()


def test_a_restarted_cloud_answers_before_it_re_fuses_its_store(tmp_path: Path) -> None:
    """The stream heads are known from a read of the store (no fusion), and the subscribers and
    the stream-head queryable are declared before the stored fragments are re-fused: a
    restarted edge asking meanwhile gets the stored head, not silence (which it took for an
    empty store, starting from seq 0, its new fragments then acked as duplicates)."""
    node = _node(tmp_path)
    for s in range(5):
        node.store.put("edge-1", s, encode(_frag(s)))
    node.store.close()
    again = _node(tmp_path)
    seen: dict[str, Any] = {}

    def reload_fuse(todo: list[tuple[str, int]]) -> None:
        seen["declared"] = list(again.session.declared)  # type: ignore[union-attr]
        seen["head"] = again.stream_head("edge-1")
        seen["fused"] = again.fusion.stats()["fragments_fused"]
        seen["todo"] = todo
        again.stop.set()

    again._reload_fuse = reload_fuse  # type: ignore[method-assign]
    again.main_loop()
    assert again.keys.stream_heads_all() in seen["declared"]
    assert again.keys.fragments_all() in seen["declared"]
    assert seen["head"].next_seq == 5 and seen["fused"] == 0 and len(seen["todo"]) == 5


def test_a_duplicate_seq_with_other_frames_is_counted_not_hidden(tmp_path: Path) -> None:
    """A re-sent copy is a plain duplicate; a fragment with other frames under a stored seq (an
    edge that started again from seq 0 while the cloud was down) keeps the stored copy, as
    before, but is counted and named in the status instead of passing as a re-send."""
    node = _node(tmp_path)
    _send(node, _frag(0))
    _send(node, _frag(0))  # re-sent: the same frames
    assert node.duplicates == 1 and node.conflicting == 0
    other = _frag(0, frame_indices=np.array([40, 41]))
    _send(node, other)
    st = node.stats()
    assert node.duplicates == 2 and st["fragments_conflicting"] == 1
    assert "edge-1/0: stored frames up to 11, this copy up to 41" in st["last_conflict"]
    assert node.session.acks()[-1] == ("edge-1", 0, "duplicate")  # type: ignore[union-attr]
    node.store.close()


def test_a_relay_is_taken_only_from_the_peer_its_origin_named(tmp_path: Path) -> None:
    """Access control lets a peer put only under its own keys, and it relays another edge's
    fragments under ``edge/<peer>/relay/<origin>/...``: any edge could write into any stream
    that way. Now the origin names its relay on its own ``relay-grant`` key, and the cloud
    holds a relayed fragment until that grant comes, refuses one from another peer (no ack: the
    true peer must not drop a good one) and, after the origin revokes, the peer's late ones."""
    node = _node(tmp_path)
    sess = node.session
    clock = [0.0]
    node.relay_gate.clock = lambda: clock[0]
    keys = node.keys

    def relay(peer: str, seq: int) -> None:
        key = keys.relay_fragment(peer, "edge-1", seq)
        node._on_relay_fragment(_Sample(encode(_frag(seq)), key))  # type: ignore[arg-type]

    def grant(relay_id: str | None, seq_start: int, on: str = "edge-1") -> None:
        g = RelayGrant(edge_id="edge-1", relay=relay_id, session=1, seq_start=seq_start)
        node._on_relay_grant(_Sample(encode(g), keys.relay_grant(on)))  # type: ignore[arg-type]

    relay("p1", 0)  # before its grant (the grant and the relay travel different ways): held
    assert node.store.count() == 0 and sess.acks() == [] and node.stats()["relays_held"] == 1  # type: ignore[union-attr]
    grant("p1", 0, on="edge-2")  # edge-2 granting for edge-1: refused
    assert node.grants_refused == 1 and node.store.count() == 0
    grant("p1", 0)
    assert node.store.count() == 1 and sess.acks() == [("edge-1", 0, "stored")]  # type: ignore[union-attr]
    relay("p1", 1)  # granted: straight in
    relay("p9", 2)  # a forger's: held, then refused without an ack
    clock[0] += 5.0
    node._expire_relays()
    st = node.stats()
    assert st["relays_refused"] == 1 and "granted p1 (fragments; fragments 0..)" in st["last_relay_refused"]
    assert node.store.count() == 2 and ("edge-1", 2, "rejected") not in sess.acks()  # type: ignore[union-attr]
    grant(None, 3)  # the session ended: p1's late relay is not taken any more
    relay("p1", 3)
    clock[0] += 5.0
    node._expire_relays()
    assert node.stats()["relays_refused"] == 2 and node.store.count() == 2
    assert [a[1] for a in sess.acks()] == [0, 1]  # type: ignore[union-attr]
    node.store.close()


def test_frames_forwarded_through_a_peer_wait_for_the_grant_and_keep_their_order(tmp_path: Path) -> None:
    """``cloud-via:<peer>``: the forwarded frames (and the session's end) are the origin's
    session; held until its grant names that peer, they reach the offload worker in order."""
    node = _node(tmp_path)
    end = OffloadEnd(edge_id="edge-1", session=4, frames_sent=0)
    key = node.keys.relay_frames("p1", "edge-1")
    other = OffloadEnd(edge_id="edge-1", session=5, frames_sent=0)
    node._on_frames(_Sample(encode(end), key))  # type: ignore[arg-type]
    node._on_frames(_Sample(encode(other), key))  # type: ignore[arg-type]
    assert node.frames_inbox.qsize() == 0
    g = RelayGrant(edge_id="edge-1", relay="p1", session=4, seq_start=0, kind="frames")
    node._on_relay_grant(_Sample(encode(g), node.keys.relay_grant("edge-1")))  # type: ignore[arg-type]
    assert [node.frames_inbox.get_nowait().session for _ in range(2)] == [4, 5]
    # Its own frames need no grant.
    node._on_frames(_Sample(encode(end), node.keys.frames("edge-1")))  # type: ignore[arg-type]
    assert node.frames_inbox.qsize() == 1
    node.store.close()
