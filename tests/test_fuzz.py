"""Property tests of every decoder the services use: ``proto.decode(data, T)`` per message type.

Services decode whatever arrives on a key they subscribe to, so a payload from a buggy or hostile
sender must fail with a ``ProtoError`` (which they turn into a rejected ``Ack`` or a log line),
never with a raw msgpack/zstd/numpy/pydantic exception that would kill a callback thread. Each
property runs against each of the eight wire types with structure-aware inputs: valid messages
drawn by hypothesis, byte-level mutations of their encodings, field-level replacements with
hostile values (NaN, ±inf, huge or negative ints, wrong types, absurd or inconsistent arrays),
and envelopes with a wrong schema or version. Whatever does decode must be a valid message: it
re-encodes, and decodes again to the same value.

Budget: about 11,800 generated payloads in well under a minute (``test_budget`` checks the count).
"""

from __future__ import annotations

import contextlib
import copy
import math
import random
from collections import Counter
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from proto import (
    Ack,
    Decision,
    Fragment,
    FrameMeta,
    FramePacket,
    MeshBlob,
    MeshUpdate,
    Message,
    NodeStatus,
    OffloadDone,
    OffloadEnd,
    OffloadProgress,
    ProtoError,
    RelayGrant,
    SchemaMismatch,
    StreamHead,
    Telemetry,
    VersionMismatch,
    decode,
    encode,
    peek_schema,
)
from proto.codec import ARRAY_EXT_CODE

TYPES: tuple[type[Message], ...] = (
    Fragment,
    FramePacket,
    Telemetry,
    Decision,
    Ack,
    MeshUpdate,
    MeshBlob,
    NodeStatus,
    OffloadEnd,
    OffloadDone,
    OffloadProgress,
    StreamHead,
    RelayGrant,
)
#: Hypothesis examples per property (and per type, but for the envelope property).
EXAMPLES = {"round_trip": 100, "bytes": 250, "fields": 300, "envelope": 600}
BYTES_PER_EXAMPLE = 4
#: Payloads the properties generate in all.
PLANNED = (EXAMPLES["round_trip"] + EXAMPLES["bytes"] * BYTES_PER_EXAMPLE + EXAMPLES["fields"]) * len(
    TYPES
) + EXAMPLES["envelope"]
SEEN: Counter[str] = Counter()


