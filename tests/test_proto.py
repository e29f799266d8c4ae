"""Tests of the wire contract: models, codec (round trips and hostile input) and key expressions."""

from __future__ import annotations

import contextlib
import math
import os
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
import zstandard as zstd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import proto
from proto import (
    DEFAULT_LIMITS,
    MESSAGE_TYPES,
    Ack,
    Array,
    ArrayError,
    BadKey,
    Decision,
    Fragment,
    FrameMeta,
    FramePacket,
    Keys,
    Limits,
    MalformedPayload,
    MeshBlob,
    MeshUpdate,
    NodeStatus,
    PayloadTooLarge,
    ProtoError,
    SchemaMismatch,
    Telemetry,
    TruncatedPayload,
    VersionMismatch,
    decode,
    edge_id_from_key,
    encode,
    node_id_from_key,
    parse_fragment_key,
    peek_schema,
)
from proto.codec import ARRAY_EXT_CODE, _Budget, _decode_array

ALL_TYPES = tuple(MESSAGE_TYPES.values())


# ------------------------------------------------------------------------------------ fixtures


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(theta: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_z(theta)
    T[:3, 3] = t
    return T


def fragment_fields(
    n_blocks: int = 3, res: int = 4, n_frames: int = 2, n_kp: int = 5, noise: bool = False
) -> dict:
    """A valid fragment: a plane's TSDF (compressible, like real blocks) or random voxels."""
    rng = np.random.default_rng(0)
    z = np.arange(n_blocks * res, dtype=np.float64).reshape(n_blocks, 1, 1, res) - res
    plane = np.broadcast_to(np.clip(z / 3.0, -1.0, 1.0) * 127, (n_blocks, res, res, res))
    shape = (n_blocks, res, res, res)
    keys = np.stack([np.arange(n_blocks), np.zeros(n_blocks), -np.arange(n_blocks)], axis=1)
    return dict(
        edge_id="edge-1",
        seq=4,
        voxel_size_m=0.02,
        block_resolution=res,
        sdf_trunc_m=0.08,
        block_keys=keys.astype(np.int32),
        tsdf_q=(rng.integers(-127, 128, shape) if noise else np.round(plane)).astype(np.int8),
        weight_q=(rng.integers(0, 256, shape) if noise else np.full(shape, 30)).astype(np.uint8),
        color_q=(rng.integers(0, 256, (*shape, 3)) if noise else np.full((*shape, 3), 128)).astype(np.uint8),
        T_edge_frag=pose(0.3, (1.0, -2.0, 0.5)),
        frame_indices=np.arange(10, 10 + n_frames, dtype=np.int64),
        frame_timestamps_s=1_700_000_000.0 + 0.033 * np.arange(n_frames),
        T_frag_cam=np.stack([pose(0.01 * i, (0.01 * i, 0.0, 0.0)) for i in range(n_frames)]),
        keypoints_xyz=rng.normal(size=(n_kp, 3)).astype(np.float32),
        descriptors=rng.integers(0, 256, (n_kp, 32)).astype(np.uint8),
        keypoint_frame=(np.arange(n_kp) % n_frames).astype(np.int32),
        final=True,
        frames_total=30,
        tracking_lost_frames=1,
        created_unix_s=1_700_000_100.5,
    )


def make_fragment(**overrides: Any) -> Fragment:
    return Fragment(**{**fragment_fields(), **overrides})


def frame_meta(width: int = 16, height: int = 12) -> FrameMeta:
    return FrameMeta(
        edge_id="e0",
        index=7,
        timestamp_s=12.5,
        width=width,
        height=height,
        fx=20.0,
        fy=21.0,
        cx=8.0,
        cy=6.0,
        depth_scale=5000.0,
    )


def jpeg(width: int = 16, height: int = 12) -> bytes:
    img = np.random.default_rng(1).integers(0, 256, (height, width, 3)).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def png16(width: int = 16, height: int = 12, dtype: Any = np.uint16) -> bytes:
    depth = np.random.default_rng(2).integers(0, 60000, (height, width)).astype(dtype)
    ok, buf = cv2.imencode(".png", depth)
    assert ok
    return buf.tobytes()


def all_messages() -> list[proto.Message]:
    return [
        frame_meta(),
        FramePacket(meta=frame_meta(), color_jpeg=jpeg(), depth_png=png16(), seq=3, final=True),
        make_fragment(),
        Telemetry(
            node_id="edge-1",
            role="edge",
            profile="jetson_nano",
            unix_s=1_700_000_000.25,
            cpu_load=1.5,
            queue_depth=2,
            frames_behind=0,
            exec_ms={"odometry": 11.5, "integrate": 9.1},
            link_rate_bps=2.5e7,
            rtt_ms=4.0,
            battery_pct=80.0,
            bytes_sent=123_456_789_012,
            frames_done=300,
            placement="peer:edge-2",
            fps_target=30.0,
        ),
        Telemetry(
            node_id="cloud",
            role="cloud",
            profile="server",
            unix_s=1.0,
            cpu_load=0.0,
            queue_depth=0,
            frames_behind=0,
            exec_ms={},
            link_rate_bps=None,
            rtt_ms=None,
            battery_pct=None,
            bytes_sent=0,
            frames_done=0,
            fps_target=None,
        ),
        Decision(
            edge_id="edge-1",
            placement="cloud",
            seq=9,
            unix_s=5.0,
            reason="link fast, edge battery low",
            costs={"local": 3.2, "cloud": 1.1, "peer:edge-2": math.inf},
            dvfs_level=2,
            frequency_hz=1.2e9,
        ),
        Ack(edge_id="edge-1", seq=4, status="stored"),
        Ack(edge_id="edge-1", seq=5, status="rejected", reason="schema mismatch"),
        MeshUpdate(
            seq=1,
            unix_s=2.0,
            vertices=1000,
            triangles=1900,
            fragments_fused=3,
            edges_joined=["edge-1", "edge-2"],
            bounds_min_m=(-1.0, -2.0, 0.0),
            bounds_max_m=(3.0, 2.5, 2.0),
            ply_bytes=45_000,
        ),
        MeshBlob(
            seq=1, unix_s=2.0, ply=b"ply\nformat binary_little_endian 1.0\nend_header\n" + bytes(range(256))
        ),
        NodeStatus(
            node_id="cloud",
            role="cloud",
            state="running",
            unix_s=3.0,
            stats={
                "fragments": 3,
                "rate": 1.5,
                "ok": True,
                "last": None,
                "edges": ["a", "b"],
                "x": {"y": [1, 2]},
            },
        ),
        FramePacket(
            meta=frame_meta(),
            color_jpeg=jpeg(),
            depth_png=png16(),
            seq=0,
            session=2,
            fragment_seq_start=5,
            T_edge_cam_ref=np.eye(4),
        ),
        proto.OffloadEnd(edge_id="edge-1", session=2, frames_sent=40, end_of_stream=True, frames_total=90),
        proto.OffloadDone(
            edge_id="edge-1",
            session=2,
            next_fragment_seq=9,
            frames_processed=40,
            frames_lost=0,
            packets_processed=40,
            T_edge_cam_last=np.eye(4),
        ),
        proto.StreamHead(edge_id="edge-1", next_seq=0),
        proto.StreamHead(
            edge_id="edge-1", next_seq=7, last_frame_index=139, T_edge_cam_last=np.eye(4), final=True
        ),
        proto.RelayGrant(edge_id="edge-1", relay="edge-2", session=3, seq_start=12),
        proto.RelayGrant(edge_id="edge-1", relay=None, session=3, seq_start=12),
    ]


def test_a_stored_stream_head_names_its_last_frame() -> None:
    with pytest.raises(ValidationError, match="last_frame_index and T_edge_cam_last"):
        proto.StreamHead(edge_id="edge-1", next_seq=3)


def unpack_raw(data: bytes) -> dict:
    """Unpack a payload keeping array ExtTypes opaque, to forge variants of it."""
    return msgpack.unpackb(data, raw=False, ext_hook=lambda code, d: msgpack.ExtType(code, d))


def pack_raw(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def array_ext(wire: str, shape: list[int], data: bytes, flags: int = 0) -> msgpack.ExtType:
    return msgpack.ExtType(ARRAY_EXT_CODE, pack_raw([wire, shape, flags]) + data)


def ext_header(ext: msgpack.ExtType) -> tuple[list, bytes]:
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(ext.data)
    header = unpacker.unpack()
    return header, ext.data[unpacker.tell() :]


def forged_fragment(**body_overrides: Any) -> bytes:
    env = unpack_raw(encode(make_fragment()))
    env["body"].update(body_overrides)
    return pack_raw(env)


# ---------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", all_messages(), ids=lambda m: type(m).__name__)
def test_round_trip_every_message(msg: proto.Message) -> None:
    data = encode(msg)
    assert peek_schema(data) == (type(msg).schema_name, 1)
    back = decode(data, type(msg))
    assert type(back) is type(msg)
    assert back == msg
    # the same bytes again: encoding is deterministic
    assert encode(back) == data
    # dispatch on the schema name
    assert decode(data, ALL_TYPES) == msg
    assert decode(bytearray(data), type(msg)) == msg
    assert decode(memoryview(data), type(msg)) == msg


def assert_arrays_bit_exact(a: Fragment, b: Fragment) -> None:
    for name, field in Fragment.model_fields.items():
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert isinstance(field.metadata[0], Array)
            assert vb.dtype == va.dtype and vb.shape == va.shape, name
            assert vb.tobytes() == va.tobytes(), name
            assert vb.flags.writeable and vb.flags.c_contiguous, name
            # not a view of the payload bytes: the decoder allocated it
            assert vb.base is None or (isinstance(vb.base, np.ndarray) and vb.base.flags.owndata), name


def test_fragment_compressed_and_uncompressed_paths_are_bit_exact() -> None:
    frag = Fragment(**fragment_fields(n_blocks=6, res=16, n_frames=4, n_kp=300))
    compressed = encode(frag)
    plain = encode(frag, compress_threshold_bytes=None)
    assert len(compressed) < len(plain)

    flags_by_field = {}
    for data, expect_any_compressed in ((compressed, True), (plain, False)):
        body = unpack_raw(data)["body"]
        flags = {k: ext_header(v)[0][2] for k, v in body.items() if isinstance(v, msgpack.ExtType)}
        assert any(flags.values()) is expect_any_compressed
        flags_by_field[expect_any_compressed] = flags
        back = decode(data, Fragment)
        assert back == frag
        assert_arrays_bit_exact(frag, back)
    # big arrays compressed, small ones (4x4 pose, 4 frame indices) sent raw
    assert flags_by_field[True]["weight_q"] == 1
    assert flags_by_field[True]["T_edge_frag"] == 0
    assert flags_by_field[True]["frame_indices"] == 0
    header, _ = ext_header(unpack_raw(compressed)["body"]["tsdf_q"])
    assert header[:2] == ["|i1", [6, 16, 16, 16]]


def test_incompressible_array_is_sent_raw_and_levels_work() -> None:
    frag = Fragment(**fragment_fields(n_blocks=8, res=8, noise=True))  # zstd cannot shrink noise
    body = unpack_raw(encode(frag, compress_threshold_bytes=0))["body"]
    assert ext_header(body["tsdf_q"])[0][2] == 0
    for level in (-5, 1, 19):
        assert decode(encode(frag, level=level, compress_threshold_bytes=0), Fragment) == frag
    with pytest.raises(ValueError):
        encode(frag, level=99)
    with pytest.raises(ValueError):
        encode(frag, compress_threshold_bytes=-1)


def test_empty_fragment_blocks_and_keypoints_round_trip() -> None:
    frag = Fragment(**fragment_fields(n_blocks=0, n_kp=0, n_frames=1))
    back = decode(encode(frag, compress_threshold_bytes=0), Fragment)
    assert back == frag and back.tsdf_q.shape == (0, 4, 4, 4) and back.descriptors.shape == (0, 32)


def test_model_dump_keeps_arrays_and_json_lists() -> None:
    frag = make_fragment()
    dumped = frag.model_dump()
    assert isinstance(dumped["tsdf_q"], np.ndarray) and dumped["tsdf_q"] is frag.tsdf_q
    assert Fragment(**dumped) == frag
    js = frag.model_dump(mode="json")
    assert js["T_edge_frag"] == frag.T_edge_frag.tolist()
    assert frag.model_copy(deep=True) == frag
    assert "numpy ndarray int8" in Fragment.model_json_schema()["properties"]["tsdf_q"]["description"]


def test_message_equality_sees_array_differences() -> None:
    a = make_fragment()
    tsdf = a.tsdf_q.copy()
    tsdf[0, 0, 0, 0] ^= 1
    assert a != make_fragment(tsdf_q=tsdf)
    assert a != make_fragment(seq=5)
    assert a == make_fragment()


def test_node_status_stats_normalised() -> None:
    st_ = NodeStatus(
        node_id="n",
        role="worker",
        state="done",
        unix_s=0.0,
        stats={"t": (1, 2.5), "np": np.float32(1.5), "i": np.int64(3), "b": np.bool_(True)},
    )
    assert st_.stats == {"t": [1, 2.5], "np": 1.5, "i": 3, "b": True}
    assert type(st_.stats["i"]) is int and type(st_.stats["b"]) is bool
    assert decode(encode(st_), NodeStatus) == st_


# ------------------------------------------------------------------------------- hostile bytes


def small_payloads() -> list[bytes]:
    return [
        encode(Ack(edge_id="e", seq=1, status="duplicate", reason="seen")),
        encode(all_messages()[3]),
        encode(make_fragment()),
        encode(Fragment(**fragment_fields(n_blocks=2, res=8)), compress_threshold_bytes=64),
    ]


def test_every_prefix_is_truncated() -> None:
    for data in small_payloads():
        for cut in range(len(data)):
            with pytest.raises(TruncatedPayload):
                decode(data[:cut], ALL_TYPES)
        with pytest.raises(TruncatedPayload):
            peek_schema(data[: len(data) // 2])


def test_random_garbage_raises_proto_error() -> None:
    rng = np.random.default_rng(42)
    for _ in range(2000):
        data = rng.integers(0, 256, int(rng.integers(0, 300))).astype(np.uint8).tobytes()
        with pytest.raises(ProtoError):
            decode(data, ALL_TYPES)
    with pytest.raises(ProtoError):
        decode(os.urandom(4096), Fragment)


def test_trailing_bytes_and_bad_envelopes() -> None:
    good = encode(Ack(edge_id="e", seq=1, status="stored"))
    with pytest.raises(MalformedPayload, match="trailing"):
        decode(good + b"\x00", Ack)
    body = {"edge_id": "e", "seq": 1, "status": "stored"}
    bad_envelopes = [
        [1, 2, 3],
        {"schema": "edgerecon.Ack", "v": 1},
        {"schema": "edgerecon.Ack", "v": 1, "body": body, "extra": 1},
        {"schema": 5, "v": 1, "body": body},
        {"schema": "edgerecon.Ack", "v": "1", "body": body},
        {"schema": "edgerecon.Ack", "v": True, "body": body},
        {"schema": "edgerecon.Ack", "v": 1, "body": [body]},
    ]
    for env in bad_envelopes:
        with pytest.raises(MalformedPayload):
            decode(pack_raw(env), Ack)
    with pytest.raises(MalformedPayload, match="extension"):
        decode(pack_raw({"schema": "edgerecon.Ack", "v": 1, "body": {"x": msgpack.ExtType(9, b"")}}), Ack)
    with pytest.raises(MalformedPayload):
        decode(b"\xc1", Ack)  # reserved msgpack byte
    with pytest.raises(MalformedPayload):
        decode(b"\x91" * 5000 + b"\xc0", Ack)  # nesting too deep for msgpack's stack


def test_wrong_argument_types_are_type_errors() -> None:
    with pytest.raises(TypeError, match="bytes"):
        decode("not bytes", Ack)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(b"", ())
    with pytest.raises(TypeError):
        decode(b"", dict)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        encode({"schema": "x"})  # type: ignore[arg-type]


def test_wrong_schema_and_version() -> None:
    data = encode(Ack(edge_id="e", seq=1, status="stored"))
    with pytest.raises(SchemaMismatch) as info:
        decode(data, Telemetry)
    assert info.value.expected == ("edgerecon.Telemetry",) and info.value.got == "edgerecon.Ack"
    assert "expected edgerecon.Telemetry" in str(info.value) and "edgerecon.Ack" in str(info.value)
    with pytest.raises(SchemaMismatch, match=r"Telemetry \| edgerecon\.Decision"):
        decode(data, (Telemetry, Decision))
    env = unpack_raw(data)
    env["v"] = 2
    with pytest.raises(VersionMismatch) as vinfo:
        decode(pack_raw(env), Ack)
    assert (vinfo.value.expected, vinfo.value.got) == (1, 2)
    assert peek_schema(pack_raw(env)) == ("edgerecon.Ack", 2)


def test_wire_array_wrong_dtype_shape_count_and_values() -> None:
    keys = np.zeros((3, 3), np.int32)
    cases: list[tuple[dict, str]] = [
        ({"block_keys": array_ext("<i8", [3, 3], keys.astype(np.int64).tobytes())}, "dtype int32"),
        ({"block_keys": array_ext("<c8", [3, 3], keys.tobytes() * 2)}, "whitelist"),
        ({"block_keys": array_ext("|O", [3, 3], keys.tobytes())}, "whitelist"),
        ({"block_keys": array_ext("<i4", [3, 4], np.zeros((3, 4), np.int32).tobytes())}, "shape"),
        ({"block_keys": array_ext("<i4", [9], keys.tobytes())}, "dims"),
        ({"block_keys": array_ext("<i4", [3, 3], keys.tobytes()[:-1])}, "element count mismatch"),
        ({"block_keys": array_ext("<i4", [3, 3], keys.tobytes() + b"\0\0\0\0")}, "element count mismatch"),
        ({"block_keys": array_ext("<i4", [3, -3], b"")}, "dimension"),
        ({"block_keys": array_ext("<i4", [3, True], b"")}, "dimension"),
        ({"block_keys": array_ext("<i4", [1] * 40, b"\0" * 4)}, "at most"),
        ({"block_keys": array_ext("<i4", [3, 3], keys.tobytes(), flags=2)}, "flags"),
        ({"block_keys": msgpack.ExtType(ARRAY_EXT_CODE, b"\x93")}, "truncated"),
        ({"block_keys": msgpack.ExtType(ARRAY_EXT_CODE, pack_raw({"a": 1}))}, "header"),
        ({"block_keys": array_ext("<i4", [3, 3], b"not zstd", flags=1)}, "zstd"),
        ({"block_keys": keys.tolist()}, "ndarray"),
        ({"block_keys": array_ext("<i4", [4, 3], np.zeros((4, 3), np.int32).tobytes())}, "blocks"),
        ({"keypoint_frame": array_ext("<i4", [5], np.full(5, 7, np.int32).tobytes())}, "index"),
        ({"frame_indices": array_ext("<i8", [2], np.array([5, 5], np.int64).tobytes())}, "increasing"),
        ({"frame_indices": array_ext("<i8", [0], b"")}, "at least one frame"),
    ]
    nan_pose = np.stack([np.eye(4)] * 2)
    nan_pose[1, 0, 3] = np.nan
    inf_kp = np.zeros((5, 3), np.float32)
    inf_kp[2, 1] = np.inf
    cases += [
        ({"T_frag_cam": array_ext("<f8", [2, 4, 4], nan_pose.tobytes())}, "non-finite"),
        ({"keypoints_xyz": array_ext("<f4", [5, 3], inf_kp.tobytes())}, "non-finite"),
    ]
    for override, fragment_of_message in cases:
        with pytest.raises(ArrayError, match=fragment_of_message):
            decode(forged_fragment(**override), Fragment)
    with pytest.raises(ArrayError) as info:
        decode(forged_fragment(**cases[0][0]), Fragment)
    assert info.value.path == "body.block_keys"


def test_bool_arrays_are_checked_for_0_and_1() -> None:
    payload = pack_raw(["|b1", [3], 0]) + bytes([0, 1, 2])
    with pytest.raises(ArrayError, match="bool"):
        _decode_array(payload, DEFAULT_LIMITS, _Budget(1 << 20))
    ok = _decode_array(pack_raw(["|b1", [3], 0]) + bytes([0, 1, 1]), DEFAULT_LIMITS, _Budget(1 << 20))
    assert ok.dtype == np.bool_ and ok.tolist() == [False, True, True]


def test_size_limits() -> None:
    frag = Fragment(**fragment_fields(n_blocks=4, res=8))
    data = encode(frag)
    tight = Limits(max_payload_bytes=len(data) - 1)
    with pytest.raises(PayloadTooLarge) as info:
        decode(data, Fragment, limits=tight)
    assert (info.value.size_bytes, info.value.limit_bytes) == (len(data), len(data) - 1)
    with pytest.raises(PayloadTooLarge):
        peek_schema(data, limits=tight)
    with pytest.raises(PayloadTooLarge):
        encode(frag, limits=tight)
    assert decode(data, Fragment, limits=Limits(max_payload_bytes=len(data))) == frag
    with pytest.raises(ArrayError, match="limit"):
        encode(frag, limits=Limits(max_array_elements=100))
    with pytest.raises(ArrayError, match="limit"):
        decode(data, Fragment, limits=Limits(max_array_elements=100))
    with pytest.raises(PayloadTooLarge, match="decoded arrays"):
        decode(data, Fragment, limits=Limits(max_decoded_bytes=1000))
    with pytest.raises(PayloadTooLarge, match="decoded arrays"):
        encode(frag, limits=Limits(max_decoded_bytes=1000))
    with pytest.raises(ValueError):
        Limits(max_payload_bytes=0)


def test_zip_bombs_are_refused_without_allocating() -> None:
    # a shape declaring far more elements than allowed: refused before any allocation
    bomb = zstd.ZstdCompressor(level=1).compress(b"\0" * (1 << 24))
    with pytest.raises(ArrayError, match="absurd"):
        decode(forged_fragment(tsdf_q=array_ext("|i1", [10**6, 64, 64, 64], bomb, flags=1)), Fragment)
    with pytest.raises(ArrayError, match="absurd"):
        decode(forged_fragment(tsdf_q=array_ext("|i1", [2**40], bomb, flags=1)), Fragment)
    # within the element limit but over the decoded-bytes budget
    with pytest.raises(PayloadTooLarge):
        decode(
            forged_fragment(tsdf_q=array_ext("<f8", [40_000_000], bomb, flags=1)),
            Fragment,
            limits=Limits(max_decoded_bytes=64 << 20),
        )
    # a small declared shape whose zstd frame says (and holds) 16 MiB: its header is refused
    with pytest.raises(PayloadTooLarge, match="zstd frame"):
        decode(forged_fragment(tsdf_q=array_ext("|i1", [3, 4, 4, 4], bomb, flags=1)), Fragment)
    # the same without a content-size field: decompression stops at the declared size
    sneaky = zstd.ZstdCompressor(level=1, write_content_size=False).compress(b"\0" * (1 << 24))
    with pytest.raises(PayloadTooLarge, match="at least 193 bytes"):
        decode(forged_fragment(tsdf_q=array_ext("|i1", [3, 4, 4, 4], sneaky, flags=1)), Fragment)
    short = zstd.ZstdCompressor(level=1, write_content_size=False).compress(b"\0" * 10)
    with pytest.raises(ArrayError, match="only 10"):
        decode(forged_fragment(tsdf_q=array_ext("|i1", [3, 4, 4, 4], short, flags=1)), Fragment)


def test_extra_fields_are_refused() -> None:
    with pytest.raises(ValidationError):
        Ack(edge_id="e", seq=1, status="stored", note="x")  # type: ignore[call-arg]
    with pytest.raises(MalformedPayload) as info:
        decode(forged_fragment(colour_space="srgb"), Fragment)
    assert info.value.path == "body.colour_space"
    env = unpack_raw(encode(all_messages()[1]))
    env["body"]["meta"]["exposure"] = 1.0
    with pytest.raises(MalformedPayload, match=r"body\.meta\.exposure"):
        decode(pack_raw(env), FramePacket)


@pytest.mark.parametrize("bad_id", ["", "a/b", "a*", "$x", "a#", "q?", "x" * 65, "é", "a b", "a\n"])
def test_bad_ids_are_refused(bad_id: str) -> None:
    with pytest.raises(ValidationError):
        Ack(edge_id=bad_id, seq=0, status="stored")
    with pytest.raises(MalformedPayload) as info:
        decode(
            pack_raw(
                {"schema": "edgerecon.Ack", "v": 1, "body": {"edge_id": bad_id, "seq": 0, "status": "stored"}}
            ),
            Ack,
        )
    assert info.value.path == "body.edge_id"
    with pytest.raises(BadKey):
        Keys().fragment(bad_id, 0)
    with pytest.raises(BadKey):
        Keys(site=bad_id)


def test_non_rigid_poses_are_refused() -> None:
    scaled = np.eye(4) * 1.01
    scaled[3, 3] = 1.0
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    last_row = np.eye(4)
    last_row[3, 0] = 0.1
    skewed = np.eye(4)
    skewed[0, 1] = 0.01
    for T in (scaled, mirrored, last_row, skewed):
        with pytest.raises(ValidationError, match="rigid"):
            make_fragment(T_edge_frag=T)
        stack = np.stack([np.eye(4), T])
        with pytest.raises(ValidationError, match=r"rigid at frame positions \[1\]"):
            make_fragment(T_frag_cam=stack)
        with pytest.raises(MalformedPayload, match="rigid"):
            decode(forged_fragment(T_edge_frag=array_ext("<f8", [4, 4], T.tobytes())), Fragment)
    # tiny numeric noise (well under 1e-4) is a rigid pose
    noisy = pose(0.2, (1, 2, 3))
    noisy[:3, :3] += 1e-7
    assert make_fragment(T_edge_frag=noisy).T_edge_frag is noisy


def test_fragment_model_checks() -> None:
    f = fragment_fields()
    with pytest.raises(ValidationError, match="block_resolution"):
        Fragment(**{**f, "block_resolution": 8})
    with pytest.raises(ValidationError, match="duplicate"):
        Fragment(**{**f, "block_keys": np.zeros((3, 3), np.int32)})
    with pytest.raises(ValidationError, match="descriptors has 4"):
        Fragment(**{**f, "descriptors": f["descriptors"][:4]})
    with pytest.raises(ValidationError, match="dtype int8"):
        Fragment(**{**f, "tsdf_q": f["tsdf_q"].astype(np.int16)})
    with pytest.raises(ValidationError, match="native byte order"):
        Fragment(**{**f, "T_edge_frag": f["T_edge_frag"].astype(">f8")})
    with pytest.raises(ValidationError, match="final"):
        Fragment(**{**f, "final": False})  # frames_total set on a non-final fragment
    with pytest.raises(ValidationError):
        Fragment(**{**f, "voxel_size_m": 0.0})
    with pytest.raises(ValidationError):
        Fragment(**{**f, "created_unix_s": math.nan})
    with pytest.raises(ValueError):
        Array("complex128", (None,))
    with pytest.raises(ValueError):
        Array("int8", (-1,))


def test_other_model_checks() -> None:
    tele = all_messages()[3].model_dump()
    for field, value in [
        ("cpu_load", 65.0),
        ("battery_pct", 100.5),
        ("exec_ms", {"odometry": -1.0}),
        ("exec_ms", {"odometry": math.inf}),
        ("rtt_ms", math.nan),
        ("role", "robot"),
        ("placement", "peer:"),
        ("placement", "edge-2"),
        ("queue_depth", -1),
    ]:
        with pytest.raises(ValidationError):
            Telemetry(**{**tele, field: value})
    dec = all_messages()[5].model_dump()
    for placement in ("local", "cloud", "peer:edge_9", "cloud-via:edge_9"):
        assert Decision(**{**dec, "placement": placement}).placement == placement
    for placement in ("Local", "peer:a/b", "cloud ", "peer:" + "x" * 65, "cloud-via:", "via:edge_9"):
        with pytest.raises(ValidationError):
            Decision(**{**dec, "placement": placement})
    with pytest.raises(ValidationError):
        Decision(**{**dec, "costs": {"local": math.nan}})
    with pytest.raises(ValidationError):
        Ack(edge_id="e", seq=0, status="lost")  # type: ignore[arg-type]
    mesh = all_messages()[8].model_dump()
    with pytest.raises(ValidationError, match="exceeds"):
        MeshUpdate(**{**mesh, "bounds_min_m": (5.0, 0.0, 0.0)})
    with pytest.raises(ValidationError):
        MeshUpdate(**{**mesh, "edges_joined": ["ok", "not/ok"]})
    for stats in ({"s": {1, 2}}, {"o": object()}, {"f": math.nan}, {"b": b"x"}, {"i": 2**70}):
        with pytest.raises(ValidationError):
            NodeStatus(node_id="n", role="edge", state="running", unix_s=0.0, stats=stats)
    deep: Any = 1
    for _ in range(40):
        deep = [deep]
    with pytest.raises(ValidationError, match="deeper"):
        NodeStatus(node_id="n", role="edge", state="running", unix_s=0.0, stats={"d": deep})
    with pytest.raises(ValidationError):
        FrameMeta(**{**frame_meta().model_dump(), "width": 8193})
    with pytest.raises(ValidationError):
        FrameMeta(**{**frame_meta().model_dump(), "fx": 0.0})


def test_frame_packet_image_checks() -> None:
    meta = frame_meta()
    with pytest.raises(ValidationError, match="JPEG"):
        FramePacket(meta=meta, color_jpeg=png16(), depth_png=png16(), seq=0)
    with pytest.raises(ValidationError, match="16-bit"):
        FramePacket(meta=meta, color_jpeg=jpeg(), depth_png=png16(dtype=np.uint8), seq=0)
    with pytest.raises(ValidationError, match="meta says 16x12"):
        FramePacket(meta=meta, color_jpeg=jpeg(), depth_png=png16(width=32), seq=0)
    with pytest.raises(ValidationError, match="not a PNG"):
        FramePacket(meta=meta, color_jpeg=jpeg(), depth_png=b"\x89PNG", seq=0)


# ---------------------------------------------------------------------------------------- keys


def test_key_builders() -> None:
    k = Keys(site="lab-2")
    p = "edgerecon/v1/lab-2"
    assert k.fragment("edge_1", 12) == f"{p}/edge/edge_1/fragment/12"
    assert k.fragments_all() == f"{p}/edge/*/fragment/*"
    assert k.frames("e") == f"{p}/edge/e/frames"
    assert k.frames_all() == f"{p}/edge/*/frames"
    assert k.telemetry("n") == f"{p}/telemetry/n"
    assert k.telemetry_all() == f"{p}/telemetry/*"
    assert k.decision("e") == f"{p}/decision/e"
    assert k.decisions_all() == f"{p}/decision/*"
    assert k.ack("e") == f"{p}/ack/e"
    assert k.acks_all() == f"{p}/ack/*"
    assert k.mesh() == f"{p}/mesh"
    assert k.status("n") == f"{p}/status/n"
    assert k.status_all() == f"{p}/status/*"
    assert k.alive("n") == f"{p}/alive/n"
    assert k.alive_all() == f"{p}/alive/*"
    assert k.control("n", "stop") == f"{p}/control/n/stop"
    assert k.control_all("n") == f"{p}/control/n/*"
    assert Keys().mesh() == "edgerecon/v1/local/mesh"
    for bad_seq in (-1, True, 1.0, "3"):
        with pytest.raises(BadKey):
            k.fragment("e", bad_seq)  # type: ignore[arg-type]
    with pytest.raises(BadKey):
        k.control("n", "a/b")


def test_key_parsers() -> None:
    k = Keys(site="s1")
    assert parse_fragment_key(k.fragment("edge-7", 0)) == ("s1", "edge-7", 0)
    assert parse_fragment_key(k.fragment("edge-7", 2**40)) == ("s1", "edge-7", 2**40)
    for key in (k.telemetry("n1"), k.status("n1"), k.alive("n1")):
        assert node_id_from_key(key) == "n1"
    for key in (k.decision("e2"), k.ack("e2"), k.frames("e2"), k.fragment("e2", 3)):
        assert edge_id_from_key(key) == "e2"
    bad_fragment_keys = [
        "",
        "edgerecon/v1/s1/edge/e/fragment",
        "edgerecon/v1/s1/edge/e/fragment/",
        "edgerecon/v1/s1/edge/e/fragment/-1",
        "edgerecon/v1/s1/edge/e/fragment/007",
        "edgerecon/v1/s1/edge/e/fragment/1x",
        "edgerecon/v1/s1/edge/e/fragment/1/extra",
        "edgerecon/v1/s1/edge/*/fragment/1",
        "edgerecon/v1/s*/edge/e/fragment/1",
        "edgerecon/v2/s1/edge/e/fragment/1",
        "other/v1/s1/edge/e/fragment/1",
        "edgerecon/v1/s1/edge//fragment/1",
        "edgerecon/v1/s1/telemetry/e",
    ]
    for key in bad_fragment_keys:
        with pytest.raises(BadKey):
            parse_fragment_key(key)
    for key in ("edgerecon/v1/s1/mesh", "edgerecon/v1/s1/telemetry/a/b", "edgerecon/v1/s1/ack/e", 5):
        with pytest.raises(ProtoError):
            node_id_from_key(key)  # type: ignore[arg-type]
    with pytest.raises(BadKey):
        edge_id_from_key(k.telemetry("n"))


# ---------------------------------------------------------------------------------- fuzzing


def assert_only_proto_errors(data: bytes) -> None:
    try:
        msg = decode(data, ALL_TYPES)
    except ProtoError:
        return
    assert isinstance(msg, proto.Message)  # decoding a valid payload is fine too


_SEEDS = small_payloads() + [encode(m) for m in all_messages()[:2]]

_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=40)
    | st.builds(msgpack.ExtType, st.sampled_from([ARRAY_EXT_CODE, 0, 2, 127]), st.binary(max_size=40))
    | st.builds(msgpack.Timestamp, st.integers(0, 2**34), st.integers(0, 999_999_999))
    | st.builds(
        array_ext,
        st.sampled_from(["|i1", "<i4", "<f8", "|b1", "<c8", ""]),
        st.lists(st.integers(min_value=-2, max_value=5), max_size=5),
        st.binary(max_size=64),
        st.sampled_from([0, 1, 3]),
    )
)
_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20,
)


_VALID_BODIES = {type(m): unpack_raw(encode(m))["body"] for m in all_messages()}


@st.composite
def _envelopes(draw: st.DrawFn) -> Any:
    """Envelopes of a real schema: a random body, or a valid body with a few fields replaced."""
    cls = draw(st.sampled_from(ALL_TYPES))
    names = list(cls.model_fields)
    keys = st.sampled_from(names) | st.text(max_size=6)
    if draw(st.booleans()):
        body = draw(st.dictionaries(keys, _values, max_size=len(names) + 1))
    else:
        body = dict(_VALID_BODIES[cls])
        body.update(draw(st.dictionaries(keys, _values, min_size=1, max_size=2)))
    version = draw(st.sampled_from([1, 1, 1, 0, 2]))
    return {"schema": cls.schema_name, "v": version, "body": body}


@st.composite
def _mutations(draw: st.DrawFn) -> bytes:
    data = bytearray(draw(st.sampled_from(_SEEDS)))
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        pos = draw(st.integers(min_value=0, max_value=len(data) - 1))
        op = draw(st.sampled_from(["set", "insert", "delete"]))
        if op == "set":
            data[pos] = draw(st.integers(min_value=0, max_value=255))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=4))
        elif len(data) > 1:
            del data[pos]
    return bytes(data)


_FUZZ = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_FUZZ
@given(st.binary(max_size=600) | _mutations())
def test_fuzz_random_and_mutated_bytes_raise_only_proto_errors(data: bytes) -> None:
    assert_only_proto_errors(data)
    with contextlib.suppress(ProtoError):
        peek_schema(data)


@_FUZZ
@given(st.builds(pack_raw, _values) | st.builds(pack_raw, _envelopes()))
def test_fuzz_msgpack_structures_raise_only_proto_errors(data: bytes) -> None:
    assert_only_proto_errors(data)
    with contextlib.suppress(ProtoError):
        peek_schema(data)
