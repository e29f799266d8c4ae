"""The edge pipeline: track each frame, fuse it into the open fragment, close fragments.

Pure: frames in, ``proto.Fragment`` messages out. The edge service does the I/O, and the cloud
runs the same class for frames offloaded to it.

Frames: the first frame of the edge defines the edge's own frame (``T_edge_cam = I``); each
fragment is anchored at its first frame (``T_edge_frag``), its voxels and keypoints are in that
fragment frame, and every frame's pose inside it is ``T_frag_cam``.

Cost at 640x480 (why the defaults): tracking runs at ``tracking.track_width_px`` (320: a quarter
of the pixels); a frame is integrated only when it adds information (:func:`select_for_integration`:
it moved, or it sees space the last integrated frame did not, or too many frames were skipped),
at ``integrate_width_px`` (320 px still puts ~2.6 depth samples per 2 cm voxel at 2 m); a
closed fragment's blocks go through the edge cache (:mod:`edge_node.cache`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from edge_node.blocks import quantise
from edge_node.cache import BlockCache
from edge_node.features import OrbExtractor
from edge_node.fusion import BlockBudgetExceededError, FragmentVolume, FusionParams
from edge_node.odometry import (
    FrameToFrameTracker,
    TrackingParams,
    downscale_factor,
    downscale_rgbd,
    rotation_angle_deg,
    scale_intrinsics,
)
from edge_node.sources.base import Intrinsics, RGBDFrame
from proto import Fragment


class EdgeParams(BaseModel):
    """Algorithm settings of an edge (the ``edge`` config section, minus its I/O)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a misspelt option is an error

    # Frames per fragment. Longer fragments repeat fewer blocks (consecutive fragments overlap):
    # on 7-Scenes, 150 frames, 2.63 MB at 20, 1.91 MB at 30, 1.68 MB at 40; 20 is kept because
    # the cloud's registration and tests are tuned to it.
    fragment_frames: int = Field(
        20,
        ge=1,
        le=10_000,
        description="most frames per fragment (longer ones repeat fewer blocks; "
        "the cloud's registration is tuned to 20)",
    )
    # A fragment also closes once the camera is this far from its anchor (a fast camera would
    # otherwise pile a large area, and drift, into one submap). Loose by default: neither the
    # demo room (1.5 degrees a frame) nor 7-Scenes reaches it within 20 frames.
    fragment_max_translation_m: float = Field(
        1.0, gt=0, description="also close a fragment once the camera is this many metres from its anchor"
    )
    fragment_max_rotation_deg: float = Field(
        90.0,
        gt=0,
        description="also close a fragment once the camera turned this many degrees from its anchor",
    )
    orb_features: int = Field(
        500,
        ge=0,
        le=10_000,
        description="ORB keypoints per keyframe sent for the cloud's place recognition and loops (0: none)",
    )
    tracking: TrackingParams = Field(default_factory=TrackingParams)
    fusion: FusionParams = Field(default_factory=FusionParams)
    # Colour is only needed where the mesh samples it: voxels within this fraction of the
    # truncation distance of the surface. Sending it there only cuts fragments ~2.7x. Marching
    # cubes interpolates colour along edges that cross zero, whose ends lie within one voxel
    # (0.25 of the 8 cm truncation at 2 cm voxels) of the surface: 0.375 keeps 1.5 voxels, and
    # saves ~10 % of a 7-Scenes fragment against 0.5. Geometry (F-score) does not depend on it.
    color_band: float = Field(
        0.375,
        gt=0,
        le=1,
        description="send colour only within this fraction of the truncation distance of the surface",
    )
    # TSDF on the wire in steps of this many int8 units (still int8): the error against the
    # float TSDF is at most (step+1)/2 of 1/127 of sdf_trunc_m, the int8 rounding's half unit
    # included (step 6 at 8 cm: 2.2 mm, 0.11 voxel, well under Kinect noise of ~1 cm at 2 m).
    # 7-Scenes, 300 frames: 4.63 MB at step 4, 4.54 MB at 6 (the
    # fragments fall to 0.985 % of raw RGB-D); the cloud mesh's F-score does not move.
    # 1 keeps every level.
    tsdf_step: int = Field(
        6,
        ge=1,
        le=16,
        description="send the TSDF in steps of this many int8 units (smaller fragments; 1 keeps every level)",
    )
    # Integrate at this width (input halved while wider; 0 = input resolution).
    integrate_width_px: int = Field(
        320,
        ge=0,
        description="fuse frames at this width in pixels (input halved while wider; 0: input resolution)",
    )
    # Keyframe selection for fusion: integrate a frame when it moved this far from the last
    # integrated one, or when less than ``integrate_overlap`` of its depth falls inside that
    # frame's view, or when ``integrate_max_gap_frames`` frames in a row were skipped.
    integrate_translation_m: float = Field(
        0.03, ge=0, description="fuse a frame that moved this many metres from the last fused frame"
    )
    integrate_rotation_deg: float = Field(
        3.0, ge=0, description="fuse a frame that turned this many degrees from the last fused frame"
    )
    integrate_overlap: float = Field(
        0.9,
        ge=0,
        le=1,
        description="fuse a frame when less than this fraction of its depth "
        "falls in the last fused frame's view",
    )
    integrate_max_gap_frames: int = Field(
        2, ge=0, description="fuse a frame anyway once this many frames in a row were skipped"
    )
    # Edge cache (edge_node/cache.py): blocks whose content one of the last N fragments carried
    # are hits (0: no cache). With ``cache_send_references`` they travel as references instead
    # of voxels (delta updates), which CloudFusion.add_fragment rebuilds from the fragments it
    # holds (on by default; off, hits are counted and every block is still sent). On real data
    # hits are rare (2 in 2518 blocks on 7-Scenes); a camera that stands still sends almost
    # nothing.
    cache_window_fragments: int = Field(
        8,
        ge=0,
        le=10_000,
        description="edge cache: blocks whose content one of the last N fragments carried "
        "are hits (0: no cache)",
    )
    cache_send_references: bool = Field(
        True, description="send cache hits as references instead of voxels (off: hits are only counted)"
    )


