"""The cloud's fusion core: fragments from many edges into one world model.

Pure (no Zenoh): the cloud service feeds it decoded fragments and asks it for meshes.

Each edge starts in its own frame with no prior. The first edge to deliver a fragment (or the
configured anchor) defines the world frame. Every other edge keeps a map of its own (fused in its
own frame) until global registration (FPFH + RANSAC + ICP) places that map against the world
map; then ``T_world_edge`` is known, the edge's fragments are fused into the world model and its
later fragments go straight there. An edge also joins through a single verified loop closure
between one of its fragments and a world fragment (place recognition across the joined/unjoined
divide), which works where the two maps overlap too little for map-to-map registration. Poses
chain as ``T_world_cam = T_world_edge · T_edge_frag · T_frag_cam``.
"""

from __future__ import annotations

import collections
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

from cloud_node.global_model import GlobalTSDF
from cloud_node.loop_closure import (
    FragmentKeypoints,
    LoopParams,
    LoopResult,
    fragment_point_cloud,
    verify_candidate,
)
from cloud_node.place_recognition import PlaceIndex, PlaceParams, Vocabulary
from cloud_node.ply import MeshArrays
from cloud_node.posegraph import PoseGraph, PoseGraphParams, information_in_frame, so3_exp, so3_log
from cloud_node.registration import (
    RegistrationParams,
    RegistrationResult,
    prepare_features,
    register_global,
)
from edge_node.blocks import BlockSet, QuantisedBlocks, dequantise, encode_keys
from edge_node.cache import CacheMissError, fragment_blocks, resolve_cached_blocks, with_blocks
from edge_node.fusion import invert_rigid
from proto import Fragment

log = logging.getLogger(__name__)


