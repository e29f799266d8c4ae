"""The cloud fusion service: stores, acknowledges and fuses fragments; builds and serves the mesh.

Order of work for every fragment: decode (refused with a logged reason if bad), store durably
(SQLite, synced), acknowledge, then fuse. A restart reloads the store, so nothing acknowledged
is lost and a re-sent duplicate is acknowledged again but fused once.
"""

from __future__ import annotations

import collections
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import zenoh

from cloud_node.fusion import CloudFusion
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
    Telemetry,
    decode,
    encode,
)
from proto.keys import parse_fragment_key, parse_relay_fragment_key
from proto.sealing import SealingError, is_sealed, load_key, open_sealed
from scheduler.profiles import load_profile
from services.config import Settings
from services.offload_worker import OffloadWorkers
from services.runtime import BLOCK, Node, cpu_load


class CloudNode(Node):
    role = "cloud"

    def __init__(self, settings: Settings) -> None:
        cs = settings.cloud
        super().__init__(settings, cs.id, cs.profile)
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
        self.last_reject_reason = ""
        self.reloaded = 0
        self.mesh_seq = 0
        self.mesh_ply = b""
        self.mesh_info: dict[str, Any] = {}
        self._dirty = False
        self._last_mesh_t = 0.0
        self._pending_since: list[float] = []  # receive times of fragments not yet in a mesh
        self.fragment_to_mesh_ms: list[float] = []
        self._finalize: list[zenoh.Query] = []
        self.device = load_profile(cs.profile)
        # Frames offloaded by edges: tracked and fused here with the edge's own pipeline code.
        self.frames_inbox: queue.Queue[FramePacket | OffloadEnd] = queue.Queue(maxsize=256)
        self.workers = OffloadWorkers(
            settings.edge.params, self._ingest_local, self.log, resume_seq=self._held_next_seq
        )
        self.frames_rejected = 0
        self.offload_msg_ms: list[float] = []  # wall time per offloaded message in the worker
        self.refine_history: list[dict] = []
        self.busy_s = 0.0  # time spent fusing, registering and meshing (for the energy model)
        self._lock = threading.Lock()
        # The fusion state is mutated by the main thread only; status queries read this snapshot.
        self._fusion_stats: dict[str, Any] = self.fusion.stats()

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
        """A fragment a peer edge fused from frames another edge offloaded to it (``peer:``)."""
        key = str(sample.key_expr)
        t_recv = time.time()
        try:
            _site, _peer_id, edge_id, seq = parse_relay_fragment_key(key)
        except ProtoError as e:
            self._reject(key, str(e), None)
            return
        # Acked to the origin edge, whose stream it belongs to (the peer listens there too).
        self._ingest_fragment(sample, key, edge_id, seq, t_recv)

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

    def _ingest_fragment(self, sample: zenoh.Sample, key: str, edge_id: str, seq: int, t_recv: float) -> None:
        try:
            data = self._unseal(key, sample.payload.to_bytes())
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
        new = self.store.put(edge_id, seq, data)  # the opened bytes: one format in the store
        assert self.session is not None
        ack = Ack(edge_id=edge_id, seq=seq, status="stored" if new else "duplicate")
        self.session.put(self.keys.ack(edge_id), encode(ack), congestion_control=BLOCK)
        if new:
            self._enqueue(frag, t_recv)
        else:
            self.duplicates += 1

    def _enqueue(self, frag: Fragment, t_recv: float) -> None:
        """A stored fragment for the main thread: in memory if the inbox has room (and nothing
        waits before it), else as a key in the backlog, read back from the store later."""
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

    def _refill(self) -> None:
        """Main thread: move backlogged fragments from the store into the inbox while it has room."""
        while True:
            with self._lock:
                if not self._backlog or self.inbox.full():
                    return
                edge_id, seq, t_recv = self._backlog.popleft()
                payload = self.store.get(edge_id, seq)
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
        try:
            data = self._unseal(key, sample.payload.to_bytes())
            msg = decode(data, (FramePacket, OffloadEnd), limits=self.limits)
        except ProtoError as e:
            self.frames_rejected += 1
            self.unauthenticated += isinstance(e, SealingError)
            self.log.warning("refused frame on %s: %s", key, e)
            return
        edge_id = msg.meta.edge_id if isinstance(msg, FramePacket) else msg.edge_id
        if f"/edge/{edge_id}/frames" not in key:
            self.frames_rejected += 1
            self.log.warning("refused frame on %s: it says it is from %s", key, edge_id)
            return
        self.frames_inbox.put(msg)  # blocks when full: back-pressure to the edge

    def _ingest_local(self, frag: Fragment) -> None:
        """A fragment made here from offloaded frames: stored, then fused by the main thread like
        a received one (the offload worker thread never touches the map)."""
        payload = encode(frag, limits=self.limits)
        if self.store.put(frag.edge_id, frag.seq, payload):
            self._enqueue(frag, time.time())

    def _held_next_seq(self, edge_id: str) -> int | None:
        """Resume after the fragments held for ``edge_id`` (an offload session unknown here)."""
        held = self.fusion.edges.get(edge_id)
        return max(held.fragments) + 1 if held is not None and held.fragments else None

    def _offload_loop(self) -> None:
        """The offload worker thread: tracks and fuses offloaded frames into fragments.

        Apart from the main thread, so that the map's registration, pose-graph optimisation and
        meshing never stall an edge's frames (and a session's close waits only for its frames).
        """
        while not self.stop.is_set():
            try:
                msg = self.frames_inbox.get(timeout=0.2)
            except queue.Empty:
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
                self.offload_msg_ms.append(dt * 1e3)
            if done is not None:
                assert self.session is not None
                self.session.put(self.keys.ack(done.edge_id), encode(done), congestion_control=BLOCK)

    def _telemetry(self) -> None:
        tel = Telemetry(
            node_id=self.node_id,
            role="cloud",
            profile=self.profile,
            unix_s=time.time(),
            cpu_load=min(64.0, cpu_load()),
            queue_depth=self.backlog() + self.frames_inbox.qsize(),
            frames_behind=0,
            exec_ms={"fragment": float(np.mean(self.fusion.fuse_ms[-20:])) if self.fusion.fuse_ms else 0.0}
            | ({"frame": float(np.mean(self.offload_msg_ms[-30:]))} if self.offload_msg_ms else {}),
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
    def _reload(self) -> None:
        for edge_id, seq, payload in self.store.iter_all():
            try:
                frag = decode(payload, Fragment, limits=self.limits)
                self.fusion.add_fragment(frag)
                self.reloaded += 1
            except (ProtoError, ValueError) as e:
                self.log.error("stored fragment %s/%d unreadable: %s", edge_id, seq, e)
        if self.reloaded:
            self.log.info("reloaded %d fragments from %s", self.reloaded, self.store.path)
            self._join()
            self._dirty = True

    def _join(self) -> None:
        t0 = time.perf_counter()
        joined = self.fusion.try_join()
        try:
            optimised = self.fusion.optimise(refuse_budget_s=self.settings.cloud.refuse_budget_s)
        except Exception:  # the map stays as it was; the service carries on
            self.log.exception("pose-graph optimisation failed")
            optimised = None
        if optimised is not None:
            self._dirty = True
        if joined or optimised is not None:
            self.busy_s += time.perf_counter() - t0

    def _fuse(self, frag: Fragment, t_recv: float) -> None:
        t0 = time.perf_counter()
        try:
            if self.fusion.add_fragment(frag):
                self._pending_since.append(t_recv)
                self._dirty = True
        except ValueError as e:
            self.log.error("fragment %s/%d not fused: %s", frag.edge_id, frag.seq, e)
        self.busy_s += time.perf_counter() - t0

    def _build_mesh(self) -> None:
        t0 = time.perf_counter()
        mesh = self.fusion.mesh()
        rf = self.settings.cloud.refine
        if rf.enabled and len(mesh.triangles) and self.fusion.world is not None:
            from cloud_node.refine import refine_mesh

            points = self.fusion.world.extract_point_cloud(self.settings.cloud.params.mesh_weight_threshold)
            res = refine_mesh(mesh, points, rf.lam, rf.d_min_m, rf.iterations, rf.method)
            mesh = res.mesh
            self.refine_history = res.history
        self.out_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.out_dir / ".mesh.tmp.ply"
        o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False)
        ply = tmp.read_bytes()
        os.replace(tmp, self.out_dir / "mesh.ply")
        ts, poses, ids = self.fusion.trajectory()
        write_tum_trajectory(self.out_dir / "trajectory.txt", ts, poses)
        # Which edge each trajectory row came from (same order), for reports and viewers.
        (self.out_dir / "trajectory_edges.txt").write_text("".join(f"{e}\n" for e in ids))
        now = time.time()
        self.fragment_to_mesh_ms.extend((now - t) * 1e3 for t in self._pending_since)
        self._pending_since.clear()
        nv, nt = len(mesh.vertices), len(mesh.triangles)
        bmin = mesh.get_min_bound() if nv else np.zeros(3)
        bmax = mesh.get_max_bound() if nv else np.zeros(3)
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
        self.busy_s += time.perf_counter() - t0
        self.log.info("mesh %d: %d vertices, %d triangles, edges joined %s", self.mesh_seq, nv, nt, joined)

    def main_loop(self) -> None:
        assert self.session is not None
        s = self.session
        self._reload()
        ents = [
            s.declare_subscriber(self.keys.fragments_all(), self._on_fragment),
            s.declare_subscriber(self.keys.relay_fragments_all(), self._on_relay_fragment),
            s.declare_subscriber(self.keys.frames_all(), self._on_frames),
            s.declare_queryable(self.keys.mesh(), self._on_mesh_query),
            s.declare_queryable(self.keys.control(self.node_id, "finalize"), self._on_finalize),
        ]
        interval = self.settings.cloud.mesh_interval_s
        self.every(self.settings.telemetry_interval_s, self._telemetry)
        worker = threading.Thread(target=self._offload_loop, daemon=True, name="cloud-offload")
        worker.start()
        cs = self.settings.cloud
        last_join_t = time.time()
        while not self.stop.is_set():
            self._refill()
            try:
                frag, t_recv = self.inbox.get(timeout=0.2)
                # Load shedding: under a backlog verify fewer loop candidates per fragment, so
                # the cloud keeps up with the edges instead of falling further behind.
                backlog = self.backlog()
                if backlog > cs.shed_all_depth:
                    self.fusion.loop_candidates_now = 0
                elif backlog > cs.shed_inbox_depth:
                    self.fusion.loop_candidates_now = cs.shed_loop_candidates
                else:
                    self.fusion.loop_candidates_now = cs.params.loop_candidates
                self._fuse(frag, t_recv)
                continue_draining = self.backlog() > 0
            except queue.Empty:
                continue_draining = False
            # Register, optimise and mesh when the inbox runs empty, or when they are due while
            # a backlog lasts (a mesh only when idle never came under sustained load).
            due = time.time() - last_join_t >= interval
            if not continue_draining or due:
                self._join()
                last_join_t = time.time()
                if not continue_draining and self.fusion.refuse_backlog:
                    t0 = time.perf_counter()
                    if self.fusion.refuse_pending(cs.refuse_budget_s):
                        self._dirty = True
                    self.busy_s += time.perf_counter() - t0
                if self._dirty and time.time() - self._last_mesh_t >= interval:
                    self._build_mesh()
            with self._lock:
                fin, self._finalize = self._finalize, []
            self._fusion_stats = self.fusion.stats() | {"all_complete": self.fusion.all_complete()}
            if fin:
                while self.backlog():
                    self._refill()
                    self._fuse(*self.inbox.get())
                self._join()
                self.fusion.refuse_pending(None)  # the final model has every fragment where it belongs
                self._build_mesh()
                self._fusion_stats = self.fusion.stats() | {"all_complete": self.fusion.all_complete()}
                for q in fin:
                    q.reply(q.key_expr, encode(self.status()))
                    q.drop()
        for e in ents:
            e.undeclare()
        self.store.close()

    def stats(self) -> dict[str, Any]:
        f = self._fusion_stats
        lat = np.asarray(self.fragment_to_mesh_ms) if self.fragment_to_mesh_ms else None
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
            "fragments_reloaded": self.reloaded,
            "frames_offloaded_received": self.workers.frames_received,
            "frames_offloaded_rejected": self.frames_rejected + self.workers.frames_rejected,
            "offload_frame_ms_p50": float(np.median(self.workers.frame_ms))
            if self.workers.frame_ms
            else None,
            "offload_sessions_open": len(self.workers.sessions),
            "offload_busy_s": self.workers.busy_s,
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
        }