def fuzz(n: int) -> settings:
    return settings(
        max_examples=n,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


# -------------------------------------------------------------------------------- valid messages

ids = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
placements = st.sampled_from(["local", "cloud"]) | ids.map(lambda s: f"peer:{s}")
nonneg = st.integers(min_value=0, max_value=2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
nonneg_f = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
pos_f = st.floats(min_value=1e-300, allow_nan=False, allow_infinity=False)
roles = st.sampled_from(["edge", "cloud", "scheduler", "router", "worker"])
text = st.text(max_size=24)


def rigid(theta: float, axis: int, t: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    T = np.eye(4)
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    T[:3, 3] = t
    return T


poses = st.builds(
    rigid,
    st.floats(-math.pi, math.pi),
    st.integers(0, 2),
    st.tuples(*[st.floats(-100, 100)] * 3),
)


@st.composite
def fragments(draw: st.DrawFn) -> Fragment:
    n_blocks = draw(st.integers(0, 3))
    res = draw(st.sampled_from([4, 5, 8]))
    n_frames = draw(st.integers(1, 3))
    n_kp = draw(st.integers(0, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    shape = (n_blocks, res, res, res)
    keys = rng.choice(1000, size=n_blocks, replace=False)
    block_keys = np.stack([keys, -keys, keys % 7], axis=1).astype(np.int32)
    final = draw(st.booleans())
    voxel_m = draw(pos_f)
    return Fragment(
        edge_id=draw(ids),
        seq=draw(nonneg),
        voxel_size_m=voxel_m,
        block_resolution=res,
        sdf_trunc_m=draw(st.floats(min_value=voxel_m, allow_nan=False, allow_infinity=False)),
        block_keys=block_keys.reshape(n_blocks, 3),
        tsdf_q=rng.integers(-127, 128, shape).astype(np.int8),
        weight_q=rng.integers(0, 256, shape).astype(np.uint8),
        color_q=rng.integers(0, 256, (*shape, 3)).astype(np.uint8),
        T_edge_frag=draw(poses),
        frame_indices=np.cumsum(rng.integers(1, 5, n_frames)).astype(np.int64),
        frame_timestamps_s=rng.uniform(0, 1e9, n_frames),
        T_frag_cam=np.stack([draw(poses) for _ in range(n_frames)]),
        keypoints_xyz=rng.normal(size=(n_kp, 3)).astype(np.float32),
        descriptors=rng.integers(0, 256, (n_kp, 32)).astype(np.uint8),
        keypoint_frame=rng.integers(0, n_frames, n_kp).astype(np.int32),
        final=final,
        frames_total=draw(st.none() | nonneg) if final else None,
        tracking_lost_frames=draw(nonneg),
        created_unix_s=draw(nonneg_f),
    )


def _images(width: int, height: int) -> tuple[bytes, bytes]:
    rng = np.random.default_rng(width * 1000 + height)
    ok1, jpg = cv2.imencode(".jpg", rng.integers(0, 256, (height, width, 3)).astype(np.uint8))
    ok2, png = cv2.imencode(".png", rng.integers(0, 65535, (height, width)).astype(np.uint16))
    assert ok1 and ok2
    return jpg.tobytes(), png.tobytes()


_IMAGES = {wh: _images(*wh) for wh in [(1, 1), (8, 6), (16, 12), (33, 7)]}


@st.composite
def frame_packets(draw: st.DrawFn) -> FramePacket:
    (w, h), (jpg, png) = draw(st.sampled_from(sorted(_IMAGES.items())))
    meta = FrameMeta(
        edge_id=draw(ids),
        index=draw(nonneg),
        timestamp_s=draw(finite),
        width=w,
        height=h,
        fx=draw(pos_f),
        fy=draw(pos_f),
        cx=draw(finite),
        cy=draw(finite),
        depth_scale=draw(pos_f),
    )
    return FramePacket(meta=meta, color_jpeg=jpg, depth_png=png, seq=draw(nonneg), final=draw(st.booleans()))


telemetries = st.builds(
    Telemetry,
    node_id=ids,
    role=roles,
    profile=text,
    unix_s=nonneg_f,
    cpu_load=st.floats(0, 64),
    queue_depth=nonneg,
    frames_behind=nonneg,
    exec_ms=st.dictionaries(text, nonneg_f, max_size=4),
    link_rate_bps=st.none() | nonneg_f,
    rtt_ms=st.none() | nonneg_f,
    battery_pct=st.none() | st.floats(0, 100),
    bytes_sent=nonneg,
    frames_done=nonneg,
    placement=placements,
    fps_target=st.none() | pos_f,
    offload_frame_bytes=st.none() | nonneg_f,
)
decisions = st.builds(
    Decision,
    edge_id=ids,
    placement=placements,
    seq=nonneg,
    unix_s=nonneg_f,
    reason=text,
    costs=st.dictionaries(text, st.floats(allow_nan=False), max_size=4),  # +inf: infeasible
    dvfs_level=st.none() | nonneg,
    frequency_hz=st.none() | pos_f,
)
acks = st.builds(
    Ack, edge_id=ids, seq=nonneg, status=st.sampled_from(["stored", "duplicate", "rejected"]), reason=text
)


@st.composite
def mesh_updates(draw: st.DrawFn) -> MeshUpdate:
    lo = draw(st.tuples(*[st.floats(-1e6, 1e6)] * 3))
    ext = draw(st.tuples(*[st.floats(0, 1e6)] * 3))
    return MeshUpdate(
        seq=draw(nonneg),
        unix_s=draw(nonneg_f),
        vertices=draw(nonneg),
        triangles=draw(nonneg),
        fragments_fused=draw(nonneg),
        edges_joined=draw(st.lists(ids, max_size=4)),
        bounds_min_m=lo,
        bounds_max_m=tuple(a + b for a, b in zip(lo, ext, strict=True)),
        ply_bytes=draw(nonneg),
    )


mesh_blobs = st.builds(MeshBlob, seq=nonneg, unix_s=nonneg_f, ply=st.binary(max_size=200))
json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | finite | text,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(text, inner, max_size=4),
    max_leaves=12,
)
node_statuses = st.builds(
    NodeStatus,
    node_id=ids,
    role=roles,
    state=st.sampled_from(["starting", "running", "draining", "done", "error"]),
    unix_s=nonneg_f,
    stats=st.dictionaries(text, json_like, max_size=5),
)

offload_ends = st.builds(
    OffloadEnd,
    edge_id=ids,
    session=nonneg,
    frames_sent=nonneg,
    end_of_stream=st.booleans(),
    frames_total=st.none() | nonneg,
)
offload_dones = st.builds(
    OffloadDone,
    edge_id=ids,
    session=nonneg,
    next_fragment_seq=nonneg,
    frames_processed=nonneg,
    frames_lost=nonneg,
    packets_processed=st.none() | nonneg,
    T_edge_cam_last=st.none() | poses,
)
offload_progress = st.builds(
    OffloadProgress,
    edge_id=ids,
    session=nonneg,
    fragment_seq=nonneg,
    packets_before=nonneg,
    T_edge_cam_last=poses,
)

stream_heads = st.one_of(
    st.builds(StreamHead, edge_id=ids, next_seq=st.just(0)),
    st.builds(
        StreamHead,
        edge_id=ids,
        next_seq=st.integers(1, 10**6),
        last_frame_index=nonneg,
        T_edge_cam_last=poses,
        final=st.booleans(),
    ),
)

relay_grants = st.builds(
    RelayGrant,
    edge_id=ids,
    relay=st.none() | ids,
    session=nonneg,
    seq_start=nonneg,
    seq_end=st.none() | nonneg,
    kind=st.sampled_from(["fragments", "frames"]),
)

MESSAGES: dict[type[Message], st.SearchStrategy[Message]] = {
    Fragment: fragments(),
    FramePacket: frame_packets(),
    Telemetry: telemetries,
    Decision: decisions,
    Ack: acks,
    MeshUpdate: mesh_updates(),
    MeshBlob: mesh_blobs,
    NodeStatus: node_statuses,
    OffloadEnd: offload_ends,
    OffloadDone: offload_dones,
    OffloadProgress: offload_progress,
    StreamHead: stream_heads,
    RelayGrant: relay_grants,
}
assert set(MESSAGES) == set(TYPES)


# ------------------------------------------------------------------- a pool of seeded messages


def _rng_id(rng: np.random.Generator) -> str:
    alphabet = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-"
    return "".join(rng.choice(list(alphabet), size=int(rng.integers(1, 65))))


def _rng_pose(rng: np.random.Generator) -> np.ndarray:
    return rigid(float(rng.uniform(-math.pi, math.pi)), int(rng.integers(0, 3)), tuple(rng.uniform(-5, 5, 3)))


def _maybe(rng: np.random.Generator, value: Any) -> Any:
    return value if rng.random() < 0.7 else None


def random_message(cls: type[Message], rng: np.random.Generator) -> Message:
    """A valid ``cls`` drawn from ``rng``: the cheap seeds that the mutation properties start from
    (drawing whole messages through hypothesis costs more than decoding them)."""
    t = float(rng.uniform(0, 2e9))
    if cls is Fragment:
        n, res, f, k = (
            int(rng.integers(0, 4)),
            int(rng.choice([4, 5, 8])),
            int(rng.integers(1, 4)),
            int(rng.integers(0, 5)),
        )
        shape = (n, res, res, res)
        keys = rng.choice(1000, size=n, replace=False)
        return Fragment(
            edge_id=_rng_id(rng),
            seq=int(rng.integers(0, 2**62)),
            voxel_size_m=0.02,
            block_resolution=res,
            sdf_trunc_m=0.08,
            block_keys=np.stack([keys, -keys, keys % 7], axis=1).astype(np.int32).reshape(n, 3),
            tsdf_q=rng.integers(-127, 128, shape).astype(np.int8),
            weight_q=rng.integers(0, 256, shape).astype(np.uint8),
            color_q=rng.integers(0, 256, (*shape, 3)).astype(np.uint8),
            T_edge_frag=_rng_pose(rng),
            frame_indices=np.cumsum(rng.integers(1, 5, f)).astype(np.int64),
            frame_timestamps_s=rng.uniform(0, 1e9, f),
            T_frag_cam=np.stack([_rng_pose(rng) for _ in range(f)]),
            keypoints_xyz=rng.normal(size=(k, 3)).astype(np.float32),
            descriptors=rng.integers(0, 256, (k, 32)).astype(np.uint8),
            keypoint_frame=rng.integers(0, f, k).astype(np.int32),
            final=bool(k % 2),
            frames_total=int(rng.integers(1, 500)) if k % 2 else None,
            created_unix_s=t,
        )
    if cls is FramePacket:
        (w, h), (jpg, png) = sorted(_IMAGES.items())[int(rng.integers(0, len(_IMAGES)))]
        meta = FrameMeta(
            edge_id=_rng_id(rng),
            index=int(rng.integers(0, 10**6)),
            timestamp_s=t,
            width=w,
            height=h,
            fx=float(rng.uniform(1, 600)),
            fy=float(rng.uniform(1, 600)),
            cx=w / 2,
            cy=h / 2,
            depth_scale=5000.0,
        )
        return FramePacket(meta=meta, color_jpeg=jpg, depth_png=png, seq=int(rng.integers(0, 10**6)))
    if cls is OffloadEnd:
        return OffloadEnd(
            edge_id=_rng_id(rng),
            session=int(rng.integers(0, 10**6)),
            frames_sent=int(rng.integers(0, 10**6)),
            end_of_stream=bool(rng.integers(0, 2)),
            frames_total=_maybe(rng, int(rng.integers(0, 10**6))),
        )
    if cls is OffloadDone:
        return OffloadDone(
            edge_id=_rng_id(rng),
            session=int(rng.integers(0, 10**6)),
            next_fragment_seq=int(rng.integers(0, 10**6)),
            frames_processed=int(rng.integers(0, 10**6)),
            frames_lost=int(rng.integers(0, 99)),
            packets_processed=_maybe(rng, int(rng.integers(0, 10**6))),
            T_edge_cam_last=_maybe(rng, _rng_pose(rng)),
        )
    if cls is OffloadProgress:
        return OffloadProgress(
            edge_id=_rng_id(rng),
            session=int(rng.integers(0, 10**6)),
            fragment_seq=int(rng.integers(0, 10**6)),
            packets_before=int(rng.integers(0, 10**6)),
            T_edge_cam_last=_rng_pose(rng),
        )
    if cls is StreamHead:
        n = int(rng.integers(0, 10**6))
        return StreamHead(
            edge_id=_rng_id(rng),
            next_seq=n,
            last_frame_index=int(rng.integers(0, 10**6)) if n else None,
            T_edge_cam_last=_rng_pose(rng) if n else None,
            final=bool(n) and bool(rng.integers(0, 2)),
        )
    if cls is RelayGrant:
        return RelayGrant(
            edge_id=_rng_id(rng),
            relay=_maybe(rng, _rng_id(rng)),
            session=int(rng.integers(0, 10**6)),
            seq_start=int(rng.integers(0, 10**6)),
            seq_end=_maybe(rng, int(rng.integers(0, 10**6))),
            kind=str(rng.choice(["fragments", "frames"])),
        )
    if cls is Telemetry:
        return Telemetry(
            node_id=_rng_id(rng),
            role=str(rng.choice(["edge", "cloud", "scheduler"])),
            profile="bench-host",
            unix_s=t,
            cpu_load=float(rng.uniform(0, 64)),
            queue_depth=int(rng.integers(0, 9)),
            frames_behind=int(rng.integers(0, 9)),
            exec_ms={"frame": float(rng.uniform(0, 99)), "odometry": 3.5},
            link_rate_bps=_maybe(rng, float(rng.uniform(0, 1e9))),
            rtt_ms=_maybe(rng, 4.0),
            battery_pct=_maybe(rng, float(rng.uniform(0, 100))),
            bytes_sent=int(rng.integers(0, 2**62)),
            frames_done=int(rng.integers(0, 10**5)),
            placement=str(rng.choice(["local", "cloud", "peer:e1"])),
            fps_target=_maybe(rng, 30.0),
            offload_frame_bytes=_maybe(rng, 51234.0),
        )
    if cls is Decision:
        return Decision(
            edge_id=_rng_id(rng),
            placement="cloud",
            seq=int(rng.integers(0, 10**9)),
            unix_s=t,
            reason="link fast",
            costs={"local": float(rng.uniform(0, 9)), "cloud": 1.0, "peer:e2": math.inf},
            dvfs_level=_maybe(rng, int(rng.integers(0, 8))),
            frequency_hz=_maybe(rng, 1.2e9),
        )
    if cls is Ack:
        status = str(rng.choice(["stored", "duplicate", "rejected"]))
        return Ack(edge_id=_rng_id(rng), seq=int(rng.integers(0, 10**9)), status=status, reason=status[:3])
    if cls is MeshUpdate:
        lo = rng.uniform(-9, 0, 3)
        return MeshUpdate(
            seq=int(rng.integers(0, 10**6)),
            unix_s=t,
            vertices=int(rng.integers(0, 10**7)),
            triangles=int(rng.integers(0, 10**7)),
            fragments_fused=int(rng.integers(0, 999)),
            edges_joined=[_rng_id(rng) for _ in range(int(rng.integers(0, 4)))],
            bounds_min_m=tuple(lo),
            bounds_max_m=tuple(lo + rng.uniform(0, 9, 3)),
            ply_bytes=int(rng.integers(0, 10**8)),
        )
    if cls is MeshBlob:
        return MeshBlob(seq=int(rng.integers(0, 10**6)), unix_s=t, ply=rng.bytes(int(rng.integers(0, 300))))
    assert cls is NodeStatus
    return NodeStatus(
        node_id=_rng_id(rng),
        role="cloud",
        state="running",
        unix_s=t,
        stats={
            "fps": float(rng.uniform(0, 60)),
            "ok": True,
            "last": None,
            "edges": {"e0": {"joined": True, "n": [1, 2]}},
        },
    )


def _pool(cls: type[Message], n: int = 16) -> list[bytes]:
    rng = np.random.default_rng(sum(map(ord, cls.__name__)))
    thresholds = [None, 0, 4096]
    return [encode(random_message(cls, rng), compress_threshold_bytes=thresholds[i % 3]) for i in range(n)]


POOL: dict[type[Message], list[bytes]] = {cls: _pool(cls) for cls in TYPES}


# ------------------------------------------------------------------------------ hostile payloads


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack_raw(data: bytes) -> Any:
    """Unpack keeping array extensions opaque, so that they can be forged."""
    return msgpack.unpackb(data, raw=False, ext_hook=lambda code, d: msgpack.ExtType(code, d))


def array_ext(wire: Any, shape: Any, data: bytes, flags: Any = 0) -> msgpack.ExtType:
    return msgpack.ExtType(ARRAY_EXT_CODE, pack([wire, shape, flags]) + data)


_dims = st.integers(0, 4) | st.sampled_from([-1, 2**31, 2**40, 2**63 - 1, 64_000_001])
_wires = st.sampled_from(["|i1", "|u1", "<i4", "<i8", "<f4", "<f8", "|b1", ">f8", "<f2", "|O", "<c16", ""])


@st.composite
def hostile_arrays(draw: st.DrawFn) -> msgpack.ExtType:
    """Array extensions that lie: absurd or negative shapes, wrong counts, bad dtypes, NaNs, zstd."""
    kind = draw(st.sampled_from(["absurd", "count", "nonfinite", "zstd", "header", "ndim"]))
    if kind == "absurd":
        return array_ext(draw(_wires), draw(st.lists(_dims, max_size=6)), draw(st.binary(max_size=64)))
    if kind == "count":
        shape = draw(st.lists(st.integers(0, 5), min_size=1, max_size=4))
        wire = draw(st.sampled_from(["|i1", "<i4", "<f8"]))
        n = math.prod(shape) * np.dtype(wire).itemsize + draw(st.sampled_from([-1, 1, 7]))
        return array_ext(wire, shape, bytes(max(n, 0)))
    if kind == "nonfinite":
        vals = draw(
            st.lists(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1.0]), min_size=1, max_size=48)
        )
        wire = draw(st.sampled_from(["<f4", "<f8"]))
        arr = np.array(vals, dtype=wire)
        shape = draw(st.sampled_from([[arr.size], [1, arr.size], [arr.size, 1, 1, 1]]))
        return array_ext(wire, shape, arr.tobytes())
    if kind == "zstd":
        return array_ext("<f8", [draw(st.integers(0, 64))], draw(st.binary(max_size=64)), 1)
    if kind == "header":
        header = draw(st.sampled_from([[], ["<f8"], ["<f8", [1]], ["<f8", [1], 0, 0], "x", 3, None]))
        return msgpack.ExtType(ARRAY_EXT_CODE, pack(header) + draw(st.binary(max_size=16)))
    return array_ext("|u1", [1] * draw(st.integers(30, 40)), b"\x00", draw(st.sampled_from([0, 2, -1, "0"])))


#: Every int msgpack can carry (a bigger one cannot even be sent).
msgpack_ints = st.integers(-(2**63), 2**64 - 1)
hostile_scalars = st.sampled_from(
    [
        math.nan,
        math.inf,
        -math.inf,
        -0.0,
        1e308,
        -1e308,
        5e-324,
        0,
        -1,
        2**63 - 1,
        -(2**63),
        2**64 - 1,
        True,
        False,
        None,
        "",
        "a/b",
        "*",
        "x" * 300,
        b"",
        b"\x89PNG\r\n\x1a\n",
        b"\xff\xd8\xff",
        [],
        {},
        [math.nan],
        {"": math.nan},
        [[[[[[[[[[[]]]]]]]]]]],
        (1.0, 2.0),
    ]
) | st.builds(msgpack.ExtType, st.sampled_from([0, 2, 127, ARRAY_EXT_CODE]), st.binary(max_size=8))
hostile_values = (
    hostile_scalars | hostile_arrays() | st.floats() | msgpack_ints | text | st.binary(max_size=32)
)


def _mutate(data: bytearray, rnd: random.Random, edits: int) -> bytes:
    for _ in range(edits):
        if not data:
            break
        pos = rnd.randrange(len(data))
        op = rnd.choice(["set", "flip", "insert", "delete", "cut", "dup"])
        if op == "set":
            data[pos] = rnd.randrange(256)
        elif op == "flip":
            data[pos] ^= 1 << rnd.randrange(8)
        elif op == "insert":
            data[pos:pos] = rnd.randbytes(rnd.randint(1, 4))
        elif op == "delete":
            del data[pos : pos + rnd.randint(1, 4)]
        elif op == "cut":
            del data[pos:]
        else:
            data[pos:pos] = data[pos : pos + rnd.randint(1, 16)]
    return bytes(data)


@st.composite
def byte_mutations(draw: st.DrawFn, cls: type[Message]) -> list[bytes]:
    """``BYTES_PER_EXAMPLE`` valid encodings of ``cls``, each with a few bytes set, flipped,
    inserted, deleted, cut or repeated.

    Hypothesis picks the seed payload, the number of edits and a seed for where and how: one
    hypothesis draw per edit costs more than the decode under test, and the seed reproduces it.
    """
    seed = draw(st.sampled_from(POOL[cls]))
    rnd = random.Random(draw(st.integers(0, 2**32 - 1)))
    edits = draw(st.integers(1, 4))
    return [_mutate(bytearray(seed), rnd, edits) for _ in range(BYTES_PER_EXAMPLE)]


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every position in a body (dict keys and list indices, arrays included) that can be replaced."""
    out = []
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        out.append((*prefix, k))
        out.extend(_paths(v, (*prefix, k)))
    return out


@st.composite
def field_mutations(draw: st.DrawFn, cls: type[Message]) -> bytes:
    """A valid message of ``cls`` whose body has fields replaced, removed or added."""
    env = unpack_raw(draw(st.sampled_from(POOL[cls])))
    body = env["body"]
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(body)
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
        if op == "add" or not paths:
            body[draw(text | st.sampled_from(list(cls.model_fields)))] = copy.deepcopy(draw(hostile_values))
            continue
        *parent_path, leaf = draw(st.sampled_from(paths))
        parent = body
        for p in parent_path:
            parent = parent[p]
        if op == "delete":
            del parent[leaf]
        else:
            parent[leaf] = copy.deepcopy(draw(hostile_values))  # the constants are shared
    return pack(env)


_SCHEMAS = [c.schema_name for c in TYPES] + [
    "edgerecon.FrameMeta",
    "edgerecon.Nope",
    "",
    "edgerecon." + "x" * 200,
]


@st.composite
def envelopes(draw: st.DrawFn) -> tuple[type[Message], bytes]:
    """Envelopes with a wrong (or right) schema and version, bodies from any type, bad shapes."""
    target = draw(st.sampled_from(TYPES))
    source = draw(st.sampled_from(TYPES))
    env = unpack_raw(draw(st.sampled_from(POOL[source])))
    op = draw(st.sampled_from(["schema", "version", "both", "body", "keys"]))
    if op in ("schema", "both"):
        env["schema"] = draw(st.sampled_from(_SCHEMAS) | text | hostile_scalars)
    if op in ("version", "both"):
        env["v"] = draw(
            st.sampled_from([0, 2, -1, 2**63 - 1, 2**64 - 1, True, 1.0, "1", None]) | msgpack_ints
        )
    if op == "body":
        env["body"] = draw(hostile_values)
    if op == "keys":
        if draw(st.booleans()):
            env[draw(text)] = draw(hostile_scalars)
        else:
            del env[draw(st.sampled_from(["schema", "v", "body"]))]
    data = pack(env)
    return target, data


# ----------------------------------------------------------------------------------- properties


def check_decode(data: bytes, cls: type[Message]) -> Message | None:
    """Decode ``data`` as ``cls``: a ProtoError, or a valid message that survives a round trip."""
    try:
        msg = decode(data, cls)
    except ProtoError:
        with contextlib.suppress(ProtoError):
            peek_schema(data)
        return None
    assert type(msg) is cls
    again = decode(encode(msg), cls)
    assert again == msg
    return msg


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_valid_messages_round_trip(cls: type[Message]) -> None:
    @fuzz(EXAMPLES["round_trip"])
    @given(msg=MESSAGES[cls], threshold=st.sampled_from([None, 0, 4096]), level=st.sampled_from([1, 3, -5]))
    def prop(msg: Message, threshold: int | None, level: int) -> None:
        SEEN["round_trip"] += 1
        data = encode(msg, compress_threshold_bytes=threshold, level=level)
        assert decode(data, cls) == msg
        assert peek_schema(data) == (cls.schema_name, 1)
        other = next(t for t in TYPES if t is not cls)
        with pytest.raises(SchemaMismatch):
            decode(data, other)
        env = unpack_raw(data)
        env["v"] = 2
        with pytest.raises(VersionMismatch, match=f"{cls.schema_name}: expected v1, got v2"):
            decode(pack(env), cls)

    prop()


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_mutated_bytes_raise_only_proto_errors(cls: type[Message]) -> None:
    @fuzz(EXAMPLES["bytes"])
    @given(payloads=byte_mutations(cls), other=st.sampled_from(TYPES))
    def prop(payloads: list[bytes], other: type[Message]) -> None:
        for data in payloads:
            SEEN["bytes"] += 1
            check_decode(data, cls)
            check_decode(data, other)

    prop()


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_hostile_fields_raise_only_proto_errors(cls: type[Message]) -> None:
    @fuzz(EXAMPLES["fields"])
    @given(data=field_mutations(cls))
    def prop(data: bytes) -> None:
        SEEN["fields"] += 1
        msg = check_decode(data, cls)
        if msg is not None:  # what got through is still a valid message: no NaN slipped in
            for name in cls.model_fields:
                v = getattr(msg, name)
                if isinstance(v, float):
                    assert not math.isnan(v)
                if isinstance(v, np.ndarray) and v.dtype.kind == "f":
                    assert np.isfinite(v).all()

    prop()


@fuzz(EXAMPLES["envelope"])
@given(case=envelopes())
def test_wrong_schema_or_version_raises_only_proto_errors(case: tuple[type[Message], bytes]) -> None:
    SEEN["envelope"] += 1
    target, data = case
    env = unpack_raw(data)
    msg = check_decode(data, target)
    if msg is None:
        return
    # Only a right schema name, version 1 and a body valid for it can decode.
    assert env["schema"] == target.schema_name and type(env["v"]) is int and env["v"] == 1


def test_budget() -> None:
    """The file's properties together generated at least 10,000 payloads (when all of them ran)."""
    if len([k for k in SEEN if SEEN[k]]) < len(EXAMPLES):
        pytest.skip("run the whole file to check the budget")
    assert sum(SEEN.values()) >= 10_000, dict(SEEN)
    assert PLANNED >= 10_000
