"""The cloud fusion service: stores, acknowledges and fuses fragments; builds and serves the mesh.

Order of work for every fragment: decode (refused with a logged reason if bad), store durably
(SQLite, synced), acknowledge, then fuse. A restart reloads the store, so nothing acknowledged
is lost and a re-sent duplicate is acknowledged again but fused once.

Fusion is split in two paths, as SLAM back-ends split tracking from mapping:

* the fast path (main thread), per fragment: place it by its edge's odometry chain, fuse it into
  the world model (or its edge's own map), index it for place recognition, queue its loop
  candidates; then extract the mesh regions it touched and publish. Bounded work per fragment,
  and it never waits for the slow path;
* the slow path, behind it: loop-candidate verification and map-to-map registration run on a
  worker thread at a lower CPU priority (pure computation on immutable inputs; the verdicts are
  applied by the main thread between fragments), pose-graph optimisation and re-fusion of the
  fragments it moved run on the main thread only while no fragment waits. Under load the oldest
  queued candidates are shed (``cloud.shed_*``); corrections reach the mesh later.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import queue
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cloud_node import kernels
from cloud_node.fusion import CloudFusion, RegisterJob, TrainJob, VerifyJob
from cloud_node.incremental_mesh import from_legacy, to_legacy
from cloud_node.ply import encode_ply
from cloud_node.store import FragmentStore
from edge_node.sources.tum import write_tum_trajectory
from proto import (
    Ack,
    Fragment,
    FramePacket,
    MeshBlob,
    MeshUpdate,
    OffloadEnd,
    ProtoError,
    RelayGrant,
    StreamHead,
    Telemetry,
    decode,
    encode,
)
from proto.errors import BadKey
from proto.keys import edge_id_from_key, parse_fragment_key, parse_relay_fragment_key, parse_relay_frames_key
from proto.sealing import SealingError, is_sealed, load_key, open_sealed
from scheduler.profiles import load_profile
from services.config import Settings
from services.offload_worker import OffloadWorkers
from services.priority import SessionBoost
from services.relay_gate import RELAY_GRANT_WAIT_S, Held, RelayGate
from services.runtime import BLOCK, Node, cpu_load
from services.samples import Samples

TRACE_FRAGMENTS = 5000  # the latest fragments whose latency breakdown is kept (cloud_stats.json)
#: Waits before each further try to read a backlogged fragment the store failed to give back
#: (a transient disk error); after the last, it is left in the store, where a restart finds it.
READ_RETRY_S = (0.2, 0.5, 1.0, 2.0)
TIMELINE_STAGES = 5000  # the first main-thread stages kept with their start times (cloud_stats.json)


def _relay_frames_of(key: str) -> tuple[str, str] | None:
    """``(peer, origin)`` of a forwarded frames key, None for any other key."""
    try:
        _site, peer_id, origin_id = parse_relay_frames_key(key)
    except BadKey:
        return None
    return peer_id, origin_id


def _set_thread_nice(nice: int) -> None:
    """Give the calling thread ``nice`` where the OS lets it (Linux; raising priority needs root
    or CAP_SYS_NICE); elsewhere it keeps its priority and works the same."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)