@dataclass
class _OpenFragment:
    seq: int
    T_edge_frag: np.ndarray
    indices: list[int] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    T_frag_cam: list[np.ndarray] = field(default_factory=list)
    kp_xyz: list[np.ndarray] = field(default_factory=list)
    kp_desc: list[np.ndarray] = field(default_factory=list)
    kp_frame: list[np.ndarray] = field(default_factory=list)
    lost: int = 0
    T_frag_ref: np.ndarray | None = None  # pose of the last integrated frame
    depth_ref_m: np.ndarray | None = None  # its depth at the integration resolution
    skipped: int = 0  # frames skipped since then


def step_tsdf(tsdf_q: np.ndarray, step: int) -> np.ndarray:
    """int8 TSDF rounded to multiples of ``step`` (±127, free space and far side, stay exact).

    Error at most ``step / 2`` units of ``1/127`` against the int8 value, so ``(step + 1) / 2``
    against the float TSDF it was rounded from (plus the clip at ±127, which only moves values
    towards ±1 that were within ``step / 2`` of it).
    """
    if step == 1:
        return tsdf_q
    t = np.rint(tsdf_q.astype(np.float32) / np.float32(step)) * np.float32(step)
    t = np.clip(t, -127, 127).astype(np.int8)
    plateau = (tsdf_q == 127) | (tsdf_q == -127)  # uniform blocks stay uniform
    t[plateau] = tsdf_q[plateau]
    return t