class CloudParams(BaseModel):
    """Algorithm settings of the cloud (the ``cloud`` config section, minus its I/O)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a misspelt option is an error

    anchor_edge: str | None = Field(None, description="edge whose frame is the world; default: first seen")
    block_count: int = Field(
        200_000, ge=1000, description="most voxel blocks the world model (or an unjoined edge's map) may hold"
    )
    mesh_weight_threshold: float = Field(
        1.0, ge=0, description="lowest voxel weight counted as surface in the cloud's mesh and point clouds"
    )
    registration: RegistrationParams = Field(default_factory=RegistrationParams)
    loop_closure: bool = Field(True, description="search, verify and optimise loop closures")
    # 5 rather than 2: on 7-Scenes redkitchen split over two edges, verifying five candidates per
    # fragment found 113 loops instead of 24-30 and raised the F-score at 5 cm from 0.56-0.66 to
    # 0.83-0.84 (same ATE), at about 0.1-0.2 s more cloud time per fragment. 8 rather than 5:
    # replaying the stores of seven live runs of the same split (bench.cloud_offline eval), the
    # F-score went from 0.741-0.883 to 0.826-0.894 in every one (mean +0.05; loops accepted 84-158
    # against 60-116), ATE 3.8-5.0 cm either way (mean +0.03 cm), for 60 % more verification on
    # the slow path (behind the fragments, and shed first under load).
    loop_candidates: int = Field(
        8, ge=1, le=20, description="place-recognition candidates verified per fragment"
    )
    loop_min_score: float = Field(0.05, ge=0, le=1, description="place-recognition similarity floor")
    join_by_loop: bool = Field(
        True, description="join an unjoined edge through a verified loop closure with the world"
    )
    join_retry_growth: float = Field(
        0.25,
        ge=0,
        description="retry registering an unjoined edge once its map plus the world's grew by this "
        "fraction (in fragments) since the last try; always once more when every edge is complete",
    )
    # The pose graph corrects fragments as rigid bodies, so a fragment's frames keep the drift
    # its edge accumulated inside it, and the trajectory jumps where the next fragment starts.
    # Blending each frame's correction from its fragment's to the next fragment's (by frame
    # position) removes that step. Off by default: on 7-Scenes split over two edges
    # (bench/cloud_offline.py) it lowers ATE 4.17 -> 3.95 cm (1.78 -> 1.00 cm with fragments at
    # ground-truth anchors), but the mesh stays fused with rigid fragments, and the ATE alignment
    # that services.evaluate applies to the mesh then fits it worse: F-score 0.843 -> 0.817.
    trajectory_interpolation: bool = Field(
        False, description="blend pose-graph corrections between consecutive fragments per frame"
    )
    reference_window_fragments: int = Field(
        32,
        ge=1,
        description="per edge, the latest fragments whose own blocks are kept to rebuild later "
        "fragments' edge-cache references (the edge references its last cache_window_fragments = 8)",
    )
    refuse_translation_m: float = Field(0.01, gt=0, description="re-fuse a fragment that moved more")
    refuse_rotation_deg: float = Field(0.5, gt=0, description="re-fuse a fragment that turned more (degrees)")
    loop: LoopParams = Field(default_factory=LoopParams)
    place: PlaceParams = Field(default_factory=PlaceParams)
    posegraph: PoseGraphParams = Field(default_factory=lambda: PoseGraphParams(min_bridge_loops=1))


@dataclass
class FragmentRecord:
    edge_id: str
    seq: int
    # Its blocks as they came (int8/uint8: 5 bytes a voxel, not float32's 20: a four-edge or
    # an hour-long map is kept for re-fusion in a quarter of the memory); ``blocks`` rebuilds
    # the float blocks, for the few times they are fused or meshed.
    quantised: QuantisedBlocks | None
    grid: tuple[float, int, float]  # voxel size, block resolution, truncation
    T_edge_frag: np.ndarray
    frame_indices: np.ndarray
    timestamps_s: np.ndarray
    T_frag_cam: np.ndarray
    received_unix_s: float
    keypoints: FragmentKeypoints | None = None
    fused_unix_s: float | None = None
    T_world_frag: np.ndarray | None = None  # its pose in the world (after optimisation)
    T_fused: np.ndarray | None = None  # the pose its blocks are in the world TSDF with

    @property
    def blocks(self) -> BlockSet:
        assert self.quantised is not None
        return dequantise(self.quantised, *self.grid)


@dataclass
class EdgeMap:
    edge_id: str
    fragments: dict[int, FragmentRecord] = field(default_factory=dict)
    T_world_edge: np.ndarray | None = None
    joined_unix_s: float | None = None
    local: GlobalTSDF | None = None  # the edge's own map until it joins the world
    attempts: int = 0
    last_attempt: tuple[int, int] = (-1, -1)  # (edge fragments, world fragments) at the last try
    final_attempted: bool = False  # tried once with every edge complete
    last_reason: str = ""
    frames_total: int | None = None
    final_seq: int | None = None

    @property
    def joined(self) -> bool:
        return self.T_world_edge is not None

    def complete(self) -> bool:
        """Every fragment up to the final one is here."""
        return self.final_seq is not None and all(s in self.fragments for s in range(self.final_seq + 1))


@dataclass
class JoinEvent:
    edge_id: str
    success: bool
    result: RegistrationResult
    seconds: float


@dataclass
class VerifyJob:
    """One loop-closure candidate to verify: the slow path's unit of work.

    ``kind`` "loop": ``a`` is the candidate (a world fragment), ``b`` the new world fragment.
    ``kind`` "join": ``a`` is the world fragment, ``b`` the unjoined edge's fragment; success
    joins b's edge. :meth:`CloudFusion.compute_job` fills ``result`` from immutable inputs only
    (keypoints, the fragments' blocks), so it may run on another thread;
    :meth:`CloudFusion.apply_job` puts the verdict into the map on the fusion thread.
    """

    kind: Literal["loop", "join"]
    a: tuple[str, int]
    b: tuple[str, int]
    score: float
    result: LoopResult | None = None
    seconds: float = 0.0


@dataclass
class RegisterJob:
    """Map-to-map registrations of unjoined edges against one snapshot of the world map.

    Planned on the fusion thread (:meth:`CloudFusion.plan_joins` extracts the point clouds),
    computed anywhere (:meth:`CloudFusion.compute_register`: FPFH, RANSAC, ICP, seconds on a busy
    CPU), applied on the fusion thread (:meth:`CloudFusion.apply_register`).
    """

    target: o3d.geometry.PointCloud
    sources: dict[str, o3d.geometry.PointCloud]
    results: dict[str, tuple[RegistrationResult, float]] = field(default_factory=dict)


@dataclass
class TrainJob:
    """Learning the place index's vocabulary, off the fusion thread.

    Planned on the fusion thread (:meth:`CloudFusion.plan_train` copies the descriptors seen so
    far), computed anywhere (:meth:`CloudFusion.compute_train`: k-majority clustering, 0.3-0.5 s
    quietly), applied on the fusion thread (:meth:`CloudFusion.apply_train` indexes the
    fragments that waited and looks for their candidates then).
    """

    descriptors: np.ndarray
    n_words: int
    vocabulary: Vocabulary | None = None
    error: str | None = None
    seconds: float = 0.0


class CloudFusion:
    def __init__(self, params: CloudParams | None = None) -> None:
        self.params = params or CloudParams()
        self.edges: dict[str, EdgeMap] = {}
        self.world: GlobalTSDF | None = None
        self._grid: tuple[float, int, float] | None = None
        self._spare: GlobalTSDF | None = None  # the next new map's grid, made ahead (prepare_grid)
        self.anchor: str | None = None
        self.fragments_received = 0
        self.fragments_fused_world = 0
        self.joins: list[JoinEvent] = []
        # The latest fragments' fusion times (a cloud runs for days), and the count and sum of all.
        self.fuse_ms: collections.deque[float] = collections.deque(maxlen=1000)
        self._fuse_ms_n = 0
        self._fuse_ms_sum = 0.0
        self.graph = PoseGraph()
        self.place = PlaceIndex(self.params.place)
        self._pcd: dict[tuple[str, int], o3d.geometry.PointCloud] = {}
        self.loops: list[dict] = []  # every verified candidate and the optimiser's verdict
        self._loop_ids: dict[int, int] = {}  # pose-graph loop id -> index in self.loops
        self.optimisations: list[dict] = []
        self.refused = 0
        self._pending_loops = 0
        # Place-recognition candidates verified per new world fragment right now. The service
        # lowers it while fragments queue up (load shedding: verification is most of the cloud's
        # time per fragment); the candidates not verified are counted in ``loops_shed``.
        self.loop_candidates_now: int = self.params.loop_candidates
        self.loops_shed = 0
        # Fragments whose optimised pose moved away from the pose they are fused with, waiting to
        # be re-fused (key -> how far they moved); see refuse_pending.
        self._refuse_pending: dict[tuple[str, int], float] = {}
        self.rebuilds = 0  # whole-world re-fusions (refuse_pending with no budget, most moved)
        # The slow path. With ``defer_verification`` off (the default: tests, offline replays)
        # every candidate is verified inside add_fragment, as it is found. The cloud service
        # turns it on: add_fragment then only places, fuses and indexes the fragment and queues
        # its candidates here, so a fragment reaches the mesh without waiting for verification,
        # which the service runs behind it (compute_job on a worker, apply_job back here).
        # The place index's vocabulary is learnt the same way: inline, or (deferred) through
        # plan_train / compute_train / apply_train, so that the fragment that brings enough
        # descriptors is not held up by the training.
        self._train_in_flight = False
        self._train_retry_at = 0  # descriptors waiting before a failed training is tried again
        self.defer_verification = False
        self._jobs: deque[VerifyJob] = deque()
        self._tried_pairs: set[frozenset[tuple[str, int]]] = set()  # candidates queued or verified
        self.loops_skipped_repeat = 0  # candidates not verified again (the pair was tried before)
        self.verify_seconds = 0.0
        self._newly_fused: list[tuple[str, int]] = []  # fused into the world since take_newly_fused
        self._to_world: deque[tuple[str, int]] = deque()  # joined edges' fragments not yet fused
        # Verdicts computed while one of their fragments waited in _to_world: applied once both
        # are in the world (their pair is marked tried, so they would not be verified again).
        self._parked: list[VerifyJob] = []
        # Edge-cache references (delta updates): the blocks each edge's latest fragments carried
        # themselves, and fragments waiting for a fragment they reference that has not come yet.
        self._carried: dict[str, dict[int, QuantisedBlocks]] = {}
        self._held: dict[tuple[str, int], Fragment] = {}
        self._held_ever: set[tuple[str, int]] = set()
        self._resolving = False
        self.fragments_held = 0  # ever held for a referenced fragment
        self.fragments_refs_unresolved = 0  # fused with their own blocks only (see resolve_held)

    @property
    def defer_verification(self) -> bool:
        return self._defer_verification

    @defer_verification.setter
    def defer_verification(self, on: bool) -> None:
        self._defer_verification = bool(on)
        self.place.defer_training = bool(on)

    # -- ingest ------------------------------------------------------------------------------
    def _with_references(self, frag: Fragment) -> Fragment | None:
        """``frag`` with its edge-cache references replaced by the blocks they name (the edge
        sends a block unchanged since an earlier fragment as a reference to it), or None when a
        referenced fragment has not arrived yet (``frag`` is held until it has)."""
        if frag.cached_block_keys is None:
            return frag
        carried = self._carried.get(frag.edge_id, {})
        try:
            q = resolve_cached_blocks(frag, carried.get)
        except CacheMissError as e:
            em = self.edges.get(frag.edge_id)
            missing = [
                int(s)
                for s in np.unique(np.asarray(frag.cached_block_src_seq))
                if em is None or int(s) not in em.fragments
            ]
            if missing:  # it comes later (re-sent after a loss): wait for it
                key = (frag.edge_id, frag.seq)
                self._held[key] = frag
                if key not in self._held_ever:
                    self._held_ever.add(key)
                    self.fragments_held += 1
                return None
            # The fragment came but its blocks are no longer kept (or never matched): fuse what
            # this fragment carries itself rather than lose it.
            log.warning("fragment %s/%d: references not resolved (%s)", frag.edge_id, frag.seq, e)
            self.fragments_refs_unresolved += 1
            q = fragment_blocks(frag)
        # In key order, as the edge sends blocks: the same fragment fuses the same, whole or not.
        order = np.argsort(encode_keys(q.keys), kind="stable")
        q = QuantisedBlocks(q.keys[order], q.tsdf_q[order], q.weight_q[order], q.color_q[order])
        return with_blocks(frag, q)  # type: ignore[return-value]

    def _remember_carried(self, frag: Fragment) -> None:
        carried = self._carried.setdefault(frag.edge_id, {})
        carried[int(frag.seq)] = fragment_blocks(frag)
        newest = max(carried)
        for s in [s for s in carried if s <= newest - self.params.reference_window_fragments]:
            del carried[s]

    def resolve_held(self, force: bool = False) -> int:
        """Fuse the held fragments whose referenced fragments have come; with ``force``
        (finalize) the rest too, with their own blocks only (counted). Returns how many."""
        if self._resolving:  # called again from add_fragment below: the outer loop goes on
            return 0
        self._resolving = True
        done = 0
        try:
            progress = True
            while progress and self._held:
                progress = False
                for key in sorted(self._held):
                    frag = self._held.pop(key, None)
                    if frag is not None and self.add_fragment(frag):  # else held again
                        done += 1
                        progress = True
        finally:
            self._resolving = False
        if force:
            for key in sorted(self._held):
                frag = self._held.pop(key)
                log.warning("fragment %s/%d: a referenced fragment never came", *key)
                self.fragments_refs_unresolved += 1
                plain = with_blocks(frag, fragment_blocks(frag))  # what it carries itself
                done += int(self.add_fragment(plain))
        return done

    def _new_grid(self) -> GlobalTSDF:
        """A grid for a new map (the world's, or an unjoined edge's): the one made ahead by
        :meth:`prepare_grid` where it has the right voxels, else a new one."""
        assert self._grid is not None
        spare, self._spare = self._spare, None
        if spare is not None and np.allclose(
            (spare.voxel_size_m, spare.block_resolution, spare.sdf_trunc_m), self._grid
        ):
            return spare
        v, r, t = self._grid
        return GlobalTSDF(v, r, t, block_count=self.params.block_count)

    def prepare_grid(
        self, grid: tuple[float, int, float] | None = None, initial_blocks: int | None = None
    ) -> bool:
        """Make the grid the next new map takes, ahead of the fragment that needs it (the cloud
        service calls this at its start and while no fragment waits). Why: a grid is made
        zero-filled (Open3D's 1024 blocks of 16³: 84 MB, 60 ms here; 4096: 0.34 s), and one that
        outgrows its room re-hashes every block it holds on the fast path (0.6 s from 1024
        blocks); ``initial_blocks`` gives it room. ``grid`` (voxel size, block resolution,
        truncation) stands in until the first fragment has set the world's. True if one was
        made."""
        g = self._grid or grid
        if self._spare is not None or g is None:
            return False
        v, r, t = g
        self._spare = GlobalTSDF(v, r, t, block_count=self.params.block_count, initial_blocks=initial_blocks)
        return True

    def add_fragment(self, frag: Fragment) -> bool:
        """Fuse one fragment; False if ``(edge_id, seq)`` was already fused (idempotent)."""
        grid = (float(frag.voxel_size_m), int(frag.block_resolution), float(frag.sdf_trunc_m))
        if self._grid is None:
            self._grid = grid
            try:
                self.world = self._new_grid()
            except Exception:  # a grid that cannot be made is not the world's
                self._grid = None
                raise
        elif not np.allclose(grid, self._grid):
            raise ValueError(
                f"fragment {frag.edge_id}/{frag.seq} has grid {grid} but the world grid is {self._grid}"
            )
        em = self.edges.get(frag.edge_id)
        if em is not None and frag.seq in em.fragments:
            return False
        own = frag
        frag = self._with_references(frag)
        if frag is None:
            return False  # held (see resolve_held)
        if em is None:
            em = self.edges[frag.edge_id] = EdgeMap(frag.edge_id)
        self._remember_carried(own)
        if self.anchor is None and self.params.anchor_edge in (None, frag.edge_id):
            self.anchor = frag.edge_id
            em.T_world_edge = np.eye(4)
            em.joined_unix_s = time.time()
        rec = FragmentRecord(
            edge_id=frag.edge_id,
            seq=frag.seq,
            quantised=QuantisedBlocks(frag.block_keys, frag.tsdf_q, frag.weight_q, frag.color_q),
            grid=grid,
            T_edge_frag=np.asarray(frag.T_edge_frag, np.float64),
            frame_indices=np.asarray(frag.frame_indices),
            timestamps_s=np.asarray(frag.frame_timestamps_s),
            T_frag_cam=np.asarray(frag.T_frag_cam, np.float64),
            received_unix_s=time.time(),
            keypoints=FragmentKeypoints.from_fragment(frag),
        )
        em.fragments[frag.seq] = rec
        t0 = time.perf_counter()
        try:
            blocks = rec.blocks
            if em.joined:
                self._fuse_world(em, rec, blocks)
            else:
                if em.local is None:
                    em.local = self._new_grid()
                em.local.fuse(blocks, rec.T_edge_frag)
        except Exception:
            # Not fused (blocks posed beyond the grid's coordinates, say): not in the map's
            # bookkeeping either, so that its frames stay out of the trajectory. (Fused into the
            # world, where the graph step after it failed: it stays, counted.)
            if rec.T_fused is None:
                self._forget(em, frag.seq)
            else:
                self._count_in(em, frag)
            raise
        self._count_in(em, frag)
        if not em.joined and self.params.loop_closure and self.params.join_by_loop:
            self._index(rec)
            self._join_by_loop(rec)
        ms = (time.perf_counter() - t0) * 1e3
        self.fuse_ms.append(ms)
        self._fuse_ms_n += 1
        self._fuse_ms_sum += ms
        if self._held and not self._resolving:  # fragments that waited for this one
            self.resolve_held()
        return True

    def _count_in(self, em: EdgeMap, frag: Fragment) -> None:
        """A fragment now in its map: counted, and where it ends the stream, recorded."""
        self.fragments_received += 1
        if frag.final:
            em.final_seq = frag.seq
            em.frames_total = frag.frames_total
        elif em.final_seq is not None and frag.seq > em.final_seq:
            # The stream goes on past its end: a camera's edge started again under the same id
            # (it numbers on after the stored fragments); complete again at its next final.
            em.final_seq = em.frames_total = None

    def _forget(self, em: EdgeMap, seq: int) -> None:
        """Undo the bookkeeping of fragment ``seq`` of ``em`` whose fusion failed."""
        em.fragments.pop(seq, None)
        if not em.fragments and self.edges.get(em.edge_id) is em:
            del self.edges[em.edge_id]
            if self.anchor == em.edge_id:
                self.anchor = None

    def mark_end(self, edge_id: str, final_seq: int, frames_total: int | None) -> bool:
        """An edge's stream ended though the fragment stored under its final seq did not say so:
        a restarted edge re-sent its stream (same seqs, the first stored copy kept) and its
        last fragment, final, came as a duplicate. The stored stream may run further than the
        replay did (the stopped run's peer fused all the frames it had been sent, in more
        fragments than the replay made): it ends at the later of ``final_seq`` and the last
        fragment stored in an unbroken run from 0, so that nothing stored is left past its end.
        False when the edge's end is already known (the first one stands) or the edge is
        unknown here."""
        em = self.edges.get(edge_id)
        if em is None or em.final_seq is not None:
            return False
        last = -1
        while last + 1 in em.fragments:
            last += 1
        em.final_seq = max(int(final_seq), last)
        em.frames_total = frames_total
        return True

    def _initial_pose(self, em: EdgeMap, rec: FragmentRecord) -> np.ndarray:
        """World pose of a new fragment: chained from its predecessor's (optimised) pose."""
        prev = em.fragments.get(rec.seq - 1)
        if prev is not None and prev.T_world_frag is not None:
            return prev.T_world_frag @ np.linalg.inv(prev.T_edge_frag) @ rec.T_edge_frag
        assert em.T_world_edge is not None
        return em.T_world_edge @ rec.T_edge_frag

    def _fuse_world(self, em: EdgeMap, rec: FragmentRecord, blocks: BlockSet | None = None) -> None:
        assert self.world is not None and em.T_world_edge is not None
        rec.T_world_frag = self._initial_pose(em, rec)
        self.world.fuse(rec.blocks if blocks is None else blocks, rec.T_world_frag)
        rec.T_fused = rec.T_world_frag.copy()
        rec.fused_unix_s = time.time()
        self.fragments_fused_world += 1
        self._newly_fused.append((rec.edge_id, rec.seq))
        if self.params.loop_closure:
            self._add_to_graph(em, rec)

    # -- loop closure ------------------------------------------------------------------------
    def _add_to_graph(self, em: EdgeMap, rec: FragmentRecord) -> None:
        key = (rec.edge_id, rec.seq)
        assert rec.T_world_frag is not None
        first_world_node = not self.graph.keys
        self.graph.add_node(key, rec.T_world_frag, fixed=first_world_node)
        for other in (rec.seq - 1, rec.seq + 1):  # odometry with whichever neighbour is here
            nb = em.fragments.get(other)
            if nb is not None and nb.T_world_frag is not None and (rec.edge_id, other) in self.graph.keys:
                a, b = (nb, rec) if other < rec.seq else (rec, nb)
                self.graph.add_odometry(
                    (a.edge_id, a.seq), (b.edge_id, b.seq), np.linalg.inv(a.T_edge_frag) @ b.T_edge_frag
                )
        if rec.keypoints is None or len(rec.keypoints) == 0:
            return
        self._query_loops(rec)
        self._index(rec)
        if self.params.join_by_loop:
            self._join_by_loop(rec)

    def _query_loops(self, rec: FragmentRecord) -> None:
        """Queue the place index's loop candidates for a world fragment (best scores first,
        as many as ``loop_candidates_now`` allows)."""
        assert rec.keypoints is not None
        key = (rec.edge_id, rec.seq)
        candidates = self.place.query(
            rec.keypoints.descriptors,
            k=self.params.loop_candidates,
            exclude=lambda k: (
                (k[0] == rec.edge_id and abs(k[1] - rec.seq) <= 1)  # itself, its neighbours
                or self.edges[k[0]].fragments[k[1]].T_world_frag is None  # not in the world (yet)
            ),
            min_score=self.params.loop_min_score,
        )
        keep = max(0, min(self.loop_candidates_now, self.params.loop_candidates))
        self.loops_shed += max(0, len(candidates) - keep)
        candidates = candidates[:keep]  # best scores first
        for cand_key, score in candidates:
            self._submit(VerifyJob("loop", cand_key, key, float(score)))

    # -- the place index's vocabulary, learnt off the fusion thread (deferred) ---------------
    def plan_train(self) -> TrainJob | None:
        """A job learning the vocabulary, when one is due and none is out (fusion thread)."""
        if self._train_in_flight or not self.place.training_due:
            return None
        if self.place.pending_descriptors < self._train_retry_at:
            return None
        self._train_in_flight = True
        return TrainJob(*self.place.training_set())

    def compute_train(self, job: TrainJob) -> TrainJob:
        """Learn the vocabulary (any thread: reads only the job's copy of the descriptors)."""
        t0 = time.perf_counter()
        p = self.params.place
        try:
            job.vocabulary = Vocabulary.train(job.descriptors, job.n_words, p.kmajority_iterations, p.seed)
        except Exception as e:  # any failure is the job's: apply_train plans it again later
            job.error = f"{type(e).__name__}: {e}"
        job.seconds = time.perf_counter() - t0
        return job

    def apply_train(self, job: TrainJob) -> int:
        """Install the vocabulary and index the fragments that waited for it (fusion thread);
        each then looks for its loop and join candidates, as it would have on arrival. Returns
        how many fragments were indexed. A failed training (e.g. too few distinct descriptors)
        is tried again once twice as many descriptors wait; fusion goes on meanwhile."""
        self._train_in_flight = False
        if job.vocabulary is None:
            self._train_retry_at = 2 * max(1, len(job.descriptors))
            log.warning(
                "place vocabulary not learnt (%s); trying again at %d descriptors",
                job.error,
                self._train_retry_at,
            )
            return 0
        keys = self.place.install(job.vocabulary)
        for edge_id, seq in keys:
            rec = self.edges[edge_id].fragments[seq]
            if rec.T_world_frag is not None and self.params.loop_closure:
                self._query_loops(rec)
            if self.params.loop_closure and self.params.join_by_loop:
                self._join_by_loop(rec)
        return len(keys)

    # -- the slow path: verifying candidates ---------------------------------------------------
    def _submit(self, job: VerifyJob) -> None:
        """Verify ``job`` now, or queue it for the slow path (``defer_verification``)."""
        pair = frozenset((job.a, job.b))
        if pair in self._tried_pairs:  # verification is deterministic: the verdict would repeat
            self.loops_skipped_repeat += 1
            return
        self._tried_pairs.add(pair)
        if self.defer_verification:
            self._jobs.append(job)
            return
        self.compute_job(job)
        self.apply_job(job)

    @property
    def verify_backlog(self) -> int:
        """Candidates queued for verification (not handed to a worker yet)."""
        return len(self._jobs)

    def pop_job(self, kind: Literal["loop", "join"] | None = None) -> VerifyJob | None:
        """The next queued candidate, for :meth:`compute_job` (on any thread), or None: the
        oldest join candidate first (an edge outside the world is the worst error the map has),
        then the oldest loop candidate; ``kind`` restricts it to one kind."""
        for i, job in enumerate(self._jobs):
            if job.kind == "join" and kind in (None, "join"):
                del self._jobs[i]
                return job
        if kind == "join" or not self._jobs:
            return None
        for i, job in enumerate(self._jobs):
            if job.kind == "loop":
                del self._jobs[i]
                return job
        return None

    def shed_jobs(self, keep: int) -> int:
        """Drop the oldest queued loop candidates beyond ``keep`` (load shedding; the pairs may
        come up again). Join candidates are kept: an edge outside the world is worse than a
        missed loop. Returns how many were dropped (also counted in ``loops_shed``)."""
        n_loop = sum(1 for j in self._jobs if j.kind == "loop")
        drop = n_loop - max(0, keep)
        if drop <= 0:
            return 0
        kept: deque[VerifyJob] = deque()
        dropped = 0
        for j in self._jobs:
            if j.kind == "loop" and dropped < drop:
                dropped += 1
                self._tried_pairs.discard(frozenset((j.a, j.b)))
                continue
            kept.append(j)
        self._jobs = kept
        self.loops_shed += dropped
        return dropped

    def compute_job(self, job: VerifyJob) -> VerifyJob:
        """Verify the candidate (descriptor matching, RANSAC, ICP): the costly part.

        Reads only what never changes once a fragment is in (keypoints, blocks; the surface
        cache is filled idempotently), so it may run on a worker thread while the fusion
        thread fuses and meshes.
        """
        t0 = time.perf_counter()
        ra = self.edges[job.a[0]].fragments[job.a[1]]
        rb = self.edges[job.b[0]].fragments[job.b[1]]
        assert ra.keypoints is not None and rb.keypoints is not None
        job.result = verify_candidate(
            ra.keypoints, rb.keypoints, self._surface(ra), self._surface(rb), self.params.loop
        )
        job.seconds = time.perf_counter() - t0
        return job

    def apply_job(self, job: VerifyJob, *, parked: bool = False) -> None:
        """Put a computed verdict into the map (fusion thread): a loop edge, or a join.

        ``parked``: a verdict applied again once its fragments reached the world (its time was
        counted the first time).
        """
        res = job.result
        if res is None:
            raise ValueError(f"verify job {job.a} ~ {job.b} was not computed")
        if not parked:
            self.verify_seconds += job.seconds
        ra = self.edges[job.a[0]].fragments[job.a[1]]
        rb = self.edges[job.b[0]].fragments[job.b[1]]
        em_b = self.edges[job.b[0]]
        if job.kind == "join" and not em_b.joined:
            self._apply_join_by_loop(ra, rb, job.score, res, job.seconds)
            return
        # A loop between world fragments (or a join candidate whose edge joined meanwhile:
        # its verdict is a plain loop now, for the robust optimiser to weigh). A fragment of a
        # just-joined edge may still wait for the world: the verdict waits with it.
        if ra.T_world_frag is None or rb.T_world_frag is None:
            self._parked.append(job)
            return
        entry = {
            "a": list(job.a),
            "b": list(job.b),
            "score": float(job.score),
            "verified": bool(res.success),
            "reason": res.reason,
            "inter_edge": job.a[0] != job.b[0],
            "t_a_s": float(ra.timestamps_s[0]),
            "t_b_s": float(rb.timestamps_s[0]),
            "accepted": None,
        }
        if res.success and self.params.loop_closure:
            lid = self.graph.add_loop(job.a, job.b, res.T_a_b, res.information)
            self._loop_ids[lid] = len(self.loops)
            self._pending_loops += 1
        self.loops.append(entry)

    def drain_jobs(self) -> int:
        """Fuse every joined edge's queued fragment, and verify and apply every queued candidate
        here (finalize, replays; each may queue more of the other); returns how many candidates."""
        n = 0
        if (job := self.plan_train()) is not None:
            self.apply_train(self.compute_train(job))
        while self._to_world or self._jobs:
            self.fuse_joined_pending(None)
            while (job := self.pop_job()) is not None:
                self.apply_job(self.compute_job(job))
                n += 1
        return n

    def take_newly_fused(self) -> list[tuple[str, int]]:
        """Fragments fused into the world model since the last call (for mesh latency)."""
        out, self._newly_fused = self._newly_fused, []
        return out

    def _index(self, rec: FragmentRecord) -> None:
        """Add a fragment's keypoint descriptors to the place index (once)."""
        key = (rec.edge_id, rec.seq)
        if rec.keypoints is not None and len(rec.keypoints) and key not in self.place:
            self.place.add(key, rec.keypoints.descriptors)

    def _join_by_loop(self, rec: FragmentRecord) -> bool:
        """Join an unjoined edge through a verified loop closure between it and the world.

        Why: map-to-map registration needs the two maps to overlap over much of the edge's map;
        two edges that saw mostly different parts of a scene (halves of a sequence, quarters of
        a room) fail it, although single fragments of theirs see the same place. Place
        recognition finds such pairs across the joined/unjoined divide; a verified pair (feature
        RANSAC, then ICP between the fragment surfaces) gives ``T_world_edge`` directly, and the
        pair becomes a certain constraint tying the edge's fragments into the world graph.
        ``rec`` is either an unjoined edge's new fragment (its candidates are world fragments)
        or a new world fragment (its candidates are unjoined edges' fragments).
        """
        if rec.keypoints is None or len(rec.keypoints) == 0 or self.world is None:
            return False
        mine = self.edges[rec.edge_id]
        if mine.joined and all(e.joined for e in self.edges.values()):
            return False
        candidates = self.place.query(
            rec.keypoints.descriptors,
            k=self.params.loop_candidates,
            exclude=lambda k: k[0] == rec.edge_id or self.edges[k[0]].joined == mine.joined,
            min_score=self.params.loop_min_score,
        )
        joined_before = {e.edge_id for e in self.edges.values() if e.joined}
        for cand_key, score in candidates:
            cand = self.edges[cand_key[0]].fragments[cand_key[1]]
            world_rec, edge_rec = (rec, cand) if mine.joined else (cand, rec)
            em = self.edges[edge_rec.edge_id]
            if em.joined or world_rec.T_world_frag is None or edge_rec.keypoints is None:
                continue
            self._submit(
                VerifyJob("join", (world_rec.edge_id, world_rec.seq), (edge_rec.edge_id, edge_rec.seq), score)
            )
            if em.joined and em.edge_id not in joined_before:  # joined by this candidate (inline)
                return True
        return False

    def _apply_join_by_loop(
        self,
        world_rec: FragmentRecord,
        edge_rec: FragmentRecord,
        score: float,
        res: LoopResult,
        seconds: float,
    ) -> None:
        """A verified (or failed) join candidate: on success the edge joins the world through it."""
        em = self.edges[edge_rec.edge_id]
        assert world_rec.T_world_frag is not None
        em.attempts += 1
        em.last_reason = f"loop {world_rec.edge_id}/{world_rec.seq}: {res.reason}"
        self.loops.append(
            {
                "a": [world_rec.edge_id, world_rec.seq],
                "b": [edge_rec.edge_id, edge_rec.seq],
                "score": float(score),
                "verified": bool(res.success),
                "reason": res.reason,
                "inter_edge": True,
                "join": True,
                "t_a_s": float(world_rec.timestamps_s[0]),
                "t_b_s": float(edge_rec.timestamps_s[0]),
                "accepted": True if res.success else None,
            }
        )
        reg = RegistrationResult(
            bool(res.success),
            world_rec.T_world_frag @ res.T_a_b @ invert_rigid(edge_rec.T_edge_frag),
            float(res.fitness),
            float(res.inlier_rmse_m),
            0.0,
            res.information,
            f"loop closure {world_rec.edge_id}/{world_rec.seq} ~ {edge_rec.edge_id}/{edge_rec.seq}: "
            f"{res.reason}",
        )
        log.info("join %s by loop closure: %s (%s)", em.edge_id, res.success, reg.reason)
        if not res.success:
            return
        self.joins.append(JoinEvent(em.edge_id, True, reg, seconds))
        self._join_edge(em, reg.T_target_source, edge_rec.seq)
        if self.params.loop_closure:
            self.graph.add_loop(
                (world_rec.edge_id, world_rec.seq),
                (edge_rec.edge_id, edge_rec.seq),
                res.T_a_b,
                res.information,
                True,
            )
            self._pending_loops += 1

    def _join_edge(self, em: EdgeMap, T_world_edge: np.ndarray, anchor_seq: int) -> None:
        """``em`` joins the world at ``T_world_edge``; its fragments go into the world model.

        The anchor (the fragment the join constraint ties to) is fused at once. With
        ``defer_verification`` the others queue for :meth:`fuse_joined_pending`, one at a time
        between new fragments: fusing a whole edge's map at once held the fast path for
        seconds (a fragment each ~0.3-0.6 s); until fused, a fragment's pose is
        ``T_world_edge · T_edge_frag`` (the trajectory has it at once).
        """
        em.T_world_edge = np.asarray(T_world_edge, np.float64)
        em.joined_unix_s = time.time()
        em.local = None
        self._fuse_world(em, em.fragments[anchor_seq])
        rest = [(em.edge_id, s) for s in sorted(em.fragments) if s != anchor_seq]
        if self.defer_verification:
            self._to_world.extend(rest)
        else:
            for key in rest:
                self._fuse_world(em, em.fragments[key[1]])

    @property
    def join_backlog(self) -> int:
        """Fragments of newly joined edges waiting to be fused into the world model."""
        return len(self._to_world)

    def fuse_joined_pending(self, max_fragments: int | None = 1) -> int:
        """Fuse up to ``max_fragments`` (None: all) queued fragments of joined edges into the world."""
        done = 0
        while self._to_world and (max_fragments is None or done < max_fragments):
            edge_id, seq = self._to_world.popleft()
            em = self.edges[edge_id]
            rec = em.fragments[seq]
            if rec.T_fused is None:
                self._fuse_world(em, rec)
                done += 1
        if self._parked:
            waiting = []
            for job in self._parked:
                ra = self.edges[job.a[0]].fragments[job.a[1]]
                rb = self.edges[job.b[0]].fragments[job.b[1]]
                if ra.T_world_frag is None or rb.T_world_frag is None:
                    waiting.append(job)
                else:
                    self.apply_job(job, parked=True)
            self._parked = waiting
        return done

    def _surface(self, rec: FragmentRecord) -> o3d.geometry.PointCloud:
        key = (rec.edge_id, rec.seq)
        if key not in self._pcd:
            self._pcd[key] = fragment_point_cloud(rec.blocks)
        return self._pcd[key]

    def optimise(
        self, refuse_budget_s: float | None = None, yield_to: Callable[[], bool] | None = None
    ) -> dict | None:
        """Optimise the pose graph if a loop closed since the last time; re-fuse what moved.

        Re-fusing a fragment costs two fusions (out at its old pose, in at its new one); after
        a loop that bends a large map it can be most of the map, tens of seconds on a busy
        machine. With ``refuse_budget_s`` the largest moves are re-fused first until the budget
        is spent and the rest wait for :meth:`refuse_pending` (the trajectory has the optimised
        poses at once; the TSDF catches up).
        """
        if not self._pending_loops or self.world is None:
            return None
        self._pending_loops = 0
        res = self.graph.optimise(self.params.posegraph)
        # (The certain join constraints have no entry in self.loops.)
        for lid in res.accepted_loops:
            if lid in self._loop_ids:
                self.loops[self._loop_ids[lid]]["accepted"] = True
        for lid in res.rejected_loops:
            if lid in self._loop_ids:
                self.loops[self._loop_ids[lid]]["accepted"] = False
        for (edge_id, seq), T_new in res.poses.items():
            rec = self.edges[edge_id].fragments[seq]
            rec.T_world_frag = T_new
            move = self._moved(rec)
            if move is not None:
                self._refuse_pending[(edge_id, seq)] = move
        t0 = time.perf_counter()
        moved = self.refuse_pending(refuse_budget_s, yield_to)
        info = {
            "nodes": len(res.poses),
            "loops_accepted": len(res.accepted_loops),
            "loops_rejected": len(res.rejected_loops),
            "seconds": res.seconds,
            "refused_fragments": moved,
            "refuse_seconds": time.perf_counter() - t0,
            "refuse_deferred": len(self._refuse_pending),
        }
        self.optimisations.append(info)
        log.info("pose graph optimised: %s", info)
        return info

    def _moved(self, rec: FragmentRecord) -> float | None:
        """How far ``rec``'s pose is from the pose it is fused with (m + rad), if past the
        re-fuse thresholds; None if it need not be re-fused."""
        if rec.T_fused is None or rec.T_world_frag is None:
            return None
        d = np.linalg.inv(rec.T_fused) @ rec.T_world_frag
        ang = float(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        dist = float(np.linalg.norm(d[:3, 3]))
        if dist > self.params.refuse_translation_m or np.degrees(ang) > self.params.refuse_rotation_deg:
            return dist + ang
        return None

    def refuse_pending(
        self, budget_s: float | None = None, yield_to: Callable[[], bool] | None = None
    ) -> int:
        """Re-fuse waiting fragments at their optimised poses, largest move first, until
        ``budget_s`` is spent (None: all) or ``yield_to()`` says that something more urgent
        waits (checked between fragments, after the first: new fragments must not wait behind
        corrections). Returns how many were re-fused."""
        if not self._refuse_pending or self.world is None:
            return 0
        if budget_s is None:  # (the budgeted call runs every turn of the cloud's loop: keep it cheap)
            world = [
                r
                for e in self.edges.values()
                if e.joined
                for r in e.fragments.values()
                if r.T_fused is not None
            ]
            if len(self._refuse_pending) > 0.5 * len(world):
                # Most of the map moved (a long overload with few loops verified): fusing every
                # fragment once at its optimised pose costs half of taking each out and back in.
                self.world.clear()
                for rec in world:
                    assert rec.T_world_frag is not None
                    self.world.fuse(rec.blocks, rec.T_world_frag)
                    rec.T_fused = rec.T_world_frag.copy()
                done = len(self._refuse_pending)
                self._refuse_pending.clear()
                self.refused += done
                self.rebuilds += 1
                return done
        t0 = time.perf_counter()
        done = 0
        for key in sorted(self._refuse_pending, key=self._refuse_pending.__getitem__, reverse=True):
            if budget_s is not None and done and time.perf_counter() - t0 >= budget_s:
                break
            if yield_to is not None and done and yield_to():
                break
            del self._refuse_pending[key]
            rec = self.edges[key[0]].fragments[key[1]]
            if self._moved(rec) is None:  # moved back since
                continue
            assert rec.T_fused is not None and rec.T_world_frag is not None
            blocks = rec.blocks
            self.world.fuse(blocks, rec.T_fused, sign=-1.0)
            self.world.fuse(blocks, rec.T_world_frag)
            rec.T_fused = rec.T_world_frag.copy()
            done += 1
        self.refused += done
        return done

    @property
    def refuse_backlog(self) -> int:
        """Fragments waiting to be re-fused at their optimised poses."""
        return len(self._refuse_pending)

    # -- joining edges -----------------------------------------------------------------------
    def world_fragment_count(self) -> int:
        return sum(len(e.fragments) for e in self.edges.values() if e.joined)

    def try_join(self) -> list[JoinEvent]:
        """Try to register every unjoined edge whose map or the world map grew since its last try."""
        events: list[JoinEvent] = []
        # One snapshot of the world per round; after a join the world grew, so plan again.
        while (job := self.plan_joins()) is not None:
            new = self.apply_register(self.compute_register(job))
            events += new
            if not any(ev.success for ev in new):
                break
        return events

    def plan_joins(self) -> RegisterJob | None:
        """The registrations due now (see :meth:`_should_try`), with their point clouds; None if none.

        Fusion thread: it reads the world and the edges' own maps. Marks the edges as tried.
        """
        if self.world is None or self.world_fragment_count() == 0:
            return None
        n_world = self.world_fragment_count()
        complete = self.all_complete()
        sources: dict[str, o3d.geometry.PointCloud] = {}
        for em in self.edges.values():
            if em.joined or em.local is None:
                continue
            state = (len(em.fragments), n_world)
            if not self._should_try(em, state, complete):
                continue
            em.last_attempt = state
            em.final_attempted = complete
            em.attempts += 1
            sources[em.edge_id] = em.local.extract_point_cloud(self.params.mesh_weight_threshold)
        if not sources:
            return None
        target = self.world.extract_point_cloud(self.params.mesh_weight_threshold)
        return RegisterJob(target, sources)

    def compute_register(self, job: RegisterJob) -> RegisterJob:
        """Register each source map against the target (FPFH + RANSAC + ICP); any thread."""
        t0 = time.perf_counter()
        features = prepare_features(job.target, self.params.registration)
        for edge_id, source in job.sources.items():
            res = register_global(source, job.target, self.params.registration, features)
            t1 = time.perf_counter()
            job.results[edge_id] = (res, t1 - t0)  # (the first one includes the world's features)
            t0 = t1
        return job

    def apply_register(self, job: RegisterJob) -> list[JoinEvent]:
        """Join the edges whose registration succeeded (fusion thread); the first success only,
        since the world it was registered against grew with it (the rest retry against that)."""
        events: list[JoinEvent] = []
        for edge_id, (res, seconds) in job.results.items():
            em = self.edges[edge_id]
            ev = JoinEvent(edge_id, res.success, res, seconds)
            events.append(ev)
            self.joins.append(ev)
            em.last_reason = res.reason
            log.info("register %s against world: %s (%s)", edge_id, res.success, res.reason)
            if res.success and not em.joined:
                self._join_edge(em, res.T_target_source, min(em.fragments))
                self._tie_join(em, res)
                # The others were registered against the world without this edge: let them
                # try again against the grown world.
                for other in job.results:
                    if other != edge_id and not self.edges[other].joined:
                        self.edges[other].last_attempt = (-1, -1)
                break
        return events

    def _should_try(self, em: EdgeMap, state: tuple[int, int], complete: bool) -> bool:
        """Whether registering ``em`` again can tell more than its last try did.

        Why a geometric back-off: a global registration costs seconds on a shared CPU, and
        retrying an edge on every new fragment anywhere (as four edges streaming at once cause)
        starved fusion and meshing. Retrying when the two maps together grew by
        ``join_retry_growth`` bounds the tries to O(log n) per edge; the last try happens once
        every edge is complete, so a join that the full maps allow is never missed.
        """
        if state == em.last_attempt:
            return False
        if em.last_attempt == (-1, -1):
            return True
        if complete and not em.final_attempted:
            return True
        before = em.last_attempt[0] + em.last_attempt[1]
        return state[0] + state[1] >= before * (1.0 + self.params.join_retry_growth)

    def _tie_join(self, em: EdgeMap, res: RegistrationResult) -> None:
        """The verified map-to-map registration as a certain constraint in the pose graph."""
        if not self.params.loop_closure or not self.graph.keys:
            return
        ref = self.graph.keys[0]
        first = min(em.fragments)
        a = self.edges[ref[0]].fragments[ref[1]]
        b = em.fragments[first]
        assert a.T_world_frag is not None and b.T_world_frag is not None
        info = res.information if np.all(np.isfinite(res.information)) and res.information.any() else None
        if info is None:
            return
        # Registered against the world map, its information is about the world origin; the
        # constraint from ``ref`` needs it about that fragment's (not the identity where ``ref``
        # is not the anchor's first fragment, e.g. seq 0 came late or a restart's replay order).
        self.graph.add_loop(
            ref,
            (em.edge_id, first),
            np.linalg.inv(a.T_world_frag) @ b.T_world_frag,
            information_in_frame(info, a.T_world_frag),
            True,
        )

    # -- outputs -----------------------------------------------------------------------------
    def mesh(self) -> o3d.geometry.TriangleMesh:
        if self.world is None:
            return o3d.geometry.TriangleMesh()
        return self.world.extract_mesh(self.params.mesh_weight_threshold)

    def mesh_arrays(self) -> MeshArrays:
        """The world mesh as arrays (see :meth:`GlobalTSDF.extract_mesh_arrays`)."""
        if self.world is None:
            z = np.zeros((0, 3))
            return MeshArrays(z, np.zeros((0, 3), np.int64), z, z)
        return self.world.extract_mesh_arrays(self.params.mesh_weight_threshold)

    def edge_mesh(self, edge_id: str) -> o3d.geometry.TriangleMesh:
        """An unjoined edge's own map (in its own frame), or the world mesh once it joined."""
        em = self.edges[edge_id]
        if em.local is not None:
            return em.local.extract_mesh(self.params.mesh_weight_threshold)
        return self.mesh()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Every frame of every joined edge: timestamps, ``T_world_cam``, edge ids (time order).

        With ``trajectory_interpolation`` a frame's pose blends its fragment's correction with
        the next fragment's (see :func:`interpolate_corrections`); the mesh is unaffected.
        """
        ts: list[float] = []
        poses: list[np.ndarray] = []
        ids: list[str] = []
        for em in self.edges.values():
            if not em.joined:
                continue
            assert em.T_world_edge is not None
            for rec in em.fragments.values():
                T_world_frag = (
                    rec.T_world_frag if rec.T_world_frag is not None else em.T_world_edge @ rec.T_edge_frag
                )
                nxt = em.fragments.get(rec.seq + 1) if self.params.trajectory_interpolation else None
                if nxt is not None and nxt.T_world_frag is not None:
                    T_cams = interpolate_corrections(
                        T_world_frag, rec.T_edge_frag, rec.T_frag_cam, nxt.T_world_frag, nxt.T_edge_frag
                    )
                else:
                    T_cams = T_world_frag @ rec.T_frag_cam
                ts.extend(float(t) for t in rec.timestamps_s)
                poses.extend(T_cams)
                ids.extend([em.edge_id] * len(rec.timestamps_s))
        if not ts:
            return np.zeros(0), np.zeros((0, 4, 4)), []
        order = np.argsort(ts, kind="stable")
        return np.asarray(ts)[order], np.stack(poses)[order], [ids[i] for i in order]

    def all_complete(self) -> bool:
        return bool(self.edges) and all(e.complete() for e in self.edges.values())

    def stats(self) -> dict:
        return {
            "fragments_received": self.fragments_received,
            "fragments_fused": self.fragments_fused_world,
            "anchor_edge": self.anchor,
            "world_blocks": self.world.block_count() if self.world else 0,
            "fuse_ms_mean": self._fuse_ms_sum / self._fuse_ms_n if self._fuse_ms_n else 0.0,
            # Edge-cache references: fragments that waited for one they reference, those still
            # waiting, and those fused with their own blocks only (the referenced one never came).
            "fragments_held": self.fragments_held,
            "fragments_waiting": len(self._held),
            "fragments_refs_unresolved": self.fragments_refs_unresolved,
            "registration_attempts": len(self.joins),
            "loop_closures": {
                "candidates": len(self.loops),
                "shed": self.loops_shed,
                "skipped_repeat": self.loops_skipped_repeat,
                "queued": len(self._jobs),
                "join_backlog": len(self._to_world),
                "verify_seconds": self.verify_seconds,
                "verified": sum(1 for lc in self.loops if lc["verified"]),
                "accepted": sum(1 for lc in self.loops if lc["accepted"] is True),
                "rejected": sum(1 for lc in self.loops if lc["verified"] and lc["accepted"] is False),
                "pairs": [[lc["t_a_s"], lc["t_b_s"]] for lc in self.loops if lc["accepted"]],
                "inter_edge_accepted": sum(1 for lc in self.loops if lc["accepted"] and lc["inter_edge"]),
            },
            "optimisations": {
                "count": len(self.optimisations),
                "seconds_total": float(sum(o["seconds"] for o in self.optimisations)),
                "refused_fragments": self.refused,
                "refuse_backlog": len(self._refuse_pending),
                "rebuilds": self.rebuilds,
                "last": self.optimisations[-1] if self.optimisations else None,
            },
            "edges": {
                e.edge_id: {
                    "fragments": len(e.fragments),
                    "joined": e.joined,
                    "joined_unix_s": e.joined_unix_s,
                    "registration_attempts": e.attempts,
                    "last_registration": e.last_reason,
                    "final_seq": e.final_seq,
                    "frames_total": e.frames_total,
                    "complete": e.complete(),
                    "T_world_edge": None if e.T_world_edge is None else e.T_world_edge.tolist(),
                }
                for e in self.edges.values()
            },
        }


def interpolate_corrections(
    T_world_frag: np.ndarray,
    T_edge_frag: np.ndarray,
    T_frag_cam: np.ndarray,
    T_world_next: np.ndarray,
    T_edge_next: np.ndarray,
) -> np.ndarray:
    """``T_world_cam`` of a fragment's frames, blending its correction into the next fragment's.

    Why: the edge chained its frames continuously (``T_edge_cam = T_edge_frag · T_frag_cam``),
    and the pose graph moved this fragment by ``C = T_world_frag · T_edge_frag⁻¹`` and the next
    one by ``C' = T_world_next · T_edge_next⁻¹``. The next fragment's anchor is the frame after
    this fragment's last, so frame i of n is a fraction ``u = i / n`` of the way there: its pose
    goes from ``A = C · T_edge_cam`` (u = 0, the fragment's rigid placement) towards
    ``B = C' · T_edge_cam`` along the geodesic ``A · exp(u · log(A⁻¹ B))``, taken about the
    camera itself so that a rotation does not swing it around a far-away origin.
    ``T_frag_cam``: (n, 4, 4); returns (n, 4, 4).
    """
    T_frag_cam = np.asarray(T_frag_cam, np.float64)
    n = len(T_frag_cam)
    A = T_world_frag @ T_frag_cam  # (n,4,4)
    B = (T_world_next @ invert_rigid(T_edge_next) @ T_edge_frag) @ T_frag_cam
    R_A = A[:, :3, :3]
    R_AT = np.transpose(R_A, (0, 2, 1))
    dR = R_AT @ B[:, :3, :3]
    dt = np.einsum("nij,nj->ni", R_AT, B[:, :3, 3] - A[:, :3, 3])
    u = (np.arange(n, dtype=np.float64) / max(n, 1))[:, None]
    M = np.tile(np.eye(4), (n, 1, 1))
    M[:, :3, :3] = so3_exp(u * so3_log(dR))
    M[:, :3, 3] = u * dt
    return A @ M
