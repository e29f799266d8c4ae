"""Versioned pydantic-2 message models: what travels between edges, scheduler and cloud.

Each model names its wire schema (``schema_name``, ``schema_version``); the codec writes both into
the envelope, and a receiver refuses what it does not understand instead of guessing. Models
forbid extra fields and non-finite floats so that a sender's bug fails at the sender.

Frames follow the project convention: ``T_a_b`` maps points in frame b to frame a (4×4 float64).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from proto.arrays import ARRAY_ERROR_TYPE, Array
from proto.keys import MAX_SEQ

__all__ = [
    "ID_PATTERN",
    "MESSAGE_TYPES",
    "PLACEMENT_PATTERN",
    "Ack",
    "Decision",
    "Fragment",
    "FrameMeta",
    "FramePacket",
    "Identifier",
    "MeshBlob",
    "MeshUpdate",
    "Message",
    "NodeStatus",
    "OffloadDone",
    "OffloadEnd",
    "Placement",
    "RelayGrant",
    "Role",
    "StreamHead",
    "Telemetry",
    "is_rigid",
]

#: Edge, node and site ids: safe as a single Zenoh key segment and as a file name.
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
#: Where work runs: on the edge itself, in the cloud, on a named peer edge, or in the cloud with
#: the frames carried over a named peer edge's uplink (``cloud-via:<peer>``).
PLACEMENT_PATTERN = r"^(local|cloud|peer:[A-Za-z0-9_-]{1,64}|cloud-via:[A-Za-z0-9_-]{1,64})$"

Identifier = Annotated[str, Field(pattern=ID_PATTERN)]
Placement = Annotated[str, Field(pattern=PLACEMENT_PATTERN)]
Role = Literal["edge", "cloud", "scheduler", "router", "worker"]

# Bounded by MAX_SEQ: seqs and counts are stored as SQLite's signed 64-bit INTEGER, and a
# larger one (msgpack carries up to 2**64 - 1) would fail there, not at decode.
NonNegInt = Annotated[int, Field(ge=0, le=MAX_SEQ)]
PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]

_RIGID_ATOL = 1e-4
_LAST_ROW_ATOL = 1e-9
_JSON_MAX_DEPTH = 32
_MSGPACK_INT_MIN = -(2**63)
_MSGPACK_INT_MAX = 2**64 - 1


def _not_nan(value: float) -> float:
    if math.isnan(value):
        raise ValueError("NaN is not allowed")
    return value


#: A cost may be +inf (an infeasible placement) but never NaN.
Cost = Annotated[float, Field(allow_inf_nan=True), AfterValidator(_not_nan)]


def is_rigid(T: np.ndarray, atol: float = _RIGID_ATOL) -> np.ndarray:
    """Per-matrix rigidity test for a ``(..., 4, 4)`` stack: last row 0 0 0 1, R orthonormal, det +1.

    Returns a boolean array of shape ``T.shape[:-2]``.
    """
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    last_ok = np.all(np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) <= _LAST_ROW_ATOL, axis=-1)
    eye = np.eye(3)
    ortho_ok = np.all(np.abs(np.einsum("...ij,...kj->...ik", R, R) - eye) <= atol, axis=(-2, -1))
    det_ok = np.abs(np.linalg.det(R) - 1.0) <= atol
    return last_ok & ortho_ok & det_ok


# A fragment or camera this far from its edge's origin is a broken pose, not a map (a fragment
# so placed could not be fused: block coordinates run out first at small voxels).
MAX_TRANSLATION_M = 1e5


def _array_mismatch(detail: str) -> PydanticCustomError:
    return PydanticCustomError(ARRAY_ERROR_TYPE, "{detail}", {"detail": detail})


def _not_rigid(detail: str) -> PydanticCustomError:
    return PydanticCustomError("not_rigid", "{detail}", {"detail": detail})


def _array_eq(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
        )
    return bool(a == b)


class Message(BaseModel):
    """Base of every wire message.

    Subclasses set ``schema_name`` ("edgerecon.<ClassName>") and ``schema_version``; bump the
    version on any incompatible field change. Equality compares arrays by dtype, shape and value
    (pydantic's default ``==`` would raise on numpy arrays).
    """

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False)

    schema_name: ClassVar[str] = ""
    schema_version: ClassVar[int] = 0

    def __eq__(self, other: object) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        assert isinstance(other, Message)
        names = type(self).model_fields
        return all(_array_eq(getattr(self, n), getattr(other, n)) for n in names)

    __hash__ = None  # type: ignore[assignment]


class FrameMeta(Message):
    """One RGB-D frame's identity and pinhole intrinsics.

    ``depth_scale`` is raw depth units per metre (5000 for TUM PNGs, 1000 for millimetres).
    """

    schema_name: ClassVar[str] = "edgerecon.FrameMeta"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    index: NonNegInt
    timestamp_s: float
    width: Annotated[int, Field(ge=1, le=8192)]
    height: Annotated[int, Field(ge=1, le=8192)]
    fx: PosFloat
    fy: PosFloat
    cx: float
    cy: float
    depth_scale: PosFloat


_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class FramePacket(Message):
    """A frame offloaded to a peer or the cloud: JPEG colour and 16-bit single-channel PNG depth.

    The PNG header is checked against ``meta`` (size, 16-bit greyscale) so that a receiver never
    fuses a depth image under the wrong intrinsics.
    """

    schema_name: ClassVar[str] = "edgerecon.FramePacket"
    schema_version: ClassVar[int] = 1

    meta: FrameMeta
    color_jpeg: bytes
    depth_png: bytes
    seq: NonNegInt
    final: bool = False
    # An offload session starts with a packet carrying ``fragment_seq_start`` (the seq the
    # receiver gives its first fragment). If it also carries ``T_edge_cam_ref``, that packet is the
    # sender's last tracked frame at that pose: the receiver tracks from it but does not fuse it.
    session: NonNegInt = 0
    fragment_seq_start: NonNegInt | None = None
    T_edge_cam_ref: Annotated[np.ndarray, Array("float64", (4, 4))] | None = None

    @model_validator(mode="after")
    def _check_ref(self) -> FramePacket:
        if self.T_edge_cam_ref is not None:
            if self.fragment_seq_start is None:
                raise ValueError("T_edge_cam_ref only comes on a session's first packet")
            if not is_rigid(self.T_edge_cam_ref):
                raise ValueError("T_edge_cam_ref is not a rigid transform")
        return self

    @model_validator(mode="after")
    def _check_images(self) -> FramePacket:
        if not self.color_jpeg.startswith(_JPEG_MAGIC):
            raise ValueError("color_jpeg is not a JPEG (missing FF D8 FF signature)")
        png = self.depth_png
        if len(png) < 26 or not png.startswith(_PNG_MAGIC) or png[12:16] != b"IHDR":
            raise ValueError("depth_png is not a PNG (missing signature or IHDR chunk)")
        width = int.from_bytes(png[16:20], "big")
        height = int.from_bytes(png[20:24], "big")
        bit_depth, colour_type = png[24], png[25]
        if bit_depth != 16 or colour_type != 0:
            raise ValueError(
                f"depth_png must be 16-bit greyscale, got bit depth {bit_depth}, colour type {colour_type}"
            )
        if (width, height) != (self.meta.width, self.meta.height):
            raise ValueError(
                f"depth_png is {width}x{height} but meta says {self.meta.width}x{self.meta.height}"
            )
        return self


class OffloadEnd(Message):
    """The end of an offload session (sender to receiver, on the frames key)."""

    schema_name: ClassVar[str] = "edgerecon.OffloadEnd"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    session: NonNegInt
    frames_sent: NonNegInt
    end_of_stream: bool = False
    frames_total: NonNegInt | None = None


class OffloadDone(Message):
    """The receiver's answer to ``OffloadEnd`` (on the edge's ack key): where the sender resumes."""

    schema_name: ClassVar[str] = "edgerecon.OffloadDone"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    session: NonNegInt
    next_fragment_seq: NonNegInt
    frames_processed: NonNegInt
    frames_lost: NonNegInt
    # The session's packets taken in, in an unbroken run from packet 0 (None: all that were
    # sent, from a sender that does not say). The origin re-processes the others itself.
    packets_processed: NonNegInt | None = None
    T_edge_cam_last: Annotated[np.ndarray, Array("float64", (4, 4))] | None = None


class StreamHead(Message):
    """The cloud's answer to an edge that starts (again): how far its stream is stored.

    Fragments ``0 .. next_seq - 1`` are stored in an unbroken run; the last of them ends with
    frame ``last_frame_index`` at ``T_edge_cam_last`` (the edge's own frame), and ``final`` says
    that the stream's end is among them. A restarted edge resumes after that frame instead of
    making its stream again from frame 0 (which a placement that differs this time would cut
    into other fragments under the same numbers).
    """

    schema_name: ClassVar[str] = "edgerecon.StreamHead"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    next_seq: NonNegInt
    last_frame_index: NonNegInt | None = None
    T_edge_cam_last: Annotated[np.ndarray, Array("float64", (4, 4))] | None = None
    final: bool = False
    # The newest stored fragment, past any hole in that run (a camera's edge started again numbers
    # on after it: its new frames are none of the stored ones): its seq, and its last frame's
    # index, timestamp and pose. None where nothing is stored (or from an older cloud).
    max_seq: NonNegInt | None = None
    max_frame_index: NonNegInt | None = None
    max_timestamp_s: float | None = None
    T_edge_cam_max: Annotated[np.ndarray, Array("float64", (4, 4))] | None = None

    @model_validator(mode="after")
    def _head_complete(self) -> StreamHead:
        if self.next_seq > 0 and (self.last_frame_index is None or self.T_edge_cam_last is None):
            raise PydanticCustomError(
                "stream_head", "a stored stream (next_seq > 0) needs last_frame_index and T_edge_cam_last"
            )
        return self


class OffloadProgress(Message):
    """A serving node's note that one fragment of an offload session was handed on.

    ``fragment_seq`` holds exactly the session's packets with ``seq < packets_before`` that were
    not in an earlier fragment, and ``T_edge_cam_last`` is the pose (origin edge's frame) of
    packet ``packets_before − 1``: the point from which the origin resumes if this node goes
    away.
    """

    schema_name: ClassVar[str] = "edgerecon.OffloadProgress"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    session: NonNegInt
    fragment_seq: NonNegInt
    packets_before: NonNegInt
    T_edge_cam_last: Annotated[np.ndarray, Array("float64", (4, 4))]


class Fragment(Message):
    """An edge's closed TSDF submap with the poses and features the cloud needs to place it.

    Voxel blocks (N of them, R = ``block_resolution`` voxels a side) are quantised:
    ``tsdf_q`` = round(tsdf / sdf_trunc_m clipped to [-1, 1] × 127) as int8, ``weight_q`` and
    ``color_q`` (RGB) as uint8. ``block_keys`` are integer block coordinates in the fragment frame.
    ``T_edge_frag`` places the fragment frame in the edge's odometry frame; ``T_frag_cam[i]`` is
    frame i's camera pose in the fragment frame, for ``frame_indices[i]`` (strictly increasing,
    the edge's frame counter) at ``frame_timestamps_s[i]``. Keypoints are 3-D points in the
    fragment frame with 32-byte ORB descriptors; ``keypoint_frame[k]`` is the position (0..F-1)
    in the frame arrays of the frame that observed keypoint k.
    """

    schema_name: ClassVar[str] = "edgerecon.Fragment"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    seq: NonNegInt
    voxel_size_m: PosFloat
    block_resolution: Annotated[int, Field(ge=4, le=64)]
    sdf_trunc_m: PosFloat
    block_keys: Annotated[np.ndarray, Array("int32", (None, 3))]
    tsdf_q: Annotated[np.ndarray, Array("int8", (None, None, None, None))]
    weight_q: Annotated[np.ndarray, Array("uint8", (None, None, None, None))]
    color_q: Annotated[np.ndarray, Array("uint8", (None, None, None, None, 3))]
    T_edge_frag: Annotated[np.ndarray, Array("float64", (4, 4))]
    frame_indices: Annotated[np.ndarray, Array("int64", (None,))]
    frame_timestamps_s: Annotated[np.ndarray, Array("float64", (None,))]
    T_frag_cam: Annotated[np.ndarray, Array("float64", (None, 4, 4))]
    keypoints_xyz: Annotated[np.ndarray, Array("float32", (None, 3))]
    descriptors: Annotated[np.ndarray, Array("uint8", (None, 32))]
    keypoint_frame: Annotated[np.ndarray, Array("int32", (None,))]
    final: bool = False
    frames_total: NonNegInt | None = None
    tracking_lost_frames: NonNegInt = 0
    created_unix_s: NonNegFloat
    # Delta updates (edge_node/cache.py): blocks of this fragment whose quantised content an
    # earlier fragment of this edge already carried. Block ``cached_block_keys[i]`` (a key in
    # this fragment) equals block ``cached_block_src_keys[i]`` of fragment
    # ``cached_block_src_seq[i]`` (< seq); rebuild with ``edge_node.cache.resolve_cached_blocks``.
    # All three absent, or all present with the same length.
    cached_block_keys: Annotated[np.ndarray, Array("int32", (None, 3))] | None = None
    cached_block_src_seq: Annotated[np.ndarray, Array("int32", (None,))] | None = None
    cached_block_src_keys: Annotated[np.ndarray, Array("int32", (None, 3))] | None = None

    @model_validator(mode="after")
    def _check_consistency(self) -> Fragment:
        cached = (self.cached_block_keys, self.cached_block_src_seq, self.cached_block_src_keys)
        if any(c is not None for c in cached):
            if any(c is None for c in cached):
                raise _array_mismatch("cached_block_keys, _src_seq and _src_keys go together")
            m = self.cached_block_keys.shape[0]
            if self.cached_block_src_seq.shape[0] != m or self.cached_block_src_keys.shape[0] != m:
                raise _array_mismatch("cached_block_keys, _src_seq and _src_keys differ in length")
            if m and (self.cached_block_src_seq.min() < 0 or self.cached_block_src_seq.max() >= self.seq):
                raise _array_mismatch("cached_block_src_seq must name earlier fragments (0..seq-1)")
            both = np.concatenate([self.block_keys, self.cached_block_keys])
            if m and np.unique(both, axis=0).shape[0] != both.shape[0]:
                raise _array_mismatch("cached_block_keys repeat a key of block_keys or of themselves")
        R = self.block_resolution
        n = self.block_keys.shape[0]
        for name in ("tsdf_q", "weight_q", "color_q"):
            arr = getattr(self, name)
            if arr.shape[0] != n:
                raise _array_mismatch(f"{name} has {arr.shape[0]} blocks but block_keys has {n}")
            if arr.shape[1:4] != (R, R, R):
                raise _array_mismatch(
                    f"{name} blocks are {arr.shape[1:4]} voxels but block_resolution is {R}"
                )
        if n > 1 and np.unique(self.block_keys, axis=0).shape[0] != n:
            raise _array_mismatch("block_keys contains duplicate blocks")

        f = self.frame_indices.shape[0]
        if f < 1:
            raise _array_mismatch("a fragment needs at least one frame (frame_indices is empty)")
        for name in ("frame_timestamps_s", "T_frag_cam"):
            got = getattr(self, name).shape[0]
            if got != f:
                raise _array_mismatch(f"{name} has {got} frames but frame_indices has {f}")
        if self.frame_indices[0] < 0 or (f > 1 and not np.all(np.diff(self.frame_indices) > 0)):
            raise _array_mismatch("frame_indices must be non-negative and strictly increasing")

        k = self.keypoints_xyz.shape[0]
        for name in ("descriptors", "keypoint_frame"):
            got = getattr(self, name).shape[0]
            if got != k:
                raise _array_mismatch(f"{name} has {got} keypoints but keypoints_xyz has {k}")
        if k and (self.keypoint_frame.min() < 0 or self.keypoint_frame.max() >= f):
            raise _array_mismatch(f"keypoint_frame values must index the {f} frames (0..{f - 1})")

        if not bool(is_rigid(self.T_edge_frag)):
            raise _not_rigid("T_edge_frag is not a rigid transform")
        rigid = is_rigid(self.T_frag_cam)
        if not rigid.all():
            bad = np.flatnonzero(~rigid)
            raise _not_rigid(f"T_frag_cam is not rigid at frame positions {bad[:8].tolist()}")
        for name in ("T_edge_frag", "T_frag_cam"):
            far = float(np.abs(getattr(self, name)[..., :3, 3]).max())
            if far > MAX_TRANSLATION_M:
                raise _not_rigid(f"{name} translates by {far:.3g} m, beyond {MAX_TRANSLATION_M:g} m")
        if self.sdf_trunc_m < self.voxel_size_m:
            raise ValueError(
                f"sdf_trunc_m ({self.sdf_trunc_m}) must be at least one voxel ({self.voxel_size_m})"
            )

        if self.frames_total is not None and not self.final:
            raise ValueError("frames_total is only set on the final fragment (final=True)")
        return self


class Telemetry(Message):
    """A node's periodic load report, the scheduler's input."""

    schema_name: ClassVar[str] = "edgerecon.Telemetry"
    schema_version: ClassVar[int] = 1

    node_id: Identifier
    role: Role
    profile: str
    unix_s: NonNegFloat
    cpu_load: Annotated[float, Field(ge=0, le=64)]
    queue_depth: NonNegInt
    frames_behind: NonNegInt
    exec_ms: dict[str, NonNegFloat]
    link_rate_bps: NonNegFloat | None = None
    rtt_ms: NonNegFloat | None = None  # fragment to acknowledgement, the median of the last 10
    battery_pct: Annotated[float, Field(ge=0, le=100)] | None = None
    bytes_sent: NonNegInt
    frames_done: NonNegInt
    placement: Placement = "local"
    fps_target: PosFloat | None = None
    offload_frame_bytes: NonNegFloat | None = None  # measured JPEG+PNG size of one frame
    fragment_bytes_per_frame: NonNegFloat | None = None  # measured, while fusing locally
    frames_left: NonNegInt | None = None  # own frames still to come (a peer's own load)
    lan_rate_bps: NonNegFloat | None = None  # measured rate to peer edges (local network)
    frame_px: Annotated[int, Field(gt=0)] | None = None  # its camera's pixels a frame (width × height)
    router_rtt_ms: NonNegFloat | None = None  # the kernel's smoothed round trip to its router (TCP)


class Decision(Message):
    """The scheduler's placement for an edge's next work, with the costs it compared."""

    schema_name: ClassVar[str] = "edgerecon.Decision"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    placement: Placement
    seq: NonNegInt
    unix_s: NonNegFloat
    reason: str
    costs: dict[str, Cost]
    dvfs_level: NonNegInt | None
    frequency_hz: PosFloat | None


class Ack(Message):
    """The cloud's answer to a fragment: stored durably, already held, or refused (with why)."""

    schema_name: ClassVar[str] = "edgerecon.Ack"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    seq: NonNegInt
    status: Literal["stored", "duplicate", "rejected"]
    reason: str = ""


class RelayGrant(Message):
    """An edge's word on which peer may relay its stream to the cloud: ``kind`` "fragments"
    (``peer:<relay>``: the fragments the peer fuses from its frames, seqs ``seq_start`` up to
    ``seq_end``, exclusive, None: open) or "frames" (``cloud-via:<relay>``: its frames) of
    offload session ``session``; ``relay`` None: no peer may.

    Put by the edge on its own ``edge/<edge>/relay-grant``, which (access control on) no other
    node may put: a relayed fragment or frame is taken in by the cloud only from the peer its
    origin named. The edge puts it before its session's first frame and again every telemetry
    interval while the session lasts (a restarted cloud holds no grant). When a peer session
    ends, or falls back, the grant is cut to the seqs the peer made and kept (refreshed) until
    the cloud has stored them all (the peer re-sends them; nobody else has them); then, and when
    a cloud-via session ends, ``relay`` None (a late relay of the old session is refused).
    """

    schema_name: ClassVar[str] = "edgerecon.RelayGrant"
    schema_version: ClassVar[int] = 1

    edge_id: Identifier
    relay: Identifier | None
    session: NonNegInt
    seq_start: NonNegInt
    seq_end: NonNegInt | None = None
    kind: Literal["fragments", "frames"] = "fragments"


class MeshUpdate(Message):
    """Event published after each global fusion: the mesh's size and extent (not its bytes)."""

    schema_name: ClassVar[str] = "edgerecon.MeshUpdate"
    schema_version: ClassVar[int] = 1

    seq: NonNegInt
    unix_s: NonNegFloat
    vertices: NonNegInt
    triangles: NonNegInt
    fragments_fused: NonNegInt
    edges_joined: list[Identifier]
    bounds_min_m: tuple[float, float, float]
    bounds_max_m: tuple[float, float, float]
    ply_bytes: NonNegInt

    @model_validator(mode="after")
    def _check_bounds(self) -> MeshUpdate:
        if any(lo > hi for lo, hi in zip(self.bounds_min_m, self.bounds_max_m, strict=True)):
            raise ValueError(f"bounds_min_m {self.bounds_min_m} exceeds bounds_max_m {self.bounds_max_m}")
        return self


class MeshBlob(Message):
    """The latest mesh as PLY bytes (answer of the mesh queryable)."""

    schema_name: ClassVar[str] = "edgerecon.MeshBlob"
    schema_version: ClassVar[int] = 1

    seq: NonNegInt
    unix_s: NonNegFloat
    ply: bytes


def _json_like(value: Any, path: str, depth: int) -> Any:
    """Normalise a JSON-like value (tuples -> lists, numpy scalars -> Python) or raise."""
    if depth > _JSON_MAX_DEPTH:
        raise ValueError(f"{path}: nested deeper than {_JSON_MAX_DEPTH} levels")
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, np.generic) and value.dtype.kind in "biuf":
        value = value.item()
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        if not _MSGPACK_INT_MIN <= value <= _MSGPACK_INT_MAX:
            raise ValueError(f"{path}: integer {value} does not fit in 64 bits")
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{path}: non-finite float {value}")
        return float(value)
    if isinstance(value, list | tuple):
        return [_json_like(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(value)]
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{path}: dict key {k!r} is not a str")
            out[k] = _json_like(v, f"{path}.{k}", depth + 1)
        return out
    raise ValueError(f"{path}: {type(value).__name__} is not JSON-like (str/int/float/bool/None/list/dict)")


class NodeStatus(Message):
    """A node's state and free-form stats (answer of its status queryable).

    ``stats`` holds JSON-like values only, so it can be shown by any tool and serialised as JSON.
    """

    schema_name: ClassVar[str] = "edgerecon.NodeStatus"
    schema_version: ClassVar[int] = 1

    node_id: Identifier
    role: Role
    state: Literal["starting", "running", "draining", "done", "error"]
    unix_s: NonNegFloat
    stats: dict[str, Any]

    @field_validator("stats", mode="after")
    @classmethod
    def _check_stats(cls, value: dict[str, Any]) -> dict[str, Any]:
        return _json_like(value, "stats", 0)


#: schema name -> model class, for dispatch on receipt.
MESSAGE_TYPES: dict[str, type[Message]] = {
    m.schema_name: m
    for m in (
        FrameMeta,
        FramePacket,
        OffloadEnd,
        OffloadDone,
        Fragment,
        Telemetry,
        Decision,
        Ack,
        MeshUpdate,
        MeshBlob,
        NodeStatus,
        StreamHead,
        RelayGrant,
    )
}