def view_overlap(
    depth_m: np.ndarray,
    K: np.ndarray,
    T_ref_cur: np.ndarray,
    depth_ref_m: np.ndarray,
    step_px: int = 8,
    tol_m: float = 0.05,
) -> float:
    """Fraction of this frame's depth (sampled every ``step_px``) that the reference view saw.

    A sample counts as seen when it projects inside the reference image onto a depth within
    ``tol_m`` (or in front of it: occluded there, so nothing new). Both images share ``K``.
    About 5000 samples at 640x480: well under a millisecond.
    """
    d = depth_m[::step_px, ::step_px]
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    if u.size == 0:
        return 1.0
    z = d[v, u].astype(np.float64)
    x = ((u * step_px) - K[0, 2]) * z / K[0, 0]
    y = ((v * step_px) - K[1, 2]) * z / K[1, 1]
    p = np.stack([x, y, z], 1) @ T_ref_cur[:3, :3].T + T_ref_cur[:3, 3]
    zr = p[:, 2]
    front = zr > 1e-6
    ur = np.full(zr.shape, -1, np.int64)
    vr = np.full(zr.shape, -1, np.int64)
    ur[front] = np.rint(p[front, 0] / zr[front] * K[0, 0] + K[0, 2]).astype(np.int64)
    vr[front] = np.rint(p[front, 1] / zr[front] * K[1, 1] + K[1, 2]).astype(np.int64)
    h, w = depth_ref_m.shape
    inside = front & (ur >= 0) & (ur < w) & (vr >= 0) & (vr < h)
    seen = np.zeros(zr.shape, bool)
    dr = depth_ref_m[vr[inside], ur[inside]]
    seen[inside] = np.isfinite(dr) & (dr > 0) & (zr[inside] >= dr - tol_m)
    return float(seen.mean())


def select_for_integration(
    params: EdgeParams,
    T_frag_cam: np.ndarray,
    T_frag_ref: np.ndarray | None,
    skipped_in_a_row: int,
    overlap: float | None,
) -> bool:
    """Whether a tracked frame adds enough to be fused (``T_frag_ref``: last integrated frame)."""
    if T_frag_ref is None or skipped_in_a_row >= params.integrate_max_gap_frames:
        return True
    T = np.linalg.inv(T_frag_ref) @ T_frag_cam
    if np.linalg.norm(T[:3, 3]) >= params.integrate_translation_m:
        return True
    if rotation_angle_deg(T) >= params.integrate_rotation_deg:
        return True
    return overlap is not None and overlap < params.integrate_overlap


@dataclass
class EdgeStats:
    """Counters of one pipeline (the edge service forwards them in its ``stats()``)."""

    frames: int = 0
    frames_integrated: int = 0
    frames_skipped: int = 0  # tracked fine, but not fused: nothing new in view
    frames_lost: int = 0
    frames_no_depth: int = 0  # integrated or lost, with no depth within (0, depth_max_m]: nothing fused
    frames_recovered: int = 0
    keyframes: int = 0
    fragments: int = 0
    fragments_budget_closed: int = 0  # closed early: the next frame would exceed block_count
    fragments_motion_closed: int = 0  # closed early: the camera left the anchor far behind
    cache_accesses: int = 0
    cache_hits: int = 0
    cache_bytes_saved_raw: int = 0
    # Thread CPU seconds of the fragment closes run in a worker thread: not in the calling
    # thread's CPU time, so an energy model that times the caller adds them (services.edge).
    background_cpu_s: float = 0.0
    # The last frames' times only: a long run must not grow the edge's memory.
    frame_ms: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    stage_ms: dict[str, float] = field(default_factory=dict)  # accumulated per stage

    def add_stage(self, name: str, ms: float) -> None:
        self.stage_ms[name] = self.stage_ms.get(name, 0.0) + ms

    @property
    def cache_hit_ratio(self) -> float:
        """Edge-cache ``hits / accesses`` (0 before the first fragment closes)."""
        return self.cache_hits / self.cache_accesses if self.cache_accesses else 0.0

    def as_dict(self) -> dict[str, object]:
        """The counters as plain values (frame times summarised, not listed)."""
        ms = np.asarray(self.frame_ms, np.float64)
        return {
            "frames": self.frames,
            "frames_integrated": self.frames_integrated,
            "frames_skipped": self.frames_skipped,
            "frames_lost": self.frames_lost,
            "frames_no_depth": self.frames_no_depth,
            "frames_recovered": self.frames_recovered,
            "keyframes": self.keyframes,
            "fragments": self.fragments,
            "fragments_budget_closed": self.fragments_budget_closed,
            "fragments_motion_closed": self.fragments_motion_closed,
            "cache_accesses": self.cache_accesses,
            "cache_hits": self.cache_hits,
            "cache_hit_ratio": self.cache_hit_ratio,
            "cache_bytes_saved_raw": self.cache_bytes_saved_raw,
            "frame_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
            "frame_ms_p95": float(np.percentile(ms, 95)) if ms.size else None,
            "stage_ms_total": dict(self.stage_ms),
        }


