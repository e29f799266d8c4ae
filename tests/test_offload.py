"""Offloading frames to the cloud, and switching placement live without losing or duplicating
frames.

The first tests run one real :class:`EdgeNode` in this process against an in-process bus and a
simulated cloud (the real :class:`OffloadWorkers`, a dict for the fragment store, acks and
liveliness as the cloud and Zenoh give them), so that a cloud dying at a chosen packet is
deterministic and fast. The integration tests below run the real services as processes on
loopback (see test_faults for the bench).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from edge_node.pipeline import EdgeParams
from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from evaluation import ate, read_tum_trajectory
from proto import (
    Ack,
    Fragment,
    FramePacket,
    Keys,
    OffloadDone,
    OffloadEnd,
    OffloadProgress,
    RelayGrant,
    decode,
    encode,
)
from services.config import Settings
from services.edge import EdgeNode
from services.offload_worker import OffloadWorkers
from tests.test_faults import FRAMES, Bench, _check_complete, scene  # noqa: F401  (fixture)

# --- an in-process bus and a simulated cloud --------------------------------------------------


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, key: str, data: bytes, kind: zenoh.SampleKind = zenoh.SampleKind.PUT) -> None:
        self.key_expr = key
        self.payload = _Payload(data)
        self.kind = kind


class _Sub:
    def __init__(self, subs: list, entry: tuple) -> None:
        self._subs, self._entry = subs, entry

    def undeclare(self) -> None:
        if self._entry in self._subs:
            self._subs.remove(self._entry)


class FakeBus:
    """Delivers every put, in the putting thread, to every subscriber whose key matches."""

    def __init__(self) -> None:
        self.subs: list[tuple[zenoh.KeyExpr, Callable[[Any], None]]] = []
        self.live_subs: list[tuple[zenoh.KeyExpr, Callable[[Any], None]]] = []
        self.cut = False  # the router is down: nothing is delivered, no liveliness change either

    def deliver(self, key: str, data: bytes) -> None:
        if self.cut:
            return
        ke = zenoh.KeyExpr(key)
        for sub_ke, handler in list(self.subs):
            if sub_ke.intersects(ke):
                handler(_Sample(key, data))

    def liveliness_change(self, key: str, alive: bool) -> None:
        kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE
        for sub_ke, handler in list(self.live_subs):
            if sub_ke.intersects(zenoh.KeyExpr(key)):
                handler(_Sample(key, b"", kind))


class FakeSession:
    """The part of ``zenoh.Session`` the edge uses."""

    def __init__(self, bus: FakeBus) -> None:
        self.bus = bus

    def put(self, key: str, payload: bytes, **_kw: Any) -> None:
        self.bus.deliver(str(key), bytes(payload))

    def declare_subscriber(self, key: str, handler: Callable[[Any], None]) -> _Sub:
        entry = (zenoh.KeyExpr(key), handler)
        self.bus.subs.append(entry)
        return _Sub(self.bus.subs, entry)

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self.bus)

    def get(self, _key: str, **_kw: Any) -> list:
        return []  # no queryable here (the cloud's stream head): the edge starts from frame 0

    @property
    def info(self) -> _Info:
        return _Info(self.bus)


class _Info:
    """``session.info``: the routers a client is connected to (none while the bus is cut)."""

    def __init__(self, bus: FakeBus) -> None:
        self.bus = bus

    def routers_zid(self) -> list[str]:
        return [] if self.bus.cut else ["router"]

    def peers_zid(self) -> list[str]:
        return []


class _Liveliness:
    def __init__(self, bus: FakeBus) -> None:
        self.bus = bus

    def declare_subscriber(self, key: str, handler: Callable[[Any], None]) -> _Sub:
        entry = (zenoh.KeyExpr(key), handler)
        self.bus.live_subs.append(entry)
        return _Sub(self.bus.live_subs, entry)


class FakeCloud:
    """Stores fragments first-wins by (edge, seq) and acks them, like the cloud; fuses offloaded
    frames with the real worker and publishes what it returns on the edge's ack key. ``kill``
    drops its worker state and queue (what a SIGKILL does) and its liveliness token; the store
    survives, as the cloud's SQLite does."""

    def __init__(
        self,
        bus: FakeBus,
        keys: Keys,
        params: EdgeParams,
        kill_after_packets: int | None,
        lose_packets: range = range(0),
        cut_after_packets: int | None = None,
        fail_store_seq: int | None = None,
    ) -> None:
        self.bus, self.keys, self.params = bus, keys, params
        self.store: dict[tuple[str, int], Fragment] = {}
        # The first offloaded fragment with this seq is not stored (a disk error): it raises.
        self.fail_store_seq = fail_store_seq
        self.kill_after_packets = kill_after_packets
        # Frame packets (by seq, the reference frame aside) lost on the way, the target alive
        # and its liveliness never lost: what a router outage does to a client's puts.
        self.lose_packets = lose_packets
        # After this many packets the router goes down for a second (FakeBus.cut).
        self.cut_after_packets = cut_after_packets
        self.packets = 0
        self.killed = threading.Event()
        self.alive = True
        self._q: queue.Queue[Any] = queue.Queue()
        self.workers = OffloadWorkers(params, self._own, logging.getLogger("fake-cloud"))
        bus.subs.append((zenoh.KeyExpr(keys.fragments_all()), self._on_fragment))
        bus.subs.append((zenoh.KeyExpr(keys.frames_all()), self._on_frames))
        bus.subs.append((zenoh.KeyExpr(keys.relay_frames_all()), self._on_frames))  # via a peer
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _own(self, frag: Fragment) -> None:
        if frag.seq == self.fail_store_seq:
            self.fail_store_seq = None
            raise OSError("disk I/O error")
        self.store.setdefault((frag.edge_id, frag.seq), frag)

    def _on_fragment(self, sample: _Sample) -> None:
        if not self.alive:
            return
        frag = decode(sample.payload.to_bytes(), Fragment)
        new = (frag.edge_id, frag.seq) not in self.store
        self.store.setdefault((frag.edge_id, frag.seq), frag)
        ack = Ack(edge_id=frag.edge_id, seq=frag.seq, status="stored" if new else "duplicate")
        self.bus.deliver(self.keys.ack(frag.edge_id), encode(ack))

    def _on_frames(self, sample: _Sample) -> None:
        if self.alive:
            msg = decode(sample.payload.to_bytes(), (FramePacket, OffloadEnd))
            if isinstance(msg, FramePacket) and msg.T_edge_cam_ref is None and msg.seq in self.lose_packets:
                return
            self._q.put(msg)

    def _loop(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                return
            if not self.alive:
                continue
            out = self.workers.handle(msg)
            if out is not None and self.alive:
                self.bus.deliver(self.keys.ack(out.edge_id), encode(out))
            if isinstance(msg, FramePacket) and msg.T_edge_cam_ref is None:
                self.packets += 1
                if self.kill_after_packets is not None and self.packets == self.kill_after_packets:
                    self.kill()
                if self.packets == self.cut_after_packets:
                    self.bus.cut = True
                    threading.Timer(1.0, setattr, (self.bus, "cut", False)).start()

    def kill(self) -> None:
        self.alive = False
        while not self._q.empty():
            self._q.get_nowait()
        self.workers = OffloadWorkers(self.params, self._own, logging.getLogger("fake-cloud"))
        self.bus.liveliness_change(self.keys.alive("cloud"), alive=False)
        self.killed.set()

    def restart(self) -> None:
        self.alive = True
        self.bus.liveliness_change(self.keys.alive("cloud"), alive=True)

    def close(self) -> None:
        self._q.put(None)


class FakeRelay:
    """A peer forwarding an origin's frames to the cloud (placement ``cloud-via:<peer>``), that
    hangs after forwarding ``forward`` frame packets (it forwards nothing more: what it held is
    lost) and whose liveliness token goes after it has swallowed ``drops`` more messages."""

    def __init__(self, bus: FakeBus, keys: Keys, peer_id: str, forward: int, drops: int) -> None:
        self.bus, self.keys, self.peer_id = bus, keys, peer_id
        self.forward, self.drops = forward, drops
        self.forwarded = self.dropped = 0
        bus.subs.append((zenoh.KeyExpr(keys.peer_forward_for(peer_id)), self._on_forward))

    def _on_forward(self, sample: _Sample) -> None:
        data = sample.payload.to_bytes()
        if self.forwarded >= self.forward:
            self.dropped += 1
            if self.dropped == self.drops:
                self.bus.liveliness_change(self.keys.alive(self.peer_id), alive=False)
            return
        msg = decode(data, (FramePacket, OffloadEnd))
        origin = msg.meta.edge_id if isinstance(msg, FramePacket) else msg.edge_id
        self.forwarded += isinstance(msg, FramePacket)
        self.bus.deliver(self.keys.relay_frames(self.peer_id, origin), data)


SMALL_FRAMES = 36


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SyntheticConfig.from_preset(
        "room", frames=SMALL_FRAMES, laps=0.5, width=160, height=120, fps_hz=10.0
    )
    out = tmp_path_factory.mktemp("smallscene")
    write_tum_folder(out, SyntheticSource(cfg), fps_hz=10.0)
    return out


def _run_edge(
    scene_dir: Path,
    tmp_path: Path,
    kill_after_packets: int | None,
    restart_after_s: float = 0.3,
    lose_packets: range = range(0),
    cut_after_packets: int | None = None,
    realtime: bool = False,
    relay: tuple[int, int] | None = None,
    fail_store_seq: int | None = None,
) -> tuple[EdgeNode, FakeCloud]:
    s = Settings()
    s.edge.realtime = realtime
    s.edge.dataset = str(scene_dir)
    s.edge.spill_dir = tmp_path / "spill"
    s.edge.ack_timeout_s = 0.3
    s.edge.params.fragment_frames = 5
    bus = FakeBus()
    cloud = FakeCloud(
        bus, Keys(s.site), s.edge.params, kill_after_packets, lose_packets, cut_after_packets, fail_store_seq
    )
    edge = EdgeNode(s)
    edge.placement = "cloud"  # as if the scheduler said so (no decision time: never stale)
    if relay is not None:  # (frame packets it forwards, messages it swallows before its token goes)
        FakeRelay(bus, Keys(s.site), "p1", *relay)
        edge.placement = "cloud-via:p1"
    edge.session = FakeSession(bus)  # type: ignore[assignment]
    runner = threading.Thread(target=edge.main_loop, daemon=True)
    runner.start()
    try:
        deadline = time.time() + 60
        restarted = False
        while edge.state not in ("done", "error"):
            assert time.time() < deadline, f"edge stuck in {edge.state}: {edge.stats()}"
            if cloud.killed.is_set() and not restarted:
                time.sleep(restart_after_s)
                cloud.restart()
                restarted = True
            time.sleep(0.05)
    finally:
        edge.stop.set()
        runner.join(10)
        cloud.close()
    return edge, cloud


def _check_stream(cloud: FakeCloud, frames: int) -> list[Fragment]:
    """Every frame in exactly one stored fragment, seqs 0..final without a gap, one final."""
    frags = [f for (e, _), f in sorted(cloud.store.items()) if e == "edge0"]
    seqs = [f.seq for f in frags]
    assert seqs == list(range(len(frags))), seqs
    indices = np.concatenate([f.frame_indices for f in frags])
    assert sorted(indices.tolist()) == list(range(frames)), indices.tolist()  # each frame once
    finals = [f.seq for f in frags if f.final]
    assert finals == [seqs[-1]], finals  # the stream is closed, exactly once
    assert frags[-1].frames_total == frames
    return frags


def test_offloaded_stream_ends_with_the_edges_own_final_fragment(small_scene: Path, tmp_path: Path) -> None:
    edge, cloud = _run_edge(small_scene, tmp_path, kill_after_packets=None)
    frags = _check_stream(cloud, SMALL_FRAMES)
    assert frags[-1].frame_indices.tolist() == [SMALL_FRAMES - 1]  # the last frame, fused here
    st = edge.stats()
    assert st["frames_offloaded"] == SMALL_FRAMES - 1
    assert st["offload_fallbacks"] == 0 and st["fragments_unacked"] == 0


@pytest.mark.parametrize("forward,drops", [(7, 2), (SMALL_FRAMES - 3, 3)])
def test_relaying_peer_dies_the_session_is_closed_with_the_cloud_directly(
    small_scene: Path, tmp_path: Path, forward: int, drops: int
) -> None:
    """cloud-via:p1, and p1 hangs after forwarding ``forward`` frames, then its token goes: the
    edge closes the session with the cloud over its own uplink (the cloud flushes what it took
    in and says how much that was) and re-processes the two frames p1 swallowed; with
    ``SMALL_FRAMES - 3`` the token goes with the session's end, which is re-sent directly."""
    edge, cloud = _run_edge(small_scene, tmp_path, kill_after_packets=None, relay=(forward, drops))
    _check_stream(cloud, SMALL_FRAMES)
    st = edge.stats()
    assert st["frames_via_peer"] == forward + 2 and st["frames_to_peer"] == 0
    assert st["offload_fallbacks"] == 1 and st["frames_replayed"] == 2
    assert st["fragments_unacked"] == 0 and st["mode"] == "local"
    assert edge.placement == "cloud-via:p1" and edge._wanted_mode() == "local"  # p1 is gone


@pytest.mark.parametrize("kill_after", [7, SMALL_FRAMES - 2])
def test_cloud_killed_mid_session_no_frame_lost_or_fused_twice(
    small_scene: Path, tmp_path: Path, kill_after: int
) -> None:
    """The cloud dies after fusing ``kill_after`` offloaded frames (its open fragment with it):
    the edge re-processes what no stored fragment holds, from the last stored one's pose; at
    ``SMALL_FRAMES - 2`` the stream ends while that handover is under way."""
    edge, cloud = _run_edge(small_scene, tmp_path, kill_after_packets=kill_after)
    _check_stream(cloud, SMALL_FRAMES)
    st = edge.stats()
    assert st["offload_fallbacks"] == 1 and st["frames_replayed"] > 0, st
    assert st["fragments_unacked"] == 0 and st["replay_kept"] == 0
    assert all(np.all(np.isfinite(f.T_frag_cam)) for f in cloud.store.values())


@pytest.mark.parametrize("lost", [range(12, 15), range(20, SMALL_FRAMES)], ids=["hole", "tail"])
def test_frames_lost_on_the_way_are_reprocessed_at_the_edge(
    small_scene: Path, tmp_path: Path, lost: range
) -> None:
    """Packets lost between a live edge and a live cloud (a router outage; no liveliness lost):
    the cloud takes in nothing after the first one missing and says how far it got when the
    session ends; the edge fuses the rest itself. Every frame once, the stream closed once."""
    edge, cloud = _run_edge(small_scene, tmp_path, kill_after_packets=None, lose_packets=lost)
    _check_stream(cloud, SMALL_FRAMES)
    st = edge.stats()
    # Offloaded: frames 0 .. SMALL_FRAMES - 2 as packets 0 ..; re-processed here: from the first lost.
    assert st["offload_fallbacks"] == 1 and st["frames_replayed"] == SMALL_FRAMES - 1 - lost.start, st
    assert st["fragments_unacked"] == 0 and st["replay_kept"] == 0


@pytest.mark.parametrize("fail_seq", [0, 2])
def test_a_fragment_the_cloud_could_not_store_is_made_again_by_the_edge(
    small_scene: Path, tmp_path: Path, fail_seq: int
) -> None:
    """The cloud's store fails on one offloaded fragment (its first, or a later one): no progress
    goes past it, the session takes in nothing more, and its end sends the edge back to the last
    durable point, from where it re-makes the fragment itself. Every frame once."""
    edge, cloud = _run_edge(small_scene, tmp_path, kill_after_packets=None, fail_store_seq=fail_seq)
    _check_stream(cloud, SMALL_FRAMES)
    st = edge.stats()
    assert cloud.fail_store_seq is None and cloud.workers.fragments_failed == 1
    assert st["offload_fallbacks"] == 1 and st["frames_replayed"] > 0, st
    # The session was known: with nothing of it kept (its first fragment failed), the edge says so.
    kept_none = "kept none of the" in st["last_offload_fallback"]
    assert kept_none == (fail_seq == 0) and "does not know" not in st["last_offload_fallback"], st
    assert st["fragments_unacked"] == 0 and st["replay_kept"] == 0


def test_an_edge_cut_off_from_its_router_fuses_locally_until_it_is_back(
    small_scene: Path, tmp_path: Path
) -> None:
    """The router goes down for a second after 8 packets: the edge sees its session lose the
    router (no liveliness change comes), falls back at once from the last stored fragment, fuses
    locally while cut off, and offloads again in a new session once the router is back."""
    # At the recorded 10 Hz the outage spans about 10 frames.
    edge, cloud = _run_edge(
        small_scene, tmp_path, kill_after_packets=None, cut_after_packets=8, realtime=True
    )
    _check_stream(cloud, SMALL_FRAMES)
    st = edge.stats()
    assert st["offload_fallbacks"] == 1 and st["frames_replayed"] > 0, st
    assert edge.offload_session >= 2, edge.offload_session  # offloading again after the outage
    assert st["frames_offloaded"] < SMALL_FRAMES - 1, st  # some fused here while cut off
    assert st["fragments_unacked"] == 0 and st["replay_kept"] == 0


def test_a_session_whose_start_never_came_is_left_to_the_origin() -> None:
    cfg = SyntheticConfig.from_preset("room", frames=4, laps=0.1, width=160, height=120, fps_hz=10.0)
    from edge_node.offload import encode_frame

    got: list[Fragment] = []
    w = OffloadWorkers(EdgeParams(fragment_frames=2), got.append, logging.getLogger("t"))
    frames = list(SyntheticSource(cfg))
    for i, frame in enumerate(frames[1:], start=1):  # packet 0 (the session's start) lost
        assert w.handle(encode_frame(frame, "edge0", i, session=5)) is None
    done = w.handle(OffloadEnd(edge_id="edge0", session=5, frames_sent=4, end_of_stream=False))
    assert got == [] and w.frames_received == 0
    assert done.packets_processed == 0 and done.frames_lost == 4 and done.T_edge_cam_last is None


def test_a_late_packet_of_an_older_session_does_not_replace_the_open_one() -> None:
    """A packet of session 2 that a relaying peer forwards after the origin has opened session 3
    (a router flap hid the peer, the origin closed 2 with the cloud directly): it is counted as
    stale and dropped, and session 3 goes on taking its packets."""
    cfg = SyntheticConfig.from_preset("room", frames=6, laps=0.1, width=160, height=120, fps_hz=10.0)
    from edge_node.offload import encode_frame

    got: list[Fragment] = []
    w = OffloadWorkers(EdgeParams(fragment_frames=2), got.append, logging.getLogger("t"))
    frames = list(SyntheticSource(cfg))
    assert w.handle(encode_frame(frames[0], "edge0", 0, session=3, fragment_seq_start=4)) is None
    assert w.handle(encode_frame(frames[1], "edge0", 1, session=3)) is None
    assert w.handle(encode_frame(frames[5], "edge0", 7, session=2)) is None  # late, older
    assert w.stale_packets == 1 and w.sessions["edge0"].session == 3
    assert not w.sessions["edge0"].broken
    for i, frame in enumerate(frames[2:4], start=2):
        w.handle(encode_frame(frame, "edge0", i, session=3))
    done = w.handle(OffloadEnd(edge_id="edge0", session=3, frames_sent=4, end_of_stream=False))
    assert done.packets_processed == 4 and done.frames_lost == 0
    assert [f.seq for f in got] == [4, 5] and w.frames_received == 4


def test_progress_names_the_packets_each_fragment_holds() -> None:
    cfg = SyntheticConfig.from_preset("room", frames=12, laps=0.2, width=160, height=120, fps_hz=10.0)
    from edge_node.offload import encode_frame

    got: list[Fragment] = []
    params = EdgeParams(fragment_frames=4)
    w = OffloadWorkers(params, got.append, logging.getLogger("t"))
    outs = []
    for i, frame in enumerate(SyntheticSource(cfg)):
        pkt = encode_frame(frame, "edge0", i, session=3, fragment_seq_start=7 if i == 0 else None)
        outs.append(w.handle(pkt))
    progress = [o for o in outs if isinstance(o, OffloadProgress)]
    assert [(p.fragment_seq, p.packets_before) for p in progress] == [(7, 4), (8, 8)]
    for p, frag in zip(progress, got, strict=True):
        assert frag.frame_indices.tolist() == list(range(p.packets_before - 4, p.packets_before))
        assert np.allclose(p.T_edge_cam_last, frag.T_edge_frag @ frag.T_frag_cam[-1])
        assert p.session == 3 and p.edge_id == "edge0"
    assert decode(encode(progress[0]), OffloadProgress) == progress[0]


def test_a_fragment_not_handed_on_ends_the_session_at_the_last_progress() -> None:
    cfg = SyntheticConfig.from_preset("room", frames=12, laps=0.2, width=160, height=120, fps_hz=10.0)
    from edge_node.offload import encode_frame

    got: list[Fragment] = []

    def store(frag: Fragment) -> None:
        if frag.seq == 8:
            raise OSError("disk full")
        got.append(frag)

    w = OffloadWorkers(EdgeParams(fragment_frames=4), store, logging.getLogger("t"))
    outs = []
    for i, frame in enumerate(SyntheticSource(cfg)):
        pkt = encode_frame(frame, "edge0", i, session=3, fragment_seq_start=7 if i == 0 else None)
        outs.append(w.handle(pkt))
    progress = [o for o in outs if isinstance(o, OffloadProgress)]
    assert [(p.fragment_seq, p.packets_before) for p in progress] == [(7, 4)]  # none past 8
    assert w.fragments_failed == 1 and w.sessions["edge0"].packets_refused == 12 - 9
    done = w.handle(OffloadEnd(edge_id="edge0", session=3, frames_sent=12, end_of_stream=True))
    assert (done.next_fragment_seq, done.packets_processed, done.frames_lost) == (8, 4, 8)
    assert np.allclose(done.T_edge_cam_last, progress[0].T_edge_cam_last)
    assert [f.seq for f in got] == [7] and "edge0" not in w.sessions  # nothing flushed after it


def test_a_packet_whose_frame_fails_ends_the_session_at_the_last_progress() -> None:
    """Frame indices that do not increase (a camera whose counter restarted, a buggy origin)
    make the fragment invalid as it closes: the worker logs it, refuses the session's later
    packets and answers its end from the last progress, so the origin re-processes the rest
    (the error used to escape handle() and end the serving peer edge, its own stream too)."""
    import dataclasses

    cfg = SyntheticConfig.from_preset("room", frames=7, laps=0.1, width=160, height=120, fps_hz=10.0)
    from edge_node.offload import encode_frame

    got: list[Fragment] = []
    w = OffloadWorkers(EdgeParams(fragment_frames=2), got.append, logging.getLogger("t"))
    frames = list(SyntheticSource(cfg))
    indices = [0, 1, 2, 3, 4, 4, 6]  # packet 5 repeats index 4: its fragment fails as packet 6 closes it
    outs = [
        w.handle(
            encode_frame(
                dataclasses.replace(frames[i], index=ix),
                "edge0",
                i,
                session=3,
                fragment_seq_start=0 if i == 0 else None,
            )
        )
        for i, ix in enumerate(indices)
    ]
    assert w.packets_failed == 1 and w.sessions["edge0"].failed
    progress = [o for o in outs if isinstance(o, OffloadProgress)]
    done = w.handle(OffloadEnd(edge_id="edge0", session=3, frames_sent=7, end_of_stream=True))
    assert [f.seq for f in got] == [0, 1] and done.packets_processed == progress[-1].packets_before == 4
    assert done.next_fragment_seq == progress[-1].fragment_seq + 1 and done.frames_processed == 0
    assert "edge0" not in w.sessions


def test_a_serving_peer_stops_while_an_origin_keeps_offloading(small_scene: Path, tmp_path: Path) -> None:
    """SIGTERM on a peer that an origin offloads to without a pause: the peer stops within a
    second (it drained "until empty", which an origin under back-pressure never lets happen)."""
    import dataclasses

    from edge_node.offload import encode_frame

    s = Settings()
    s.edge.id = "p1"
    s.edge.serve_only = True
    s.edge.dataset = str(small_scene)
    s.edge.spill_dir = tmp_path / "spill"
    bus = FakeBus()
    peer = EdgeNode(s)
    peer.session = FakeSession(bus)  # type: ignore[assignment]
    runner = threading.Thread(target=peer.main_loop, daemon=True)
    runner.start()
    cfg = SyntheticConfig.from_preset("room", frames=4, laps=0.1, width=160, height=120, fps_hz=10.0)
    frames = list(SyntheticSource(cfg))
    key = Keys(s.site).peer_frames("edge0", "p1")
    origin_stop = threading.Event()

    def origin() -> None:  # its puts block while the peer's inbox is full (back-pressure)
        bus.deliver(key, encode(encode_frame(frames[0], "edge0", 0, session=1, fragment_seq_start=0)))
        seq = 0
        while not origin_stop.is_set():
            seq += 1
            frame = dataclasses.replace(frames[seq % 4], index=seq)
            bus.deliver(key, encode(encode_frame(frame, "edge0", seq, session=1)))

    sender = threading.Thread(target=origin, daemon=True)
    sender.start()
    try:
        deadline = time.time() + 30
        while peer.peer_workers.frames_received < 5 and time.time() < deadline:
            time.sleep(0.05)
        assert peer.peer_workers.frames_received >= 5
        t_stop = time.time()
        peer.stop.set()  # what SIGTERM does
        runner.join(10)
        assert not runner.is_alive() and time.time() - t_stop < 3.0
        origin_stop.set()
        sender.join(2)  # its callback's put returns once the peer stopped (the frame is dropped)
        assert not sender.is_alive()
    finally:
        origin_stop.set()
        peer.stop.set()


class _RelayCloud:
    """Stores an edge's own and relayed fragments first-wins and acks them to the origin;
    ``up`` False: down (it receives nothing; its store survives, as the cloud's SQLite does)."""

    def __init__(self, bus: FakeBus, keys: Keys) -> None:
        self.bus, self.keys, self.up = bus, keys, True
        self.store: dict[tuple[str, int], Fragment] = {}
        bus.subs.append((zenoh.KeyExpr(keys.fragments_all()), self._on_fragment))
        bus.subs.append((zenoh.KeyExpr(keys.relay_fragments_all()), self._on_fragment))

    def _on_fragment(self, sample: _Sample) -> None:
        if not self.up:
            return
        frag = decode(sample.payload.to_bytes(), Fragment)
        self.store.setdefault((frag.edge_id, frag.seq), frag)
        self.bus.deliver(
            self.keys.ack(frag.edge_id), encode(Ack(edge_id=frag.edge_id, seq=frag.seq, status="stored"))
        )


def _start_peer_pair(
    bus: FakeBus, scene_dir: Path, tmp_path: Path
) -> tuple[EdgeNode, EdgeNode, list[threading.Thread]]:
    """A serving peer p1 and edge0 offloading to it (``peer:p1``), both running on ``bus``."""

    def settings(node: str, serve_only: bool) -> Settings:
        s = Settings()
        s.edge.id = node
        s.edge.realtime = False
        s.edge.serve_only = serve_only
        s.edge.dataset = str(scene_dir)
        s.edge.spill_dir = tmp_path / "spill"
        s.edge.ack_timeout_s = 0.3
        s.edge.params.fragment_frames = 5
        return s

    peer = EdgeNode(settings("p1", True))
    peer.session = FakeSession(bus)  # type: ignore[assignment]
    edge = EdgeNode(settings("edge0", False))
    edge.placement = "peer:p1"
    edge.session = FakeSession(bus)  # type: ignore[assignment]
    threads = [threading.Thread(target=n.main_loop, daemon=True) for n in (peer, edge)]
    threads[0].start()
    time.sleep(0.3)
    threads[1].start()
    return peer, edge, threads


def test_an_edge_names_its_relaying_peer_before_its_first_frame_and_revokes_it_after(
    small_scene: Path, tmp_path: Path
) -> None:
    """The cloud takes a peer's relayed fragments only while their origin names that peer on its
    own key (services/relay_gate.py): the edge says "no peer" at its start, names p1 before it
    sends p1 its first frame, and says "no peer" again once the session is closed."""
    bus = FakeBus()
    keys = Keys("local")
    cloud = _RelayCloud(bus, keys)
    seen: list[tuple[str, str | None]] = []
    frames_key = zenoh.KeyExpr(keys.peer_frames("edge0", "p1"))
    bus.subs.append(
        (
            zenoh.KeyExpr(keys.relay_grants_all()),
            lambda smp: seen.append((str(smp.key_expr), decode(smp.payload.to_bytes(), RelayGrant).relay)),
        )
    )
    bus.subs.append((frames_key, lambda smp: seen.append(("frame", None))))
    peer, edge, threads = _start_peer_pair(bus, small_scene, tmp_path)
    try:
        deadline = time.time() + 60
        while edge.state not in ("done", "error") and time.time() < deadline:
            time.sleep(0.02)
    finally:
        edge.stop.set()
        peer.stop.set()
        for t in threads:
            t.join(10)
    assert edge.state == "done" and edge.stats()["offload_fallbacks"] == 0
    grants = [(k, r) for k, r in seen if k != "frame"]
    assert {k for k, _ in grants} == {keys.relay_grant("edge0"), keys.relay_grant("p1")}
    mine = [(i, r) for i, (k, r) in enumerate(seen) if k == keys.relay_grant("edge0")]
    frame_at = [i for i, (k, _) in enumerate(seen) if k == "frame"]
    assert mine[0][1] is None and mine[-1][1] is None, mine  # "no peer" at its start and at the end
    named = [i for i, r in mine if r == "p1"]
    assert named and named[0] < frame_at[0] and mine[-1][0] > frame_at[-1], (mine, frame_at)
    frags = [f for (e, _), f in sorted(cloud.store.items()) if e == "edge0"]
    assert sorted(np.concatenate([f.frame_indices for f in frags]).tolist()) == list(range(SMALL_FRAMES))


def test_a_peer_that_goes_after_closing_the_session_cleanly_loses_no_frame(
    small_scene: Path, tmp_path: Path
) -> None:
    """The peer answers the session's end (OffloadDone) while the cloud is down, so its relayed
    fragments are not stored yet; then it is stopped, its relay outbox with it. The edge kept
    the session's frames until the cloud acknowledged those fragments, so it falls back and
    makes them itself: every frame is stored (it let them go at the peer's answer before, and
    frames 0..34 of 36 were missing while the edge reported done)."""
    bus = FakeBus()
    keys = Keys("local")
    cloud = _RelayCloud(bus, keys)
    peer, edge, threads = _start_peer_pair(bus, small_scene, tmp_path)
    deadline = time.time() + 90
    peer_gone_at = None
    try:
        while edge.state not in ("done", "error") and time.time() < deadline:
            if cloud.up and peer_gone_at is None and edge.frames_done >= SMALL_FRAMES - 1:
                cloud.up = False  # down just as the session closes
            if not cloud.up and peer_gone_at is None and edge._done.is_set():
                peer.stop.set()  # the peer answered the end; now it is stopped (SIGTERM)
                threads[0].join(10)
                bus.liveliness_change(keys.alive("p1"), alive=False)
                peer_gone_at = time.time()
            if peer_gone_at is not None and not cloud.up and time.time() - peer_gone_at > 0.5:
                cloud.up = True  # back: the edge re-sends what is not acknowledged
            time.sleep(0.005)
        assert peer_gone_at is not None, "the scenario did not happen: the peer never answered"
    finally:
        edge.stop.set()
        peer.stop.set()
        for t in threads:
            t.join(10)
    assert edge.state == "done"
    frags = [f for (e, _), f in sorted(cloud.store.items()) if e == "edge0"]
    indices = sorted(np.concatenate([f.frame_indices for f in frags]).tolist())
    assert indices == list(range(SMALL_FRAMES)), sorted(set(range(SMALL_FRAMES)) - set(indices))
    assert edge.stats()["offload_fallbacks"] == 1


def test_busy_time_is_thread_cpu_not_wall_nor_the_fragment_callback() -> None:
    """A frame's energy time is its CPU time: waiting (for the cores, here a sleep inside the
    pipeline) counts in the wall time only, and the fragment callback in neither."""
    cfg = SyntheticConfig.from_preset("room", frames=6, laps=0.1, width=160, height=120, fps_hz=10.0)
    from edge_node.offload import encode_frame

    def slow_callback(_frag: Fragment) -> None:
        time.sleep(0.05)
        sum(range(200_000))  # CPU spent on the fragment's way on, not on this node's fusion

    w = OffloadWorkers(EdgeParams(fragment_frames=2), slow_callback, logging.getLogger("t"))
    frames = list(SyntheticSource(cfg))
    w.handle(encode_frame(frames[0], "edge0", 0, session=1, fragment_seq_start=0))
    real_process = None
    for i, frame in enumerate(frames[1:], start=1):
        pkt = encode_frame(frame, "edge0", i, session=1)
        sess = w.sessions["edge0"]
        if real_process is None:
            real_process = sess.pipeline.process

            def waiting_process(f: Any, _real: Callable = real_process) -> Any:
                time.sleep(0.1)  # off the CPU, as when another process holds the cores
                return _real(f)

            sess.pipeline.process = waiting_process  # type: ignore[method-assign]
        c0, b0, wb0 = time.thread_time(), w.busy_s, w.wall_busy_s
        bg0 = sess.pipeline.stats.background_cpu_s
        w.handle(pkt)
        cpu = time.thread_time() - c0
        # A fragment closed on the pipeline's worker thread: its CPU is this node's, not ours.
        bg = sess.pipeline.stats.background_cpu_s - bg0
        assert w.last_busy_s == pytest.approx(w.busy_s - b0)
        assert w.last_wall_busy_s == pytest.approx(w.wall_busy_s - wb0)
        assert w.last_wall_busy_s >= 0.1 + (w.last_busy_s - bg) - 1e-3  # the sleep is wall time only
        assert w.last_busy_s <= cpu + bg + 1e-6
    assert w.frames_received == 6
    # The callback ran (fragments of two frames) but its CPU is not this node's busy time.
    bg_total = w.sessions["edge0"].pipeline.stats.background_cpu_s
    assert w._callback_cpu_s > 0 and w.busy_s - bg_total < w.wall_busy_s - 0.5


# --- the real services as processes ------------------------------------------------------------


def _ate(bench: Bench, scene_dir: Path) -> float:
    ts, T = read_tum_trajectory(bench.settings.cloud.output_dir / "trajectory.txt")
    tg, G = read_tum_trajectory(scene_dir / "groundtruth.txt")
    return ate(ts, T, tg, G).ate_rmse_m


@pytest.mark.integration
def test_everything_offloaded_to_the_cloud(scene: Path, tmp_path: Path) -> None:  # noqa: F811
    bench = Bench(scene, tmp_path)
    bench.settings.scheduler.fixed_placement = "cloud"
    try:
        bench.start()
        final = bench.wait_finished()
        st = bench.statuses()
        # Until the first decision arrives (about a second) an edge fuses locally.
        offloaded = sum(st[e].stats["frames_offloaded"] for e in bench.edges)
        assert offloaded >= FRAMES // 2
        assert final.stats["frames_offloaded_received"] == offloaded
        _check_complete(bench, final)
        assert _ate(bench, scene) < 0.05
    finally:
        bench.close()


@pytest.mark.integration
def test_live_switch_cloud_then_local(scene: Path, tmp_path: Path) -> None:  # noqa: F811
    """Start offloaded; the scheduler dies, the edges fall back to local fusion mid-sequence."""
    bench = Bench(scene, tmp_path)
    bench.settings.scheduler.fixed_placement = "cloud"
    bench.settings.edge.decision_timeout_s = 1.5
    try:
        bench.start()
        bench.wait(
            lambda st: all(e in st and st[e].stats.get("frames_offloaded", 0) >= 5 for e in bench.edges),
            60,
            "edges offloading",
        )
        bench.cluster.kill("scheduler")
        final = bench.wait_finished()
        st = bench.statuses()
        for e in bench.edges:
            s = st[e].stats
            assert s["placement_switches"] >= 2, s  # local -> cloud -> local
            assert 0 < s["frames_offloaded"] < FRAMES // 2
            assert s["fragments_local"] > 0 and s["fragments_remote"] > 0
            assert s["offload_errors"] == 0
        _check_complete(bench, final)  # every frame once, every fragment fused once
        assert _ate(bench, scene) < 0.05  # the pose chain carried across both switches
        T = read_tum_trajectory(bench.settings.cloud.output_dir / "trajectory.txt")[1]
        assert np.all(np.isfinite(T))
    finally:
        bench.close()


@pytest.mark.integration
def test_live_switch_peer_then_local(scene: Path, tmp_path: Path) -> None:  # noqa: F811
    """edge0 offloads to edge1 (which fuses its own frames too and relays edge0's fragments);
    the scheduler dies, edge0 falls back to local mid-sequence: every frame once, in order."""
    bench = Bench(scene, tmp_path)
    bench.settings.scheduler.fixed_placement = "peer:edge1"
    bench.settings.edge.decision_timeout_s = 1.5
    try:
        bench.start()
        bench.wait(
            lambda st: "edge0" in st and st["edge0"].stats.get("frames_to_peer", 0) >= 5,
            60,
            "edge0 offloading to edge1",
        )
        bench.cluster.kill("scheduler")
        final = bench.wait_finished()
        st = bench.statuses()
        s0, s1 = st["edge0"].stats, st["edge1"].stats
        assert s0["placement_switches"] >= 2, s0  # local -> peer:edge1 -> local
        assert 0 < s0["frames_to_peer"] < FRAMES // 2 and s0["offload_errors"] == 0
        assert s0["fragments_local"] > 0 and s0["fragments_remote"] > 0
        assert s1["frames_to_peer"] == 0 and s1["peer_frames_served"] == s0["frames_to_peer"]
        assert s1["relayed_fragments"] > 0 and s1["relay_unacked"] == 0
        assert final.stats["frames_offloaded_received"] == 0  # nothing went to the cloud
        assert final.stats["relays_refused"] == 0 and final.stats["relays_held"] == 0  # edge0 named edge1
        _check_complete(bench, final)  # every frame once, every fragment fused once
        assert _ate(bench, scene) < 0.05
    finally:
        bench.close()


def test_reported_frame_time_leaves_out_each_sessions_first_packets(small_scene: Path) -> None:
    """A session's start (its pipeline made, the first step seeded from features) is not what
    its frames cost: the frame time a cloud or peer reports (``steady_*``) leaves out each
    session's first ``WARMUP_PACKETS``; the latency record (``frame_ms``) keeps every frame."""
    from edge_node.offload import encode_frame
    from edge_node.sources import open_source
    from services.offload_worker import WARMUP_PACKETS

    src = open_source(str(small_scene))
    workers = OffloadWorkers(EdgeParams(), lambda _frag: None, logging.getLogger("test"))
    n = 6
    for session in (1, 2):
        for seq in range(n):
            start = 0 if seq == 0 else None
            pkt = encode_frame(src.frame(seq), "e0", seq, session=session, fragment_seq_start=start)
            workers.handle(pkt)
    assert len(workers.frame_ms) == 2 * n
    assert len(workers.steady_frame_ms) == len(workers.steady_packet_ms) == 2 * (n - WARMUP_PACKETS)
    # The packet time holds the frame's own time and its decoding.
    pairs = zip(workers.steady_packet_ms.values(), workers.steady_frame_ms.values(), strict=True)
    assert all(p >= f for p, f in pairs)


def _offline_edge(scene_dir: Path, tmp_path: Path) -> tuple[EdgeNode, FakeBus]:
    s = Settings()
    s.edge.dataset = str(scene_dir)
    s.edge.spill_dir = tmp_path / "spill"
    edge = EdgeNode(s)
    bus = FakeBus()
    edge.session = FakeSession(bus)  # type: ignore[assignment]
    return edge, bus


def _ack(edge: EdgeNode, seq: int) -> None:
    ack = Ack(edge_id=edge.node_id, seq=seq, status="stored")
    edge._on_ack(_Sample(edge.keys.ack(edge.node_id), encode(ack)))  # type: ignore[arg-type]


def test_only_the_peer_offloaded_to_answers_on_its_done_key(small_scene: Path, tmp_path: Path) -> None:
    """Any edge may put under its own keys, so ``edge/<X>/peer/<me>/done`` reaches this edge
    from every X. That key went to the cloud's ack handler: an Ack there made the edge drop its
    unstored fragments (and a peer's relayed ones, their only copy), and any edge's progress or
    close for a guessed session number released kept frames or closed a cloud session (the
    security review's reproductions). Now only the session's own peer is heard there, and only
    its progress and close; an ack must come on the ack key of the edge it names."""
    edge, _bus = _offline_edge(small_scene, tmp_path)
    keys = edge.keys
    for seq in range(3):
        edge.outbox.add(seq, keys.fragment(edge.node_id, seq), b"fragment", time.time())

    def put(key: str, msg: Any) -> None:
        edge._on_peer_done(_Sample(key, encode(msg))) if "/peer/" in key else edge._on_ack(
            _Sample(key, encode(msg))  # type: ignore[arg-type]
        )

    for seq in range(3):  # an Ack on another edge's done key, and one on another edge's ack key
        put(keys.peer_done("edge9", edge.node_id), Ack(edge_id=edge.node_id, seq=seq, status="stored"))
        put(keys.ack("edge9"), Ack(edge_id=edge.node_id, seq=seq, status="stored"))
    assert edge.outbox.seqs() == [0, 1, 2] and not edge.acked

    edge.placement = "cloud"
    edge._start_offload("cloud")
    for i in range(4):
        edge.replay.add(i, "k", b"frame", time.time())
    progress = OffloadProgress(
        edge_id=edge.node_id,
        session=edge.offload_session,
        fragment_seq=3,
        packets_before=4,
        T_edge_cam_last=np.eye(4),
    )
    done = OffloadDone(
        edge_id=edge.node_id,
        session=edge.offload_session,
        next_fragment_seq=10**12,
        frames_processed=0,
        frames_lost=0,
        packets_processed=4,
        T_edge_cam_last=np.eye(4),
    )
    put(keys.peer_done("edge9", edge.node_id), progress)  # a cloud session: no peer answers it
    put(keys.peer_done("edge9", edge.node_id), done)
    assert edge._durable is None and not edge._progress and not edge._done.is_set() and len(edge.replay) == 4
    assert edge.answers_refused == 8

    edge.mode = "local"
    edge._start_offload("peer:edge1")
    progress = progress.model_copy(update={"session": edge.offload_session})
    done = done.model_copy(update={"session": edge.offload_session})
    put(keys.peer_done("edge9", edge.node_id), progress)
    assert not edge._progress
    put(keys.peer_done("edge1", edge.node_id), progress)  # the session's own peer is heard
    assert list(edge._progress) == [3]  # (durable once the cloud has stored the peer's fragment 3)
    put(keys.peer_done("edge1", edge.node_id), done)
    assert edge._done.is_set() and edge._done_msg == done
    assert edge.answers_refused == 9
    edge.mode = "local"  # the session over: the peer's second close (a re-sent end's) is no refusal
    put(keys.peer_done("edge1", edge.node_id), done)
    assert edge.answers_refused == 9
    _ack(edge, 0)  # the cloud's own ack still counts
    assert edge.outbox.seqs() == [1, 2] and 0 in edge.acked


def test_frames_the_target_could_not_track_count_as_lost(small_scene: Path, tmp_path: Path) -> None:
    """The cloud's or a peer's answer to a session says how many of its frames it lost; the
    edge reported only its own (3 lost where 29 were, in the edge review's run)."""
    edge, _bus = _offline_edge(small_scene, tmp_path)
    edge.placement = "cloud"
    edge._start_offload("cloud")
    done = OffloadDone(
        edge_id=edge.node_id,
        session=edge.offload_session,
        next_fragment_seq=edge.pipeline.next_seq,
        frames_processed=0,
        frames_lost=4,
        packets_processed=0,
        T_edge_cam_last=np.eye(4),
    )
    edge._on_ack(_Sample(edge.keys.ack(edge.node_id), encode(done)))  # type: ignore[arg-type]
    edge._end_offload(end_of_stream=False)
    st = edge.stats()
    assert st["frames_lost_remote"] == 4 and st["frames_lost"] == 4 + edge.pipeline.stats.frames_lost


def _liveliness(edge: EdgeNode, alive: bool, node: str = "cloud") -> None:
    kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE
    edge._on_liveliness(_Sample(edge.keys.alive(node), b"", kind))  # type: ignore[arg-type]


def test_a_late_ack_does_not_bring_back_a_cloud_whose_token_went(small_scene: Path, tmp_path: Path) -> None:
    """An ack in flight when the cloud's token goes arrives after the DELETE: it used to take
    the cloud out of the edge's targets-down set, so the edge offloaded to the dead cloud and
    its main loop waited offload_done_timeout_s (60 s) for the session's end. Only an answer to
    a fragment sent after the DELETE (or the token's return) brings the cloud back."""
    edge, _bus = _offline_edge(small_scene, tmp_path)
    edge.placement = "cloud"
    assert edge._wanted_mode() == "cloud"
    edge.outbox.add(0, "k/0", b"x", time.time())
    time.sleep(0.01)
    _liveliness(edge, alive=False)
    assert edge._wanted_mode() == "local"
    _ack(edge, 0)  # sent before the DELETE: late
    assert edge._wanted_mode() == "local" and edge.stats()["fragments_acked"] == 1
    time.sleep(0.01)
    edge.outbox.add(1, "k/1", b"x", time.time())  # (re-)sent after it, and answered: up
    _ack(edge, 1)
    assert edge._wanted_mode() == "cloud"
    _liveliness(edge, alive=False)
    _liveliness(edge, alive=True)  # the token's return
    assert edge._wanted_mode() == "cloud"


def test_an_edge_remembers_a_bounded_number_of_stored_seqs(small_scene: Path, tmp_path: Path) -> None:
    """The seqs the cloud stored are asked about only within an offload session: past
    ACKED_KEPT those below the next fragment's are let go (the count stays whole)."""
    from services.edge import ACKED_KEPT

    edge, _bus = _offline_edge(small_scene, tmp_path)
    n = ACKED_KEPT + 100
    for seq in range(n):
        edge.outbox.add(seq, f"k/{seq}", b"x", time.time())
        edge.pipeline.next_seq = seq + 1
        _ack(edge, seq)
    assert len(edge.acked) <= ACKED_KEPT and edge.stats()["fragments_acked"] == n
    _ack(edge, 3)  # a repeated ack of one let go: not counted again
    assert edge.stats()["fragments_acked"] == n
    edge.local_ms.append(5.0)
    assert edge.stats()["energy_model"]["t_exec_wall_s"] >= 0.005


def test_a_switch_from_the_cloud_to_a_peer_counts_once(small_scene: Path, tmp_path: Path) -> None:
    """placement_switches counted cloud -> peer twice (the session's close and the next
    one's start); a switch is one change of where the frames go."""
    edge, _bus = _offline_edge(small_scene, tmp_path)
    ends: list[bool] = []
    edge._end_offload = lambda end_of_stream: (ends.append(end_of_stream), edge._close_session())  # type: ignore[method-assign]
    for want in ("cloud", "peer:p1", "local"):
        edge._switch(want)
        assert edge.mode == want
    assert edge.stats()["placement_switches"] == 3 and ends == [False, False]


class _HeadSession(FakeSession):
    """A session whose cloud answers the stream-head query with ``head``."""

    def __init__(self, bus: FakeBus, head: Any) -> None:
        super().__init__(bus)
        self.head = head

    def get(self, _key: str, **_kw: Any) -> list:
        class _Ok:
            payload = _Payload(encode(self.head))

        class _Reply:
            ok = _Ok()

        return [_Reply()]


def test_a_restarted_camera_edge_goes_on_after_the_stored_fragments(
    small_scene: Path, tmp_path: Path
) -> None:
    """A camera's edge (a live source whose frames start again from 0 when it is opened again)
    restarts while the cloud holds fragments 0..2 and 4 of its stream (3 died unacknowledged with
    the old run): it numbers its fragments, frames and timestamps on after the newest, its first
    frame posed where that one's last frame was and fused here even though its placement is
    the cloud, so that nothing it sends is taken for a re-sent copy (and dropped) and the cloud
    continues from that pose, not from the identity."""
    from proto import StreamHead

    T_last = np.eye(4)
    T_last[:3, 3] = [0.5, -0.2, 1.0]
    head = StreamHead(
        edge_id="edge0",
        next_seq=3,
        last_frame_index=29,
        T_edge_cam_last=np.eye(4),
        max_seq=4,
        max_frame_index=49,
        max_timestamp_s=4.9,
        T_edge_cam_max=T_last,
    )
    s = Settings()
    s.edge.dataset = f"replay:{small_scene}@4"
    s.edge.spill_dir = tmp_path / "spill"
    s.edge.ack_timeout_s = 0.3
    s.edge.params.fragment_frames = 5
    bus = FakeBus()
    cloud = FakeCloud(bus, Keys(s.site), s.edge.params, None)
    stored = [make_stored(seq) for seq in (0, 1, 2, 4)]
    for f in stored:
        cloud.store[("edge0", f.seq)] = f
    edge = EdgeNode(s)
    edge.source.repeats_on_restart = False  # as a camera: frames from 0 again
    edge.placement = "cloud"  # as if the scheduler said so
    edge.session = _HeadSession(bus, head)  # type: ignore[assignment]
    runner = threading.Thread(target=edge.main_loop, daemon=True)
    runner.start()
    try:
        deadline = time.time() + 60
        while edge.state not in ("done", "error"):
            assert time.time() < deadline, f"edge stuck in {edge.state}: {edge.stats()}"
            time.sleep(0.05)
    finally:
        edge.stop.set()
        runner.join(10)
        cloud.close()
    st = edge.stats()
    assert st["stream_continued"] and st["fragments_unacked"] == 0 and st["frames_offloaded"] > 0, st
    new = [f for (e, seq), f in sorted(cloud.store.items()) if seq >= 5]
    assert len(new) >= 2 and [f.seq for f in new] == list(range(5, 5 + len(new)))
    assert all(cloud.store[("edge0", f.seq)] is f for f in stored)  # the stored ones untouched
    assert ("edge0", 3) not in cloud.store and new[-1].final
    indices = np.concatenate([f.frame_indices for f in new])
    assert indices[0] == 50 and np.all(np.diff(indices) > 0)
    stamps = np.concatenate([f.frame_timestamps_s for f in new])
    assert stamps[0] == pytest.approx(4.9 + 1 / edge.source.fps_hz) and np.all(np.diff(stamps) > 0)
    poses = [f.T_edge_frag @ T for f in new for T in f.T_frag_cam]
    assert np.allclose(poses[0], T_last)  # posed and fused here first
    # The cloud's part goes on from there: about a frame's motion per frame (the room circles at
    # 8 cm a frame; the source drops frames while the edge waits), no jump to the origin.
    per_frame = [
        np.linalg.norm(b[:3, 3] - a[:3, 3]) / (j - i)
        for a, b, i, j in zip(poses, poses[1:], indices, indices[1:], strict=False)
    ]
    assert max(per_frame) < 0.15, per_frame


def make_stored(seq: int) -> Fragment:
    from tests.test_proto import make_fragment

    return make_fragment(seq=seq, final=False, frames_total=None)


def test_a_restarted_scheduler_whose_clock_is_behind_is_followed(small_scene: Path, tmp_path: Path) -> None:
    """Decisions are numbered from the scheduler's clock at its start and an edge takes only
    a number above the last it took: one started again on a host whose clock is behind was
    ignored for hours. Its predecessor's token going, or decision_timeout_s without a
    decision taken, lets the next decision in whatever its number."""
    from proto import Decision

    edge, _bus = _offline_edge(small_scene, tmp_path)

    def decide(placement: str, seq: int) -> None:
        d = Decision(
            edge_id=edge.node_id,
            placement=placement,
            seq=seq,
            unix_s=time.time(),
            reason="test",
            costs={},
            dvfs_level=None,
            frequency_hz=None,
        )
        edge._on_decision(_Sample(edge.keys.decision(edge.node_id), encode(d)))  # type: ignore[arg-type]

    decide("cloud", 1_800_000_000_000)
    decide("local", 1_799_999_990_000)  # an older number: ignored, as a late decision is
    assert edge.placement == "cloud"
    _liveliness(edge, alive=False, node=edge.settings.scheduler.id)
    decide("local", 1_799_999_990_000)  # the next scheduler, 10 s behind
    assert edge.placement == "local"
    decide("cloud", 1_799_999_990_001)
    edge.last_decision_unix_s = time.time() - edge.settings.edge.decision_timeout_s - 1
    edge._check_scheduler()  # (its token's going unheard) silent for decision_timeout_s
    decide("cloud", 5)
    assert edge.placement == "cloud" and edge.decision_seq == 5


class _GatedCloud:
    """_RelayCloud with the cloud's real RelayGate in front of relayed fragments; ``restart``
    gives it a fresh gate (a restarted cloud holds no grant)."""

    def __init__(self, bus: FakeBus, keys: Keys) -> None:
        from services.relay_gate import RelayGate

        self.bus, self.keys, self.up = bus, keys, True
        self.store: dict[tuple[str, int], Fragment] = {}
        self.gate = RelayGate(wait_s=0.5)
        self.lock = threading.Lock()
        bus.subs.append((zenoh.KeyExpr(keys.fragments_all()), self._own))
        bus.subs.append((zenoh.KeyExpr(keys.relay_fragments_all()), self._relay))
        bus.subs.append((zenoh.KeyExpr(keys.relay_grants_all()), self._grant))

    def restart(self) -> None:
        from services.relay_gate import RelayGate

        with self.lock:
            self.gate = RelayGate(wait_s=0.5)
            self.up = True

    def _store(self, data: bytes) -> None:
        frag = decode(data, Fragment)
        self.store.setdefault((frag.edge_id, frag.seq), frag)
        ack = Ack(edge_id=frag.edge_id, seq=frag.seq, status="stored")
        self.bus.deliver(self.keys.ack(frag.edge_id), encode(ack))

    def _own(self, sample: _Sample) -> None:
        if self.up:
            self._store(sample.payload.to_bytes())

    def _relay(self, sample: _Sample) -> None:
        from services.relay_gate import Held

        if not self.up:
            return
        parts = str(sample.key_expr).split("/")
        with self.lock:
            h = Held(parts[4], parts[6], int(parts[8]), str(sample.key_expr), sample.payload.to_bytes(), 1)
            ready, _ = self.gate.offer(h)
            more, _ = self.gate.expire()
        for h in ready + more:
            self._store(h.item)

    def _grant(self, sample: _Sample) -> None:
        if not self.up:
            return
        with self.lock:
            ready = self.gate.grant(decode(sample.payload.to_bytes(), RelayGrant))
        for h in ready:
            self._store(h.item)


def test_a_peer_sessions_fragments_stay_granted_until_the_cloud_stored_them(
    small_scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cloud is down as a peer session ends, so the session's close times out waiting for
    its acks and leaves the fragments to the peer's re-sends; the cloud comes back restarted
    (no grant). The close revoked the grant, and every re-send was refused: frames 0-34 of 36
    missing while the edge reported done (a review's reproduction). Now the peer's seqs stay
    granted, refreshed every telemetry interval, until all are stored."""
    import services.edge as edge_mod

    monkeypatch.setattr(edge_mod, "PEER_STORED_WAIT_S", 1.0)
    bus = FakeBus()
    keys = Keys("local")
    cloud = _GatedCloud(bus, keys)
    peer, edge, threads = _start_peer_pair(bus, small_scene, tmp_path)
    down_at = None
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            if down_at is None and edge.frames_done >= SMALL_FRAMES - 8:
                cloud.up = False  # down as the session nears its end
                down_at = time.time()
            if down_at is not None and not cloud.up and edge.mode == "local" and time.time() - down_at > 2.5:
                cloud.restart()  # back after the close gave up waiting
            stored = cloud.up and not any(len(b) for b in peer.relay_outboxes.values())
            if edge.state in ("done", "error") and stored and edge._granted is None:
                break  # (the grant goes at the telemetry tick after the last ack)
            time.sleep(0.01)
    finally:
        edge.stop.set()
        peer.stop.set()
        for t in threads:
            t.join(10)
    assert down_at is not None and edge.state == "done"
    frags = [f for (e, _), f in sorted(cloud.store.items()) if e == "edge0"]
    got = sorted(np.concatenate([f.frame_indices for f in frags]).tolist()) if frags else []
    assert got == list(range(SMALL_FRAMES)), sorted(set(range(SMALL_FRAMES)) - set(got))
    assert edge._closing_grant is None and edge._granted is None  # all stored: the grant went