class CloudNode(Node):
    role = "cloud"

    def __init__(self, settings: Settings) -> None:
        cs = settings.cloud
        super().__init__(settings, cs.id, cs.profile)
        # Fusion's compiled kernels, loaded (or compiled, on a machine's first run) before this
        # node joins Zenoh: not between its liveliness token and its subscriptions, where a
        # fragment put then would find no subscriber.
        warm_s = kernels.warm_up()
        if warm_s:
            self.log.info("fusion kernels ready in %.2f s", warm_s)
        # The fast path's session weight (see services.priority): with cloud.session_boost,
        # raised while a fragment is stored, fused or meshed, where the kernel lets it.
        self.boost = SessionBoost(cs.fast_path_nice, wanted=cs.session_boost)
        self._fast_tids: set[int] = set()  # Zenoh callback threads already at fast_path_nice
        self.log.info(
            "fast path session priority: %s",
            f"nice {cs.fast_path_nice} while busy"
            if self.boost.active
            else f"unchanged ({self.boost.reason})",
        )
        self.limits = settings.limits()
        sl = settings.sealing
        self.seal_key = load_key(sl.key_file) if sl.enabled and sl.key_file is not None else None
        self.unauthenticated = 0  # sealed payloads that did not open (wrong key, tampered, replayed)
        self.open_s = 0.0
        self.fusion = CloudFusion(cs.params)
        self.store = FragmentStore(cs.store_path)
        self.out_dir = Path(cs.output_dir)
        # Fragments are acknowledged once stored; fusing them is the main thread's work. The
        # inbox holds at most 64 decoded fragments in memory; past that, stored fragments wait
        # as keys in the backlog and are read back from the store when the inbox has room, so
        # a slow map never holds back an ack (the store is the queue; memory stays bounded).
        self.inbox: queue.Queue[tuple[Fragment, float]] = queue.Queue(maxsize=64)
        self._backlog: collections.deque[tuple[str, int, float]] = collections.deque()
        self.backlog_peak = 0
        self.fragments_backlogged = 0
        self.rejected = 0
        self.duplicates = 0
        self.conflicting = 0  # duplicates whose frames differ from the stored copy's (see _check_duplicate)
        self.last_conflict = ""
        self.store_errors = 0  # received fragments the store failed to take (never acked)
        self.store_corrupt = 0  # stored fragments a restart could not read, decode or fuse (skipped)
        self.not_fused = 0  # stored (and acked) fragments whose fusion failed (logged)
        self.last_not_fused_reason = ""
        self.store_read_errors = 0  # failed reads of backlogged fragments (each retried)
        self.fragments_unread = 0  # backlogged fragments given up after READ_RETRY_S (still stored)
        self._read_tries: dict[tuple[str, int], int] = {}
        self._refill_after = 0.0  # monotonic time of the next read try after a failed one
        self.last_reject_reason = ""
        self.reloaded = 0
        self.mesh_seq = 0
        self.mesh_ply = b""
        self.mesh_info: dict[str, Any] = {}
        self._dirty = False
        self._last_mesh_t = 0.0
        self._pending_since: list[float] = []  # receive times of fragments not yet in a mesh
        self.fragment_to_mesh_ms = Samples()  # (the latest SAMPLES_KEPT fragments' kept)
        self._finalize: list[zenoh.Query] = []
        self._ends: list[tuple[str, int, int | None]] = []  # replayed stream ends (see _ingest_fragment)
        # What each stored fragment ends with (its last frame's index and pose, final or not)
        # and each stream end the store holds: the answer to an edge that starts again.
        self._heads: dict[str, dict[int, tuple[int, np.ndarray, bool, float]]] = {}
        self._stored_ends: dict[str, int] = {}
        self._grid: tuple[float, int, float] | None = None  # see _take_grid
        self._reloaded_ends: list[tuple[str, int, int | None]] = []  # the store's (see _reload)
        self.device = load_profile(cs.profile)
        # Frames offloaded by edges: tracked and fused here with the edge's own pipeline code.
        # (A stream-head query travels the same queue: see _on_stream_query.)
        self.frames_inbox: queue.Queue[FramePacket | OffloadEnd | zenoh.Query] = queue.Queue(maxsize=256)
        self.workers = OffloadWorkers(
            settings.edge.params,
            self._ingest_local,
            self.log,
            resume_seq=self._held_next_seq,
            max_fragment_bytes=settings.fragment_bytes_limit(),
        )
        self.frames_rejected = 0
        self.frames_via_peer = 0  # offloaded frames a peer forwarded (cloud-via:<peer>)
        # Relayed samples are taken in only from the peer their origin names (services.relay_gate).
        # (Held for a grant at least three of the edges' grant refreshes, one a telemetry interval.)
        self.relay_gate = RelayGate(wait_s=max(RELAY_GRANT_WAIT_S, 3.0 * settings.telemetry_interval_s))
        self._relay_lock = threading.Lock()
        self.grants_refused = 0  # relay grants that did not decode, or came on another edge's key
        self.refine_history: list[dict] = []
        self.busy_s = 0.0  # time spent fusing, registering and meshing (for the energy model)
        self._lock = threading.Lock()
        # The fusion state is mutated by the main thread only; status queries read this snapshot.
        self._fusion_stats: dict[str, Any] = self.fusion.stats()
        # The slow path's worker: one job in flight at a time (the queue in CloudFusion stays
        # sheddable); results come back through _slow_out and are applied by the main thread.
        self.fusion.defer_verification = True
        self._slow_in: queue.Queue[VerifyJob | RegisterJob | TrainJob] = queue.Queue(maxsize=1)
        self._slow_out: queue.Queue[VerifyJob | RegisterJob | TrainJob | BaseException] = queue.Queue()
        self._slow_in_flight = 0
        self._last_plan_t = 0.0
        self._last_opt_t = 0.0
        self._stats_t = 0.0
        self._t_recv: dict[tuple[str, int], float] = {}  # receipt time of fragments not yet meshed
        self.fragment_to_world_mesh_ms = Samples()
        self.slow_busy_s = 0.0
        self.stage_s: dict[str, dict[str, float]] = {}  # main-thread time per stage (cloud_stats.json)
        self.trace: dict[tuple[str, int], list[float]] = {}  # per fragment, see _enqueue
        self.t_start = time.time()
        self.timeline: list[tuple[str, float, float]] = []  # (stage, start, seconds), wall clock

    # -- ingest (zenoh thread) ---------------------------------------------------------------
    def _reject(self, key: str, reason: str, edge_seq: tuple[str, int] | None) -> None:
        self.rejected += 1
        self.last_reject_reason = f"{key}: {reason}"
        self.log.warning("refused fragment on %s: %s", key, reason)
        if edge_seq is not None and self.session is not None:
            ack = Ack(edge_id=edge_seq[0], seq=edge_seq[1], status="rejected", reason=reason[:500])
            self.session.put(self.keys.ack(edge_seq[0]), encode(ack), congestion_control=BLOCK)

    def _on_fragment(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        t_recv = time.time()
        try:
            _site, edge_id, seq = parse_fragment_key(key)
        except ProtoError as e:
            self._reject(key, str(e), None)
            return
        self._ingest_fragment(sample, key, edge_id, seq, t_recv)

    def _on_relay_fragment(self, sample: zenoh.Sample) -> None:
        """A fragment a peer edge fused from frames another edge offloaded to it (``peer:``):
        taken in if its origin named that peer (``_relay_in``)."""
        key = str(sample.key_expr)
        t_recv = time.time()
        try:
            _site, peer_id, edge_id, seq = parse_relay_fragment_key(key)
        except ProtoError as e:
            self._reject(key, str(e), None)
            return
        data = sample.payload.to_bytes()
        self._relay_in(Held(peer_id, edge_id, seq, key, (data, t_recv), len(data)))

    # -- relays: only from the peer the origin names --------------------------------------------
    def _on_relay_grant(self, sample: zenoh.Sample) -> None:
        """An edge names the peer that may relay its stream (``RelayGrant``): the relayed samples
        held for it are taken in now, in the order they came."""
        key = str(sample.key_expr)
        try:
            grant = decode(self._unseal(key, sample.payload.to_bytes()), RelayGrant, limits=self.limits)
            if key != self.keys.relay_grant(grant.edge_id):
                raise ProtoError(f"it names {grant.edge_id}, whose grants come on its own key")
        except ProtoError as e:
            self.grants_refused += 1
            self.unauthenticated += isinstance(e, SealingError)
            self.log.warning("refused relay grant on %s: %s", key, e)
            return
        with self._relay_lock:
            old = self.relay_gate.grants.get(grant.edge_id)
            if old is None or (old.relay, old.session, old.seq_end) != (
                grant.relay,
                grant.session,
                grant.seq_end,
            ):
                end = "" if grant.seq_end is None else f" to {grant.seq_end - 1}"
                self.log.info(
                    "%s: relay %s (%s, session %d, fragments from %d%s)",
                    grant.edge_id,
                    grant.relay or "by no peer",
                    grant.kind,
                    grant.session,
                    grant.seq_start,
                    end,
                )
            later = self._relay_frames_on(self.relay_gate.grant(grant))
        self._relay_fragments_on(later)

    def _relay_in(self, h: Held) -> None:
        with self._relay_lock:
            ready, refused = self.relay_gate.offer(h)
            later = self._relay_frames_on(ready)
            if refused is not None:
                self._relay_refused([refused])
        self._relay_fragments_on(later)

    def _expire_relays(self) -> None:
        """Refuse the relayed samples whose grant did not come in time (a forger's, or a late
        one of a session its origin has ended); hand on those a grant allows by now."""
        with self._relay_lock:
            ready, refused = self.relay_gate.expire()
            later = self._relay_frames_on(ready)
            self._relay_refused(refused)
        self._relay_fragments_on(later)

    def _relay_refused(self, refused: list[Held]) -> None:
        for h in refused:  # no ack: a forged relay must not make the true peer drop a good one
            n = self.relay_gate.refused
            if n <= 10 or n % 100 == 0:
                self.log.warning("refused relay (%d so far): %s", n, self.relay_gate.last_refused)
            if h.seq is None:
                self.frames_rejected += 1

    def _relay_frames_on(self, ready: list[Held]) -> list[Held]:
        """Hand allowed forwarded frames on, under ``_relay_lock`` (a session's frames keep their
        order); the fragments among ``ready`` are returned, to be stored after the lock (their
        order does not matter, and a store write must not hold up the other relays)."""
        for h in ready:
            if h.seq is None:
                self._frames_in(h.key, h.item[0])
        return [h for h in ready if h.seq is not None]

    def _relay_fragments_on(self, ready: list[Held]) -> None:
        for h in ready:  # acked to the origin edge, whose stream it belongs to (the peer listens too)
            data, t_recv = h.item
            self._ingest_data(data, h.key, h.origin, h.seq, t_recv)

    def _unseal(self, key: str, data: bytes) -> bytes:
        """The plain payload of a sample on ``key``; raises ``SealingError`` for one that does not
        open, or that comes unsealed while sealing is on (or sealed while it is off)."""
        if self.seal_key is None:
            if is_sealed(data):
                raise SealingError("payload is sealed but this cloud has no sealing key (sealing.key_file)")
            return data
        t0 = time.perf_counter()
        try:
            return open_sealed(data, self.seal_key, key.encode())
        finally:
            self.open_s += time.perf_counter() - t0

    def _fast_thread(self) -> None:
        """Put the calling Zenoh callback thread at ``cloud.fast_path_nice`` (once per thread).

        Storing and acknowledging a fragment is the fast path's first step, run on Zenoh's
        callback threads; at the default nice they got a sliver of the process's share beside
        the main thread and the offload worker at -10 (four realtime edges on two cores: 0.7-1.0 s
        from receipt to stored at p95, for a 5-30 ms write).
        """
        tid = threading.get_native_id()
        if tid in self._fast_tids:
            return
        self._fast_tids.add(tid)
        _set_thread_nice(self.settings.cloud.fast_path_nice)

    def _ingest_fragment(self, sample: zenoh.Sample, key: str, edge_id: str, seq: int, t_recv: float) -> None:
        self._ingest_data(sample.payload.to_bytes(), key, edge_id, seq, t_recv)

    def _ingest_data(self, data: bytes, key: str, edge_id: str, seq: int, t_recv: float) -> None:
        self._fast_thread()
        with self.boost:
            self._ingest_fragment_inner(data, key, edge_id, seq, t_recv)

    def _ingest_fragment_inner(self, sealed: bytes, key: str, edge_id: str, seq: int, t_recv: float) -> None:
        try:
            data = self._unseal(key, sealed)
        except SealingError as e:
            # No "rejected" ack: a forged sample must not make the edge drop a good fragment.
            self.unauthenticated += 1
            self._reject(key, f"not authenticated: {e}", None)
            return
        try:
            frag = decode(data, Fragment, limits=self.limits)
        except ProtoError as e:
            self._reject(key, str(e), (edge_id, seq))
            return
        if frag.edge_id != edge_id or frag.seq != seq:
            self._reject(key, f"payload is {frag.edge_id}/{frag.seq} but the key says {edge_id}/{seq}", None)
            return
        mismatch = self._take_grid(frag)
        if mismatch:  # never fusable here: refused before it is stored (and acked "stored")
            self._reject(key, mismatch, (edge_id, seq))
            return
        try:
            new = self.store.put(edge_id, seq, data)  # the opened bytes: one format in the store
        except (sqlite3.Error, OSError) as e:  # not stored, so not acked: the edge re-sends it
            self.store_errors += 1
            self.log.error("fragment %s/%d not stored (%s): not acknowledged", edge_id, seq, e)
            return
        if new:
            self._note_stored(frag)
            self._enqueue(frag, t_recv)
        else:
            self.duplicates += 1
            self._check_duplicate(frag)
            if frag.final and self.store.put_end(edge_id, seq, frag.frames_total):
                # A restarted edge's replayed end, on a seq stored before without it.
                with self._lock:
                    self._ends.append((edge_id, seq, frag.frames_total))
                    self._stored_ends.setdefault(edge_id, seq)
        # The ack last: once the edge has it, the fragment (or its replayed end) is durable and
        # queued for fusion. A duplicate is never queued, so queueing after the ack would leave a
        # fragment stored but unfused until a restart whenever the ack's put failed.
        assert self.session is not None
        ack = Ack(edge_id=edge_id, seq=seq, status="stored" if new else "duplicate")
        try:
            self.session.put(self.keys.ack(edge_id), encode(ack), congestion_control=BLOCK)
        except zenoh.ZError as e:  # the edge re-sends it, and is acked as a duplicate
            self.log.warning("ack for %s/%d not sent: %s", edge_id, seq, e)

    def _add_busy(self, dt: float) -> None:
        """Main-thread busy time, under the lock as the other threads' (a bare += beside them
        could lose updates, and the energy figures with them)."""
        with self._lock:
            self.busy_s += dt

    def _check_duplicate(self, frag: Fragment) -> None:
        """A fragment on a stored ``(edge_id, seq)`` is a re-sent copy, or (its frames differ)
        another fragment under a seq already taken: an edge that started again from seq 0
        without the stream head (no cloud then), or a fall-back that renumbered fragments its
        offload target had also made. The first copy stays, so the frames only the new one
        holds are not in the map: counted and logged (``fragments_conflicting``), not hidden."""
        with self._lock:  # the stored copy's last frame, known without reading it back
            head = self._heads.get(frag.edge_id, {}).get(frag.seq)
        last = int(frag.frame_indices[-1])
        if head is None or head[0] == last:
            return
        self.conflicting += 1
        self.last_conflict = (
            f"{frag.edge_id}/{frag.seq}: stored frames up to {head[0]}, this copy up to {last}"
        )
        self.log.warning("fragment %s is not the stored one: the stored copy is kept", self.last_conflict)

    def _take_grid(self, frag: Fragment) -> str:
        """The world's one grid (voxel size, block resolution, truncation) is the first stored
        fragment's; "" if ``frag`` is on it (or sets it), else why it cannot be fused here."""
        grid = (float(frag.voxel_size_m), int(frag.block_resolution), float(frag.sdf_trunc_m))
        with self._lock:
            if self._grid is None:
                self._grid = grid
                return ""
            mine = self._grid
        if np.allclose(grid, mine):
            return ""
        return (
            f"its grid (voxel {grid[0]:g} m, blocks of {grid[1]}, truncation {grid[2]:g} m) is not this "
            f"cloud's (voxel {mine[0]:g} m, blocks of {mine[1]}, truncation {mine[2]:g} m, the first "
            "stored fragment's): set the same edge.params.fusion on every edge"
        )

    def _note_stored(self, frag: Fragment) -> None:
        if not len(frag.frame_indices):
            return
        head = (
            int(frag.frame_indices[-1]),
            frag.T_edge_frag @ frag.T_frag_cam[-1],
            bool(frag.final),
            float(frag.frame_timestamps_s[-1]),
        )
        with self._lock:
            self._heads.setdefault(frag.edge_id, {})[frag.seq] = head

    def stream_head(self, edge_id: str) -> StreamHead:
        """How far ``edge_id``'s stream is stored: the unbroken run of fragments from seq 0, and
        the newest fragment stored (past a hole in that run, where there is one)."""
        with self._lock:
            heads = dict(self._heads.get(edge_id, {}))
            end = self._stored_ends.get(edge_id)
        n = 0
        while n in heads:
            n += 1
        newest: dict[str, Any] = {}
        if heads:
            m = max(heads)
            newest = {
                "max_seq": m,
                "max_frame_index": heads[m][0],
                "T_edge_cam_max": heads[m][1],
                "max_timestamp_s": heads[m][3],
            }
        if n == 0:
            return StreamHead(edge_id=edge_id, next_seq=0, **newest)
        index, T, final, _ = heads[n - 1]
        return StreamHead(
            edge_id=edge_id,
            next_seq=n,
            last_frame_index=index,
            T_edge_cam_last=T,
            final=final or (end is not None and end < n),
            **newest,
        )

    def _on_stream_query(self, query: zenoh.Query) -> None:
        """An edge starting (again) asks how far its stream is stored. Answered by the offload
        worker, behind the frames queued before the question: a restarted edge's old session
        may still have frames here, and the fragments they close must be in the answer (else
        the edge would make them again, cut otherwise). Then that session is dropped."""
        try:
            edge_id = edge_id_from_key(str(query.key_expr))
        except ProtoError as e:
            # (A wildcard query such as the README's edgerecon/**/status/** also reaches this
            # queryable: not an edge asking, nothing to answer, nothing to warn about.)
            wild = any(c in str(query.key_expr) for c in "*$")
            (self.log.debug if wild else self.log.warning)(
                "refused stream query on %s: %s", query.key_expr, e
            )
            return
        try:
            self.frames_inbox.put(query, timeout=1.0)
        except queue.Full:  # the worker is far behind: what is stored now
            self._answer_stream_query(query, edge_id)

    def _answer_stream_query(self, query: zenoh.Query, edge_id: str) -> None:
        try:
            query.reply(self.keys.stream_head(edge_id), encode(self.stream_head(edge_id), limits=self.limits))
        finally:
            query.drop()  # the query's end goes out now, not when the object is collected

    def _enqueue(self, frag: Fragment, t_recv: float) -> None:
        """A stored fragment for the main thread: in memory if the inbox has room (and nothing
        waits before it), else as a key in the backlog, read back from the store later."""
        # Where a fragment's latency goes: received, stored (acked next), fused (start, end), meshed.
        self.trace[(frag.edge_id, frag.seq)] = [t_recv, time.time()]
        if len(self.trace) > TRACE_FRAGMENTS:
            with contextlib.suppress(StopIteration, KeyError, RuntimeError):
                del self.trace[next(iter(self.trace))]
        with self._lock:
            if not self._backlog:
                try:
                    self.inbox.put_nowait((frag, t_recv))
                    return
                except queue.Full:
                    pass
            self._backlog.append((frag.edge_id, frag.seq, t_recv))
            self.fragments_backlogged += 1
            self.backlog_peak = max(self.backlog_peak, len(self._backlog))

    def _fuse_all_received(self) -> None:
        """Main thread, at finalize: fuse every fragment received, the inbox's and the backlog's
        behind it (a backlogged one the store cannot give back is logged by ``_refill`` and
        dropped, so this ends once nothing more arrives)."""
        while True:
            self._refill()
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                if self.backlog():
                    time.sleep(min(max(0.0, self._refill_after - time.monotonic()), max(READ_RETRY_S)))
                    continue
                return
            self._fuse(*item)

    def _refill(self) -> None:
        """Main thread: move backlogged fragments from the store into the inbox while it has room.

        A read the store fails (a disk error) is tried again after each of ``READ_RETRY_S``,
        the fragment first in line meanwhile (nothing behind it is fused out of order); after
        the last try it is logged and left in the store, where the next restart reloads it."""
        while True:
            with self._lock:
                if not self._backlog or self.inbox.full() or time.monotonic() < self._refill_after:
                    return
                edge_id, seq, t_recv = self._backlog[0]
                try:
                    payload = self.store.get(edge_id, seq)
                except (sqlite3.Error, OSError) as e:
                    self.store_read_errors += 1
                    tries = self._read_tries.get((edge_id, seq), 0)
                    if tries < len(READ_RETRY_S):
                        self._read_tries[(edge_id, seq)] = tries + 1
                        self._refill_after = time.monotonic() + READ_RETRY_S[tries]
                        self.log.error(
                            "backlogged fragment %s/%d not read (%s): trying again in %.2g s",
                            edge_id,
                            seq,
                            e,
                            READ_RETRY_S[tries],
                        )
                        return
                    self._backlog.popleft()
                    del self._read_tries[(edge_id, seq)]
                    self.fragments_unread += 1
                    self.log.error(
                        "backlogged fragment %s/%d not read after %d tries (%s): not fused now; "
                        "it stays in the store, and a restart fuses it",
                        edge_id,
                        seq,
                        tries + 1,
                        e,
                    )
                    continue
                self._backlog.popleft()
                self._read_tries.pop((edge_id, seq), None)
                if payload is None:  # cannot happen: it was stored before it was queued
                    self.log.error("backlogged fragment %s/%d is not in the store", edge_id, seq)
                    continue
                try:
                    frag = decode(payload, Fragment, limits=self.limits)
                except ProtoError as e:
                    self.log.error("backlogged fragment %s/%d unreadable: %s", edge_id, seq, e)
                    continue
                self.inbox.put_nowait((frag, t_recv))  # under the lock: no ingest can fill it now

    def backlog(self) -> int:
        """Fragments stored and acknowledged but not yet fused (in memory or in the store)."""
        with self._lock:
            return self.inbox.qsize() + len(self._backlog)

    # -- offloaded frames ---------------------------------------------------------------------
    def _on_frames(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        relayed = _relay_frames_of(key)
        if relayed is not None:  # a peer forwards them (cloud-via:<peer>)
            data = sample.payload.to_bytes()
            self._relay_in(Held(relayed[0], relayed[1], None, key, (data, 0.0), len(data)))
            return
        self._frames_in(key, sample.payload.to_bytes())

    def _frames_in(self, key: str, sealed: bytes) -> None:
        self._fast_thread()
        try:
            data = self._unseal(key, sealed)
            msg = decode(data, (FramePacket, OffloadEnd), limits=self.limits)
        except ProtoError as e:
            self.frames_rejected += 1
            self.unauthenticated += isinstance(e, SealingError)
            self.log.warning("refused frame on %s: %s", key, e)
            return
        edge_id = msg.meta.edge_id if isinstance(msg, FramePacket) else msg.edge_id
        if key != self._frames_key_of(key, edge_id):
            self.frames_rejected += 1
            self.log.warning("refused frame on %s: it says it is from %s", key, edge_id)
            return
        if "/relay/" in key:
            self.frames_via_peer += isinstance(msg, FramePacket)
        self.frames_inbox.put(msg)  # blocks when full: back-pressure to the edge

    def _frames_key_of(self, key: str, edge_id: str) -> str | None:
        """Where ``edge_id``'s frames may arrive: its own ``edge/<id>/frames``, or, forwarded by a
        peer (``cloud-via:<peer>``), that peer's ``edge/<peer>/relay/<id>/frames``."""
        relayed = _relay_frames_of(key)
        try:
            return (
                self.keys.frames(edge_id) if relayed is None else self.keys.relay_frames(relayed[0], edge_id)
            )
        except BadKey:
            return None

    def _ingest_local(self, frag: Fragment) -> None:
        """A fragment made here from offloaded frames: stored, then fused by the main thread like
        a received one (the offload worker thread never touches the map)."""
        mismatch = self._take_grid(frag)
        if mismatch:  # (the offload worker fails the session: the origin re-makes its frames)
            raise ValueError(f"fragment {frag.edge_id}/{frag.seq} made here: {mismatch}")
        payload = encode(frag, limits=self.limits)
        if self.store.put(frag.edge_id, frag.seq, payload):
            self._note_stored(frag)
            self._enqueue(frag, time.time())

    def _held_next_seq(self, edge_id: str) -> int | None:
        """Resume after the fragments held for ``edge_id`` (an offload session unknown here)."""
        held = self.fusion.edges.get(edge_id)
        seqs = list(held.fragments) if held is not None else []  # (a copy: the main thread adds)
        return max(seqs) + 1 if seqs else None

    def _offload_loop(self) -> None:
        """The offload worker thread: tracks and fuses offloaded frames into fragments.

        Apart from the main thread, so that the map's registration, pose-graph optimisation and
        meshing never stall an edge's frames (and a session's close waits only for its frames).
        It runs at ``cloud.fast_path_nice`` like the fast path, where permitted: an offloading
        edge waits on it (its session's close, its frames' back-pressure).
        """
        _set_thread_nice(self.settings.cloud.fast_path_nice)
        while not self.stop.is_set():
            try:
                msg = self.frames_inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            if isinstance(msg, zenoh.Query):
                edge_id = edge_id_from_key(str(msg.key_expr))
                if self.workers.sessions.pop(edge_id, None) is not None:
                    self.log.info("%s started again: its open offload session dropped", edge_id)
                try:
                    self._answer_stream_query(msg, edge_id)
                except zenoh.ZError as e:
                    self.log.warning("stream head for %s not sent: %s", edge_id, e)
                continue
            t0 = time.perf_counter()
            try:
                done = self.workers.handle(msg)
            except Exception:  # one bad frame must not end the worker
                self.log.exception("offloaded frame failed")
                continue
            dt = time.perf_counter() - t0
            with self._lock:
                self.busy_s += dt
            if done is not None:
                assert self.session is not None
                try:
                    self.session.put(self.keys.ack(done.edge_id), encode(done), congestion_control=BLOCK)
                except zenoh.ZError as e:  # the edge sends its OffloadEnd again, and is answered then
                    self.log.warning("offload answer to %s not sent: %s", done.edge_id, e)

    def _telemetry(self) -> None:
        tel = Telemetry(
            node_id=self.node_id,
            role="cloud",
            profile=self.profile,
            unix_s=time.time(),
            cpu_load=min(64.0, cpu_load()),
            queue_depth=self.backlog() + self.frames_inbox.qsize(),
            frames_behind=0,
            exec_ms={
                # (a copy of the bounded deque, not an islice: the main thread appends meanwhile)
                "fragment": float(np.mean(list(self.fusion.fuse_ms)[-20:])) if self.fusion.fuse_ms else 0.0
            }
            | (
                {"frame": float(np.mean(self.workers.steady_packet_ms.last(30)))}
                if self.workers.steady_packet_ms
                else {}
            ),
            link_rate_bps=None,
            rtt_ms=None,
            battery_pct=None,
            bytes_sent=0,
            frames_done=0,
        )
        self.publish_telemetry(tel)

    def _on_mesh_query(self, query: zenoh.Query) -> None:
        with self._lock:
            blob = MeshBlob(seq=self.mesh_seq, unix_s=time.time(), ply=self.mesh_ply)
        query.reply(query.key_expr, encode(blob, limits=self.limits))

    def _on_finalize(self, query: zenoh.Query) -> None:
        with self._lock:
            self._finalize.append(query)

    # -- fusion (main thread) ----------------------------------------------------------------
    def _reload(self) -> list[tuple[str, int]]:
        """A restart, first part (before this node subscribes): what the store holds, read row
        by row. Each stored fragment's head (the stream-head answers), the world's grid and the
        stream ends are known once this returns; the fragments, in the order they were stored,
        are what :meth:`_reload_fuse` fuses (after subscribing: a restarted cloud answers and
        stores while it re-fuses). A row that cannot be read, or a fragment that cannot be
        decoded or is on another grid, is logged, counted (``fragments_store_corrupt``) and
        skipped; the others are reloaded (one whose fusion fails counts as ``not_fused``)."""
        try:
            keys = self.store.keys()
        except sqlite3.DatabaseError as e:  # not even the index: nothing to reload from
            self.store_corrupt += 1
            self.log.error("fragment store %s unreadable (%s): nothing reloaded", self.store.path, e)
            return []
        ordered, bad = self.store.arrival_order(keys)
        for edge_id, seq, why in bad:
            self._skip_stored(edge_id, seq, f"row unreadable: {why}")
        todo: list[tuple[str, int]] = []
        for edge_id, seq, _t in ordered:
            frag = self._read_stored(edge_id, seq)
            if frag is None:
                continue
            mismatch = self._take_grid(frag)
            if mismatch:
                self._skip_stored(edge_id, seq, mismatch)
                continue
            self._note_stored(frag)
            todo.append((edge_id, seq))
        try:
            self._reloaded_ends = list(self.store.iter_ends())  # marked once the fragments are in
        except sqlite3.DatabaseError as e:
            self.store_corrupt += 1
            self.log.error("stream ends in %s unreadable (%s)", self.store.path, e)
        for edge_id, final_seq, _frames_total in self._reloaded_ends:
            self._stored_ends.setdefault(edge_id, final_seq)
        if todo:
            self.log.info("fragment store %s holds %d fragments: re-fusing them", self.store.path, len(todo))
        return todo

    def _read_stored(self, edge_id: str, seq: int) -> Fragment | None:
        try:
            payload = self.store.get(edge_id, seq)
        except sqlite3.DatabaseError as e:
            self._skip_stored(edge_id, seq, f"row unreadable: {e}")
            return None
        if payload is None:
            return None
        try:
            return decode(payload, Fragment, limits=self.limits)
        except ProtoError as e:
            self._skip_stored(edge_id, seq, f"payload unreadable: {e}")
            return None

    def _skip_stored(self, edge_id: str, seq: int, why: str) -> None:
        self.store_corrupt += 1
        self.log.error("stored fragment %s/%d not reloaded: %s", edge_id, seq, why)

    def _reload_fuse(self, todo: list[tuple[str, int]]) -> None:
        """A restart, second part: fuse the reloaded fragments, one read at a time (memory as
        for new ones), then apply the stored stream ends. Fragments that arrive meanwhile are
        stored, acked and queued behind (the main loop fuses them next)."""
        for edge_id, seq in todo:
            if self.stop.is_set():
                return
            frag = self._read_stored(edge_id, seq)
            if frag is None:
                continue
            t0 = time.perf_counter()
            try:
                self.fusion.add_fragment(frag)
                self.reloaded += 1
            except ValueError as e:
                self._not_fused(frag, e)
            self._add_busy(time.perf_counter() - t0)
        for edge_id, final_seq, frames_total in self._reloaded_ends:
            self.fusion.mark_end(edge_id, final_seq, frames_total)
        if self.reloaded:
            # Their loop candidates are queued: the slow path verifies them behind new fragments.
            self.log.info("reloaded %d fragments from %s", self.reloaded, self.store.path)
            self._dirty = True

    def _apply_ends(self) -> None:
        """Main thread: the stream ends that came on duplicate final fragments (a restarted edge
        re-sent its stream; see ``FragmentStore.put_end``)."""
        with self._lock:
            ends, self._ends = self._ends, []
        for edge_id, final_seq, frames_total in ends:
            if self.fusion.mark_end(edge_id, final_seq, frames_total):
                self.log.info("%s's stream ends at fragment %d (a replayed end)", edge_id, final_seq)

    def _optimise(self, final: bool = False) -> None:
        """Optimise the pose graph if a loop closed; re-fuse what moved within the refuse budget,
        giving way as soon as a fragment waits (unless ``final``)."""
        t0 = time.perf_counter()
        try:
            optimised = self.fusion.optimise(
                refuse_budget_s=self.settings.cloud.refuse_budget_s,
                yield_to=None if final else self._fragment_waits,
            )
        except Exception:  # the map stays as it was; the service carries on
            self.log.exception("pose-graph optimisation failed")
            optimised = None
        if optimised is not None:
            self._dirty = True
            self._add_busy(time.perf_counter() - t0)
            self._stage("optimise", t0)

    def _fragment_waits(self) -> bool:
        return self.backlog() > 0

    # -- slow path ---------------------------------------------------------------------------
    def _slow_loop(self) -> None:
        """Worker thread: learns the place vocabulary, verifies loop candidates and registers maps
        (no map mutation here).

        Runs at a lower priority (this thread at nice ``cloud.slow_path_nice``; Open3D's pool
        threads keep theirs), so on a CPU shared with edges the fast path gets the cores first
        and the slow path takes what is left, falling behind (and shedding) rather than delaying
        the mesh.
        """
        _set_thread_nice(self.settings.cloud.slow_path_nice)
        while not self.stop.is_set():
            try:
                job = self._slow_in.get(timeout=0.2)
            except queue.Empty:
                continue
            t0 = time.perf_counter()
            # A join candidate is cheap and brings a whole edge into the world, and no candidate
            # is found before the vocabulary is learnt: default priority for both.
            urgent = isinstance(job, TrainJob) or (isinstance(job, VerifyJob) and job.kind == "join")
            nice = 0 if urgent else self.settings.cloud.slow_path_nice
            _set_thread_nice(nice)
            try:
                if isinstance(job, RegisterJob):
                    self.fusion.compute_register(job)
                elif isinstance(job, TrainJob):
                    self.fusion.compute_train(job)
                else:
                    self.fusion.compute_job(job)
                self._slow_out.put(job)
            except BaseException as e:  # reported to the main thread, which logs it
                self._slow_out.put(e)
            dt = time.perf_counter() - t0
            with self._lock:
                self.busy_s += dt
                self.slow_busy_s += dt

    def _collect_slow(self) -> bool:
        """Apply the slow path's finished results (main thread); True if any."""
        got = False
        while True:
            try:
                item = self._slow_out.get_nowait()
            except queue.Empty:
                return got
            got = True
            self._slow_in_flight -= 1
            t0 = time.perf_counter()
            if isinstance(item, BaseException):
                self.log.error("slow-path job failed: %r", item, exc_info=item)
            elif isinstance(item, RegisterJob):
                if any(ev.success for ev in self.fusion.apply_register(item)):
                    self._dirty = True
            elif isinstance(item, TrainJob):
                self.fusion.apply_train(item)
            else:
                joined_before = sum(e.joined for e in self.fusion.edges.values())
                self.fusion.apply_job(item)
                if sum(e.joined for e in self.fusion.edges.values()) > joined_before:
                    self._dirty = True
            self._add_busy(time.perf_counter() - t0)
            self._stage(
                "apply_" + {RegisterJob: "register", TrainJob: "train"}.get(type(item), "verdict"), t0
            )

    def _feed_slow(self) -> None:
        """Hand the worker its next job if it is idle: the place vocabulary's training, a join
        candidate, a due map registration, else the oldest queued loop candidate (after shedding
        those beyond what the slow path can catch up)."""
        if self._slow_in_flight:
            return
        cs = self.settings.cloud
        self.fusion.shed_jobs(cs.shed_all_depth * max(1, cs.params.loop_candidates))
        # The place vocabulary first (no candidate is found without it), then join candidates
        # (cheap, and they bring a whole edge into the world), then a due map-to-map
        # registration (seconds), then loop candidates.
        job: VerifyJob | RegisterJob | TrainJob | None = self.fusion.plan_train()
        if job is None:
            job = self.fusion.pop_job("join")
        now = time.time()
        if job is None and now - self._last_plan_t >= cs.mesh_interval_s:
            self._last_plan_t = now
            t0 = time.perf_counter()
            job = self.fusion.plan_joins()
            if job is not None:
                self._stage("plan_joins", t0)
        if job is None:
            job = self.fusion.pop_job()
        if job is not None:
            self._slow_in_flight += 1
            self._slow_in.put(job)

    def _drain_slow(self) -> None:
        """Finish the slow path here (finalize): wait for the job in flight, verify every queued
        candidate, and register unjoined edges until nothing changes."""
        while self._slow_in_flight:
            if not self._collect_slow():
                if self.stop.is_set():  # the worker has exited: the job it had not taken is lost
                    self.log.warning("stopping: %d slow-path job(s) not finished", self._slow_in_flight)
                    break
                time.sleep(0.01)
        while True:
            t0 = time.perf_counter()
            n = self.fusion.drain_jobs()
            joined = any(ev.success for ev in self.fusion.try_join())
            self._add_busy(time.perf_counter() - t0)
            if joined:
                self._dirty = True
            if not joined and not n and not self.fusion.verify_backlog:
                return

    def _fuse(self, frag: Fragment, t_recv: float) -> None:
        t0 = time.perf_counter()
        tr = self.trace.setdefault((frag.edge_id, frag.seq), [t_recv, t_recv])
        tr.append(time.time())
        with self.boost:
            self._fuse_inner(frag, t_recv)
        tr.append(time.time())
        self._stage("fuse", t0)

    def _fuse_inner(self, frag: Fragment, t_recv: float) -> None:
        t0 = time.perf_counter()
        try:
            if self.fusion.add_fragment(frag):
                self._pending_since.append(t_recv)
                self._t_recv[(frag.edge_id, frag.seq)] = t_recv
                self._dirty = True
        except ValueError as e:
            self._not_fused(frag, e)
        self._add_busy(time.perf_counter() - t0)

    def _not_fused(self, frag: Fragment, e: Exception) -> None:
        self.not_fused += 1
        self.last_not_fused_reason = f"{frag.edge_id}/{frag.seq}: {e}"[:500]
        self.log.error("fragment %s/%d not fused: %s", frag.edge_id, frag.seq, e)

    def _build_mesh(self) -> None:
        with self.boost:
            self._build_mesh_inner()

    def _build_mesh_inner(self) -> None:
        t0 = time.perf_counter()
        arrays = self.fusion.mesh_arrays()
        rf = self.settings.cloud.refine
        if rf.enabled and len(arrays.triangles) and self.fusion.world is not None:
            from cloud_node.refine import refine_mesh

            points = self.fusion.world.extract_point_cloud(self.settings.cloud.params.mesh_weight_threshold)
            res = refine_mesh(to_legacy(arrays), points, rf.lam, rf.d_min_m, rf.iterations, rf.method)
            self.refine_history = res.history
            arrays = from_legacy(res.mesh)
        # PLY bytes packed from the arrays (cloud_node.ply: a quarter of the time of writing an
        # Open3D mesh to a file and reading it back), written whole, then renamed into place.
        ply = encode_ply(arrays)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.out_dir / ".mesh.tmp.ply"
        tmp.write_bytes(ply)
        os.replace(tmp, self.out_dir / "mesh.ply")
        ts, poses, ids = self.fusion.trajectory()
        write_tum_trajectory(self.out_dir / "trajectory.txt", ts, poses)
        # Which edge each trajectory row came from (same order), for reports and viewers.
        tmp = self.out_dir / ".trajectory_edges.txt.tmp"
        tmp.write_text("".join(f"{e}\n" for e in ids))
        os.replace(tmp, self.out_dir / "trajectory_edges.txt")
        now = time.time()
        n_new = len(self._pending_since)
        worst_ms = max(((now - t) * 1e3 for t in self._pending_since), default=0.0)
        for t in self._pending_since:
            self.fragment_to_mesh_ms.append((now - t) * 1e3)
        self._pending_since.clear()
        for tr in list(self.trace.values()):  # (a copy: the ingest thread adds to it)
            if len(tr) == 4:
                tr.append(now)
        for key in self.fusion.take_newly_fused():  # now in the world mesh (reloaded ones: no time)
            t = self._t_recv.pop(key, None)
            if t is not None:
                self.fragment_to_world_mesh_ms.append((now - t) * 1e3)
        nv, nt = len(arrays.vertices), len(arrays.triangles)
        bmin = arrays.vertices.min(axis=0) if nv else np.zeros(3)
        bmax = arrays.vertices.max(axis=0) if nv else np.zeros(3)
        with self._lock:
            self.mesh_seq += 1
            self.mesh_ply = ply
            joined = [e for e, m in self.fusion.edges.items() if m.joined]
            upd = MeshUpdate(
                seq=self.mesh_seq,
                unix_s=now,
                vertices=nv,
                triangles=nt,
                fragments_fused=self.fusion.fragments_fused_world,
                edges_joined=joined,
                bounds_min_m=tuple(float(x) for x in bmin),
                bounds_max_m=tuple(float(x) for x in bmax),
                ply_bytes=len(ply),
            )
            self.mesh_info = upd.model_dump() | {"build_ms": (time.perf_counter() - t0) * 1e3}
        assert self.session is not None
        self.session.put(self.keys.mesh(), encode(upd))
        self._dirty = False
        self._last_mesh_t = time.time()
        self._add_busy(time.perf_counter() - t0)
        self._stage("mesh", t0)
        self.log.info(
            "mesh %d: %d vertices, %d triangles, edges joined %s; %d new fragments (oldest %.0f ms), "
            "built in %.0f ms",
            self.mesh_seq,
            nv,
            nt,
            joined,
            n_new,
            worst_ms,
            (time.perf_counter() - t0) * 1e3,
        )

    def _write_stats(self) -> None:
        """All of this node's figures (more than report.json copies) to output_dir/cloud_stats.json."""

        st = self.stats()
        st["main_thread_stages"] = {k: dict(v) for k, v in self.stage_s.items()}
        # Per fragment, ms after receipt: stored and acked, fuse start, fuse end, in a mesh.
        st["fragment_trace_ms"] = {
            f"{e}/{q}": [round((x - tr[0]) * 1e3) for x in tr[1:]] for (e, q), tr in list(self.trace.items())
        }
        # When each fragment came and what the main thread did when, seconds since this node
        # started: which stages a fragment waited behind.
        st["fragment_received_s"] = {
            f"{e}/{q}": round(tr[0] - self.t_start, 3) for (e, q), tr in list(self.trace.items())
        }
        st["main_thread_timeline_s"] = [
            [name, round(t - self.t_start, 3), round(dt, 3)] for name, t, dt in self.timeline
        ]
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "cloud_stats.json").write_text(json.dumps(st, indent=1, default=str) + "\n")

    def _stage(self, name: str, t0: float) -> None:
        """Account main-thread time since ``t0`` to stage ``name`` (total, count, max seconds)."""
        dt = time.perf_counter() - t0
        st = self.stage_s.setdefault(name, {"total_s": 0.0, "count": 0, "max_s": 0.0})
        st["total_s"] += dt
        st["count"] += 1
        st["max_s"] = max(st["max_s"], dt)
        if len(self.timeline) < TIMELINE_STAGES:
            self.timeline.append((name, time.time() - dt, dt))

    def main_loop(self) -> None:
        assert self.session is not None
        s = self.session
        reloaded = self._reload()
        ents = [
            s.declare_subscriber(self.keys.fragments_all(), self._on_fragment),
            s.declare_subscriber(self.keys.relay_fragments_all(), self._on_relay_fragment),
            s.declare_subscriber(self.keys.frames_all(), self._on_frames),
            s.declare_subscriber(self.keys.relay_frames_all(), self._on_frames),
            s.declare_subscriber(self.keys.relay_grants_all(), self._on_relay_grant),
            s.declare_queryable(self.keys.mesh(), self._on_mesh_query),
            s.declare_queryable(self.keys.control(self.node_id, "finalize"), self._on_finalize),
            s.declare_queryable(self.keys.stream_heads_all(), self._on_stream_query),
        ]
        # The world's grid, made before the first fragment is fused and roomy
        # (cloud.grid_initial_blocks), in the voxels this deployment's edges are configured with
        # (a fragment with other voxels gets a grid made for it); the next new edge's grid is
        # made while no fragment waits. After subscribing: a fragment that comes meanwhile is
        # stored and acked as ever.
        fz = self.settings.edge.params.fusion
        with self._lock:  # the stored fragments' grid, where there are any
            grid = self._grid or (fz.voxel_size_m, fz.block_resolution, fz.sdf_trunc_m)
        self.fusion.prepare_grid(grid, self.settings.cloud.grid_initial_blocks)
        interval = self.settings.cloud.mesh_interval_s
        self.every(self.settings.telemetry_interval_s, self._telemetry)
        self.every(1.0, self._expire_relays)
        worker = threading.Thread(target=self._offload_loop, daemon=True, name="cloud-offload")
        worker.start()
        slow = threading.Thread(target=self._slow_loop, daemon=True, name="cloud-slow-path")
        slow.start()
        # The fast path (this thread) before the other work on a shared host, where permitted
        # (root or CAP_SYS_NICE; else the default priority). Set after the threads started, so
        # they do not inherit it.
        _set_thread_nice(self.settings.cloud.fast_path_nice)
        self._reload_fuse(reloaded)
        cs = self.settings.cloud
        while not self.stop.is_set():
            self._refill()
            fused = False
            self._apply_ends()
            # Fast path: fuse what waits. The inbox wait is short while slow work is pending,
            # so results are applied and the worker fed promptly.
            busy = self._slow_in_flight or self.fusion.verify_backlog or self.fusion.join_backlog
            idle_wait_s = 0.02 if busy else 0.2
            try:
                frag, t_recv = self.inbox.get(timeout=idle_wait_s)
                # Load shedding: with fragments or candidates queued, each new fragment brings
                # fewer candidates, so the slow path catches up instead of falling further behind.
                depth = self.backlog() + self.fusion.verify_backlog // max(1, cs.params.loop_candidates)
                if depth > cs.shed_all_depth:
                    self.fusion.loop_candidates_now = 0
                elif depth > cs.shed_inbox_depth:
                    self.fusion.loop_candidates_now = cs.shed_loop_candidates
                else:
                    self.fusion.loop_candidates_now = cs.params.loop_candidates
                self._fuse(frag, t_recv)
                fused = True
            except queue.Empty:
                pass
            if not fused and self.fusion.join_backlog and not self._fragment_waits():
                # A newly joined edge's fragments, one a turn, behind new fragments.
                t0 = time.perf_counter()
                with self.boost:
                    fused = self.fusion.fuse_joined_pending(1) > 0
                self._dirty |= fused
                self._add_busy(time.perf_counter() - t0)
                self._stage("fuse_joined", t0)
            self._collect_slow()
            waiting = self.backlog() > 0
            # Mesh once the waiting fragments are in (or when it is due during a sustained
            # stream), before any slow work of this turn.
            due = time.time() - self._last_mesh_t >= interval
            if self._dirty and due and (not waiting or fused):
                self._build_mesh()
                waiting = self.backlog() > 0
            if not waiting:  # the next new map's grid, made while no fragment waits
                t0 = time.perf_counter()
                if self.fusion.prepare_grid():
                    self._stage("prepare_grid", t0)
                    waiting = self.backlog() > 0
            if not waiting:
                # Slow path, main-thread part: optimisation (at most once per mesh interval: loops
                # verified meanwhile are optimised together) and re-fusion, giving way to fragments.
                if time.time() - self._last_opt_t >= interval:
                    self._optimise()
                    self._last_opt_t = time.time()
                if self.fusion.refuse_backlog and not self._fragment_waits():
                    t0 = time.perf_counter()
                    if self.fusion.refuse_pending(cs.refuse_budget_s, self._fragment_waits):
                        self._dirty = True
                    self._add_busy(time.perf_counter() - t0)
                    self._stage("refuse", t0)
            self._feed_slow()
            with self._lock:
                fin, self._finalize = self._finalize, []
            if fin or time.time() - self._stats_t >= 0.25:  # (the loop turns fast; stats walk every loop)
                self._fusion_stats = self.fusion.stats() | {"all_complete": self.fusion.all_complete()}
                self._stats_t = time.time()
            if fin:
                self._fuse_all_received()
                # A fragment still waiting for one it references: fused with what it carries.
                if self.fusion.resolve_held(force=True):
                    self._dirty = True
                if self._dirty:  # the fast path's mesh first: the last fragments wait for no slow work
                    self._build_mesh()
                self._drain_slow()
                self._optimise(final=True)
                self.fusion.refuse_pending(None)  # the final model has every fragment where it belongs
                self._build_mesh()
                self._fusion_stats = self.fusion.stats() | {"all_complete": self.fusion.all_complete()}
                self._write_stats()
                for q in fin:
                    q.reply(q.key_expr, encode(self.status()))
                    q.drop()
        for e in ents:
            e.undeclare()
        self.store.close()

    def stats(self) -> dict[str, Any]:
        f = self._fusion_stats
        lat = np.asarray(self.fragment_to_mesh_ms.values()) if self.fragment_to_mesh_ms else None
        wlat = np.asarray(self.fragment_to_world_mesh_ms.values()) if self.fragment_to_world_mesh_ms else None
        wall_s = time.time() - self.started_unix_s
        d = self.device
        busy = min(self.busy_s, wall_s)
        return f | {
            "fragments_stored": self.store.count(),
            "fragments_rejected": self.rejected,
            "payloads_unauthenticated": self.unauthenticated,
            "sealing": self.seal_key is not None,
            "open_ms_total": self.open_s * 1e3,
            "fragments_duplicate": self.duplicates,
            "fragments_conflicting": self.conflicting,
            "last_conflict": self.last_conflict,
            "fragments_store_errors": self.store_errors,
            "fragments_store_read_errors": self.store_read_errors,
            "fragments_unread": self.fragments_unread,
            "fragments_reloaded": self.reloaded,
            "fragments_store_corrupt": self.store_corrupt,
            "fragments_not_fused": self.not_fused,
            "last_not_fused_reason": self.last_not_fused_reason,
            "frames_offloaded_received": self.workers.frames_received,
            "frames_offloaded_rejected": self.frames_rejected + self.workers.frames_rejected,
            "frames_offloaded_stale": self.workers.stale_packets,
            "offload_fragments_failed": self.workers.fragments_failed,
            "frames_offloaded_via_peer": self.frames_via_peer,
            # Relayed fragments and frames not from the peer their origin named (see relay_gate).
            "relays_refused": self.relay_gate.refused,
            "last_relay_refused": self.relay_gate.last_refused,
            "relays_held": len(self.relay_gate.held),
            "relay_grants_refused": self.grants_refused,
            "offload_frame_ms_p50": float(np.median(self.workers.frame_ms.values()))
            if self.workers.frame_ms
            else None,
            "offload_sessions_open": len(self.workers.sessions),
            "offload_busy_s": self.workers.busy_s,  # thread CPU seconds (energy)
            "offload_wall_busy_s": self.workers.wall_busy_s,
            # Whether the fast path raises its session's weight while busy (services.priority).
            "session_boost": {
                "active": self.boost.active,
                "nice": self.boost.nice,
                "changes": self.boost.writes,
                "reason": self.boost.reason,
            },
            "last_reject_reason": self.last_reject_reason,
            "inbox": self.inbox.qsize(),
            "backlog": self.backlog(),
            "backlog_peak": self.backlog_peak,
            "fragments_backlogged": self.fragments_backlogged,
            "mesh": self.mesh_info,
            "output_dir": str(self.out_dir),
            "busy_s": busy,
            "refine_history": self.refine_history,
            "energy_j": d.p_idle_w * (wall_s - busy) + d.p_active_w * busy,
            "energy_source": "modelled",
            "profile": self.profile,
            "fragment_to_mesh_ms_p50": float(np.percentile(lat, 50)) if lat is not None else None,
            "fragment_to_mesh_ms_p95": float(np.percentile(lat, 95)) if lat is not None else None,
            # Receipt to the first mesh with the fragment in the world model (an unjoined edge's
            # fragments count from receipt to the mesh after their edge joined).
            "fragment_to_world_mesh_ms_p50": float(np.percentile(wlat, 50)) if wlat is not None else None,
            "fragment_to_world_mesh_ms_p95": float(np.percentile(wlat, 95)) if wlat is not None else None,
            "slow_path_busy_s": self.slow_busy_s,
            "slow_path_in_flight": self._slow_in_flight,
        }