PipelineStats = EdgeStats


# What a fragment's encoding holds besides its blocks, at most: a frame's index, time and pose
# (8 + 8 + 128 bytes) and, if it is a keyframe, each keypoint's position, descriptor and frame
# (12 + 32 + 4); plus the message's own fields, headers and sealing (a generous 64 KiB).
_FRAME_BYTES = 8 + 8 + 128
_KEYPOINT_BYTES = 12 + 32 + 4
_FRAGMENT_FIXED_BYTES = 64 * 1024


def block_wire_bytes(block_resolution: int) -> int:
    """The most bytes one voxel block can take in a fragment, uncompressed: its key (3 int32)
    and per voxel a TSDF byte, a weight byte and three colour bytes."""
    return 12 + 5 * block_resolution**3


# The least room a fragment must have for its blocks, in voxels (512 blocks of 16³): one frame
# alone can need hundreds of blocks (a 160x120 synthetic room frame 177 of 16³, a 7-Scenes
# fragment of 20 frames 135-199), and a frame that does not fit an empty fragment stops fusion.
MIN_FRAGMENT_VOXELS = 512 * 16**3


def _fragment_room_bytes(params: EdgeParams, max_fragment_bytes: int) -> int:
    per_frame = _FRAME_BYTES + params.orb_features * _KEYPOINT_BYTES
    return max_fragment_bytes * 99 // 100 - _FRAGMENT_FIXED_BYTES - params.fragment_frames * per_frame


def _room_blocks(params: EdgeParams, max_fragment_bytes: int) -> int:
    """Blocks that fit in a fragment's room at worst (negative when its frames alone overflow)."""
    return _fragment_room_bytes(params, max_fragment_bytes) // block_wire_bytes(
        params.fusion.block_resolution
    )


def check_fragment_room(params: EdgeParams, max_fragment_bytes: int) -> None:
    """Refuse settings whose fragments, cut to fit ``max_fragment_bytes``, would have room for
    fewer than :data:`MIN_FRAGMENT_VOXELS` voxels: the first large frame would not fit an empty
    one. The message names the least ``max_payload_bytes`` that does."""
    r3 = params.fusion.block_resolution**3
    need_blocks = -(-MIN_FRAGMENT_VOXELS // r3)
    if params.fusion.block_count < need_blocks:  # (a frame that needs more ended the edge)
        raise ValueError(
            f"edge.params.fusion.block_count {params.fusion.block_count} leaves a fragment room for "
            f"fewer than {need_blocks} voxel blocks of {params.fusion.block_resolution}³, and one frame "
            f"can need hundreds: set it to at least {need_blocks}"
        )
    if _room_blocks(params, max_fragment_bytes) >= need_blocks:
        return
    # The least m with m * 99 // 100 - overhead >= the blocks' bytes: m >= ceil(100 K / 99).
    needed = need_blocks * block_wire_bytes(params.fusion.block_resolution) - _fragment_room_bytes(params, 0)
    least = -(-100 * needed // 99)
    raise ValueError(
        f"a fragment limit of {max_fragment_bytes} bytes (max_payload_bytes) leaves a fragment of "
        f"{params.fragment_frames} frames "
        f"(up to {params.orb_features} keypoints each) room for fewer than {need_blocks} voxel blocks "
        f"of {params.fusion.block_resolution}³ at worst, and one frame can need hundreds: "
        f"raise max_payload_bytes to at least {least}, or lower edge.params.fragment_frames or orb_features"
    )


def fragment_block_budget(params: EdgeParams, max_fragment_bytes: int) -> int:
    """The most voxel blocks a fragment may hold so that its encoding cannot exceed
    ``max_fragment_bytes`` (a node's ``max_payload_bytes``), compressed or not: what is left
    after its frames' poses and keypoints (every frame a keyframe with ``orb_features``
    keypoints, at worst) and 1 % for the encoding, at :func:`block_wire_bytes` a block.

    Raises ``ValueError`` when not one block fits: those settings could make a fragment that
    no node accepts. With the defaults (64 MiB, 20 frames of 500 keypoints, 16³ blocks) it is
    3,215 blocks; a 7-Scenes fragment holds about 200 (135–199 in the first 300 frames).
    """
    blocks = _room_blocks(params, max_fragment_bytes)
    if blocks < 1:
        raise ValueError(
            f"a fragment of {params.fragment_frames} frames with up to {params.orb_features} keypoints "
            f"each leaves no room for a voxel block under {max_fragment_bytes} bytes: raise "
            "max_payload_bytes, or lower edge.params.fragment_frames or orb_features"
        )
    return int(blocks)


class EdgePipeline:
    """Tracking + local TSDF fusion + fragment packing for one camera.

    With ``max_fragment_bytes`` (the node's ``max_payload_bytes``) a fragment's block budget is
    at most :func:`fragment_block_budget`, so that every fragment it makes can be sent: a
    fragment that would hold more closes early, as at ``fusion.block_count``.
    """

    def __init__(
        self,
        edge_id: str,
        intrinsics: Intrinsics,
        params: EdgeParams | None = None,
        *,
        max_fragment_bytes: int | None = None,
    ) -> None:
        self.edge_id = edge_id
        self.params = params or EdgeParams()
        self.intrinsics = intrinsics
        self.K = intrinsics.matrix()
        self.tracker = FrameToFrameTracker(self.K, self.params.tracking)
        # The fragments' grid settings: the configured ones, with the budget that keeps a
        # fragment under the payload limit where that is the lower.
        self.fusion_params = self.params.fusion
        if max_fragment_bytes is not None:
            budget = fragment_block_budget(self.params, max_fragment_bytes)
            if budget < self.fusion_params.block_count:
                self.fusion_params = self.fusion_params.model_copy(update={"block_count": budget})
        self.volume = FragmentVolume(self.fusion_params)
        self.orb = OrbExtractor(self.params.orb_features, self.params.tracking.depth_max_m)
        self.stats = EdgeStats()
        self.cache = BlockCache(self.params.cache_window_fragments, self.params.cache_send_references)
        self._int_scale: int | None = None
        self._K_int = self.K
        self._open: _OpenFragment | None = None
        self._spare: FragmentVolume | None = None  # the next fragment's (empty) volume
        self._next_seq = 0
        self.T_edge_cam_last = np.eye(4)

    def process(self, frame: RGBDFrame) -> list[Fragment]:
        """Consume one frame; returns the fragments it closed (zero or one)."""
        t0 = time.perf_counter()
        out: list[Fragment] = []
        closing: Callable[[], Fragment] | None = None
        if self._open is not None:
            if len(self._open.indices) >= self.params.fragment_frames:
                closing = self._close_in_background()
            elif self._moved_far(self._open.T_frag_cam[-1]):
                closing = self._close_in_background()
                self.stats.fragments_motion_closed += 1
        try:
            self._track_and_fuse(frame, out)
        finally:
            if closing is not None:
                out.insert(0, closing())  # the earlier fragment first, as if closed in line
        t3 = time.perf_counter()
        self.stats.frame_ms.append((t3 - t0) * 1e3)
        return out

    def _track_and_fuse(self, frame: RGBDFrame, out: list[Fragment]) -> None:
        t_track = time.perf_counter()  # closing a fragment is counted as "pack", not here
        res = self.tracker.track(frame.color, frame.depth_m, frame.index)
        t1 = time.perf_counter()
        self.stats.add_stage("track", (t1 - t_track) * 1e3)
        T_edge_cam = res.T_world_cam
        self.T_edge_cam_last = T_edge_cam
        if self._open is None:
            self._open = _OpenFragment(self._next_seq, T_edge_cam.copy())
            self._next_seq += 1
            res.keyframe = True  # the anchor frame always carries features
        frag = self._open
        T_frag_cam = np.linalg.inv(frag.T_edge_frag) @ T_edge_cam
        frag.indices.append(frame.index)
        frag.timestamps.append(frame.timestamp_s)
        frag.T_frag_cam.append(T_frag_cam)

        if res.ok:
            if self._int_scale is None:
                self._int_scale = downscale_factor(frame.depth_m.shape[1], self.params.integrate_width_px)
                self._K_int = scale_intrinsics(self.K, self._int_scale)
            color, depth = downscale_rgbd(frame.color, frame.depth_m, self._int_scale)
            overlap = None
            if frag.T_frag_ref is not None and frag.depth_ref_m is not None:
                T_ref_cur = np.linalg.inv(frag.T_frag_ref) @ T_frag_cam
                overlap = view_overlap(depth, self._K_int, T_ref_cur, frag.depth_ref_m, step_px=4)
            if res.recovered or select_for_integration(
                self.params, T_frag_cam, frag.T_frag_ref, frag.skipped, overlap
            ):
                if not np.any((depth > 0) & (depth <= self.params.fusion.depth_max_m)):
                    self.stats.frames_no_depth += 1
                try:
                    self.volume.integrate(depth, color, self._K_int, T_frag_cam)
                except BlockBudgetExceededError:
                    # Close by byte budget: this frame starts the next fragment (anchored here).
                    if len(frag.indices) == 1:
                        raise  # one frame alone exceeds the budget: block_count is too small
                    frag.indices.pop()
                    frag.timestamps.pop()
                    frag.T_frag_cam.pop()
                    out.append(self._close(final=False))
                    res.keyframe = True
                    self.stats.fragments_budget_closed += 1
                    frag = self._restart_with(frame, T_edge_cam)
                    T_frag_cam = np.eye(4)
                    self.volume.integrate(depth, color, self._K_int, T_frag_cam)
                frag.T_frag_ref, frag.depth_ref_m, frag.skipped = T_frag_cam, depth, 0
                self.stats.frames_integrated += 1
            else:
                frag.skipped += 1
                self.stats.frames_skipped += 1
        else:
            frag.lost += 1
            self.stats.frames_lost += 1
            depth = frame.depth_m
            if not np.any((depth > 0) & (depth <= self.params.fusion.depth_max_m)):
                self.stats.frames_no_depth += 1  # (why it is lost, most likely)
        t2 = time.perf_counter()
        self.stats.add_stage("integrate", (t2 - t1) * 1e3)

        if res.ok and res.keyframe and self.params.orb_features > 0:
            feats = self.orb.extract(frame.color, frame.depth_m, self.K)
            if len(feats.points_cam):
                pts = feats.points_cam.astype(np.float64) @ T_frag_cam[:3, :3].T + T_frag_cam[:3, 3]
                frag.kp_xyz.append(pts.astype(np.float32))
                frag.kp_desc.append(feats.descriptors)
                frag.kp_frame.append(np.full(len(pts), len(frag.indices) - 1, np.int32))
            self.stats.keyframes += 1
        t3 = time.perf_counter()
        self.stats.add_stage("features", (t3 - t2) * 1e3)
        self.stats.frames += 1
        self.stats.frames_recovered += int(res.recovered)

    def _moved_far(self, T_frag_cam: np.ndarray) -> bool:
        p = self.params
        return bool(
            np.linalg.norm(T_frag_cam[:3, 3]) >= p.fragment_max_translation_m
            or rotation_angle_deg(T_frag_cam) >= p.fragment_max_rotation_deg
        )

    def _restart_with(self, frame: RGBDFrame, T_edge_cam: np.ndarray) -> _OpenFragment:
        """Open a fragment anchored at ``frame`` that already holds it (after an early close)."""
        frag = _OpenFragment(self._next_seq, T_edge_cam.copy())
        self._next_seq += 1
        frag.indices.append(frame.index)
        frag.timestamps.append(frame.timestamp_s)
        frag.T_frag_cam.append(np.eye(4))
        self._open = frag
        return frag

    def finish(self, frames_total: int | None = None) -> Fragment | None:
        """Close the open fragment as the last of this edge's stream.

        ``frames_total`` is the stream's frame count when other nodes processed part of it.
        Returns None when no fragment is open: a fragment needs at least one frame, so the end
        of a stream can only be marked by the node that fuses its last frame (the edge service
        always fuses the last frame itself for this reason; see ``has_open_fragment``).
        """
        if self._open is None:
            return None
        return self._close(final=True, frames_total=frames_total)

    def flush(self) -> Fragment | None:
        """Close the open fragment now (before the work moves to another node)."""
        if self._open is None:
            return None
        return self._close(final=False)

    @property
    def has_open_fragment(self) -> bool:
        """Whether a fragment is open (``finish``/``flush`` would return one)."""
        return self._open is not None

    @property
    def next_seq(self) -> int:
        """The seq the next fragment gets (fragments of one stream are numbered 0, 1, …)."""
        return self._next_seq

    @next_seq.setter
    def next_seq(self, seq: int) -> None:
        if self._open is not None:
            raise RuntimeError("cannot renumber while a fragment is open")
        self._next_seq = int(seq)

    def resume(
        self,
        color: np.ndarray,
        depth_m: np.ndarray,
        T_edge_cam: np.ndarray,
        next_seq: int,
        index: int | None = None,
    ) -> None:
        """Carry on a stream another node processed meanwhile: track from this frame (source
        index ``index``, if known) at this pose, number the next fragment ``next_seq``. Nothing is
        fused from the reference frame."""
        if self._open is not None:
            raise RuntimeError("flush the open fragment before resuming elsewhere")
        self.tracker.reset(color, depth_m, T_edge_cam, index)
        self.T_edge_cam_last = np.asarray(T_edge_cam, np.float64).copy()
        self._next_seq = int(next_seq)

    def start_at(self, T_edge_cam: np.ndarray, next_seq: int) -> None:
        """Go on with a stream whose last frame is gone (a live camera's edge restarted): the
        first frame is posed at ``T_edge_cam`` and fused as usual, into fragment ``next_seq``."""
        if self._open is not None or self.stats.frames:
            raise RuntimeError("start_at is for a pipeline that has processed no frame")
        self.tracker.start_at(T_edge_cam)
        self.T_edge_cam_last = np.asarray(T_edge_cam, np.float64).copy()
        self._next_seq = int(next_seq)

    def _close(self, final: bool, frames_total: int | None = None) -> Fragment:
        """Close the open fragment now, in this thread."""
        frag, vol = self._open, self.volume
        assert frag is not None
        self._open = None
        ft = (frames_total if frames_total is not None else self.stats.frames) if final else None
        return self._account(self._pack(frag, vol, final, ft))

    def _close_in_background(self) -> Callable[[], Fragment]:
        """Start closing the open fragment in a worker thread; returns a join that yields it.

        Why: packing a fragment (gathering ~100 MB of voxels, quantising, hashing for the cache,
        zeroing the grid for reuse) takes tens of milliseconds that would stall the frame that
        triggers it. Open3D's odometry, numpy's copies and hashlib release the GIL, so on two
        cores the pack runs while that frame is tracked. The frame fuses into a second volume;
        ``process`` joins before it returns, so the fragment comes out of the same call, in the
        same order and with the same content as a close in line (the cache and the closed
        volume are touched by the worker alone meanwhile).
        """
        frag, vol = self._open, self.volume
        assert frag is not None
        self._open = None
        self.volume = self._spare if self._spare is not None else FragmentVolume(self.fusion_params)
        self._spare = None
        box: list[object] = []

        cpu_s = [0.0]

        def work() -> None:
            c0 = time.thread_time()
            try:
                box.append(self._pack(frag, vol, False, None))
            except BaseException as e:  # re-raised in the caller's thread by join()
                box.append(e)
            finally:
                cpu_s[0] = time.thread_time() - c0

        th = threading.Thread(target=work, name=f"edgerecon-pack-{frag.seq}", daemon=True)
        th.start()

        def join() -> Fragment:
            th.join()
            self.stats.background_cpu_s += cpu_s[0]
            r = box[0]
            if isinstance(r, BaseException):
                raise r  # (the volume may not have been reset: it is not reused)
            self._spare = vol  # reset by the worker: the next fragment's volume
            assert isinstance(r, _Packed)
            return self._account(r)

        return join

    def _account(self, p: _Packed) -> Fragment:
        """Counters of a packed fragment (main thread only)."""
        self.stats.cache_accesses += p.accesses
        self.stats.cache_hits += p.hits
        self.stats.cache_bytes_saved_raw += p.bytes_saved_raw
        self.stats.fragments += 1
        self.stats.add_stage("pack", p.pack_ms)
        return p.msg

    def _pack(
        self, frag: _OpenFragment, volume: FragmentVolume, final: bool, frames_total: int | None
    ) -> _Packed:
        """The fragment's message from its volume, which is left empty (reset) for reuse."""
        t0 = time.perf_counter()
        blocks = volume.extract_blocks()
        q = quantise(blocks)
        far = np.abs(q.tsdf_q.astype(np.int16)) >= round(self.params.color_band * 127)
        q.color_q[far] = 0
        q.tsdf_q = step_tsdf(q.tsdf_q, self.params.tsdf_step)
        split = self.cache.split(frag.seq, q)
        refs = split.ref_keys.shape[0] > 0
        sent = split.send
        if frag.kp_xyz:
            kp_xyz = np.concatenate(frag.kp_xyz)
            kp_desc = np.concatenate(frag.kp_desc)
            kp_frame = np.concatenate(frag.kp_frame)
        else:
            kp_xyz = np.zeros((0, 3), np.float32)
            kp_desc = np.zeros((0, 32), np.uint8)
            kp_frame = np.zeros((0,), np.int32)
        msg = Fragment(
            edge_id=self.edge_id,
            seq=frag.seq,
            voxel_size_m=blocks.voxel_size_m,
            block_resolution=blocks.block_resolution,
            sdf_trunc_m=blocks.sdf_trunc_m,
            block_keys=sent.keys.astype(np.int32),
            tsdf_q=sent.tsdf_q,
            weight_q=sent.weight_q,
            color_q=sent.color_q,
            T_edge_frag=frag.T_edge_frag,
            frame_indices=np.asarray(frag.indices, np.int64),
            frame_timestamps_s=np.asarray(frag.timestamps, np.float64),
            T_frag_cam=np.stack(frag.T_frag_cam).astype(np.float64),
            keypoints_xyz=kp_xyz,
            descriptors=kp_desc,
            keypoint_frame=kp_frame,
            final=final,
            frames_total=frames_total if final else None,
            tracking_lost_frames=frag.lost,
            created_unix_s=time.time(),
            cached_block_keys=split.ref_keys if refs else None,
            cached_block_src_seq=split.ref_src_seq if refs else None,
            cached_block_src_keys=split.ref_src_keys if refs else None,
        )
        volume.reset()
        return _Packed(msg, len(q.keys), split.hits, split.bytes_saved_raw, (time.perf_counter() - t0) * 1e3)


@dataclass
class _Packed:
    """A packed fragment and the counters its packing produced (applied by the main thread)."""

    msg: Fragment
    accesses: int
    hits: int
    bytes_saved_raw: int
    pack_ms: float
