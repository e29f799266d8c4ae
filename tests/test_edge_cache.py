"""The edge cache (delta updates): blocks already sent travel as references and rebuild exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge_node.blocks import QuantisedBlocks
from edge_node.cache import (
    BlockCache,
    CacheMissError,
    FragmentResolver,
    block_digests,
    fragment_blocks,
    resolve_cached_blocks,
)
from edge_node.pipeline import EdgeParams, EdgePipeline
from edge_node.sources import SyntheticConfig, SyntheticSource
from proto import Fragment, ProtoError, decode, encode

R = 4


def _blocks(keys: list[tuple[int, int, int]], values: list[int]) -> QuantisedBlocks:
    """Blocks whose content is set by one value each (equal values = equal content)."""
    n = len(keys)
    v = np.asarray(values, np.int64)
    tsdf = np.broadcast_to((v % 127).astype(np.int8)[:, None, None, None], (n, R, R, R)).copy()
    weight = np.broadcast_to((v % 200).astype(np.uint8)[:, None, None, None], (n, R, R, R)).copy()
    color = np.zeros((n, R, R, R, 3), np.uint8)
    return QuantisedBlocks(np.asarray(keys, np.int32).reshape(n, 3), tsdf, weight, color)


def _fragment(seq: int, q: QuantisedBlocks, split=None) -> Fragment:
    refs = split is not None and split.ref_keys.shape[0] > 0
    send = split.send if split is not None else q
    return Fragment(
        edge_id="e0",
        seq=seq,
        voxel_size_m=0.02,
        block_resolution=R,
        sdf_trunc_m=0.08,
        block_keys=send.keys,
        tsdf_q=send.tsdf_q,
        weight_q=send.weight_q,
        color_q=send.color_q,
        T_edge_frag=np.eye(4),
        frame_indices=np.array([seq], np.int64),
        frame_timestamps_s=np.array([seq / 30.0]),
        T_frag_cam=np.eye(4)[None],
        keypoints_xyz=np.zeros((0, 3), np.float32),
        descriptors=np.zeros((0, 32), np.uint8),
        keypoint_frame=np.zeros(0, np.int32),
        created_unix_s=1.0,
        cached_block_keys=split.ref_keys if refs else None,
        cached_block_src_seq=split.ref_src_seq if refs else None,
        cached_block_src_keys=split.ref_src_keys if refs else None,
    )


def _sorted(q: QuantisedBlocks) -> QuantisedBlocks:
    order = np.lexsort(q.keys.T[::-1])
    return QuantisedBlocks(q.keys[order], q.tsdf_q[order], q.weight_q[order], q.color_q[order])


def test_digest_tells_content_apart() -> None:
    q = _blocks([(0, 0, 0), (1, 0, 0), (2, 0, 0)], [5, 5, 6])
    d = block_digests(q)
    assert d[0] == d[1] != d[2]
    q.color_q[1, 0, 0, 0, 2] = 1  # one byte of colour differs
    assert block_digests(q)[1] != d[0]


def test_fragment_without_blocks_is_counted_not_fatal() -> None:
    # A fragment whose frames were all lost or skipped touches no block: nothing to hash.
    cache = BlockCache(window_fragments=4)
    empty = _blocks([], [])
    assert block_digests(empty) == []
    split = cache.split(0, empty)
    assert split.hits == 0 and len(split.send.keys) == 0 and cache.accesses == 0


def test_second_fragment_references_what_the_first_sent() -> None:
    cache = BlockCache(window_fragments=4)
    a = _blocks([(0, 0, 0), (1, 0, 0), (2, 0, 0)], [1, 2, 3])
    s0 = cache.split(0, a)
    assert s0.hits == 0 and len(s0.send.keys) == 3
    # Fragment 1: block (5,0,0) has the content of fragment 0's (1,0,0), (6,0,0) is new.
    b = _blocks([(5, 0, 0), (6, 0, 0), (0, 0, 0)], [2, 9, 1])
    s1 = cache.split(1, b)
    assert s1.hits == 2 and cache.accesses == 6 and cache.hits == 2
    assert cache.hit_ratio == pytest.approx(2 / 6)
    assert s1.send.keys.tolist() == [[6, 0, 0]]
    got = {
        tuple(k): (int(s), tuple(sk))
        for k, s, sk in zip(s1.ref_keys, s1.ref_src_seq, s1.ref_src_keys, strict=True)
    }
    assert got == {(5, 0, 0): (0, (1, 0, 0)), (0, 0, 0): (0, (0, 0, 0))}
    assert s1.bytes_saved_raw > 0

    f1 = _fragment(1, b, s1)
    held = {0: a}
    full = resolve_cached_blocks(f1, held.get)
    assert np.array_equal(_sorted(full).keys, _sorted(b).keys)
    for name in ("tsdf_q", "weight_q", "color_q"):
        assert np.array_equal(getattr(_sorted(full), name), getattr(_sorted(b), name)), name


def test_references_survive_the_wire_and_the_resolver_rebuilds_exactly() -> None:
    cache = BlockCache(window_fragments=4)
    rng = np.random.default_rng(0)
    frags, originals = [], []
    for seq in range(4):
        keys = [(int(x), seq % 2, 0) for x in rng.choice(40, 12, replace=False)]
        q = _blocks(keys, list(rng.integers(0, 6, 12)))  # few distinct contents: many hits
        originals.append(q)
        frags.append(decode(encode(_fragment(seq, q, cache.split(seq, q))), Fragment))
    assert cache.hits > 0
    res = FragmentResolver(window_fragments=4)
    for f, q in zip(frags, originals, strict=True):
        full = res.expand(f)
        assert full.cached_block_keys is None
        a, b = _sorted(fragment_blocks(full)), _sorted(q)
        assert np.array_equal(a.keys, b.keys) and np.array_equal(a.tsdf_q, b.tsdf_q)
        assert np.array_equal(a.weight_q, b.weight_q)


def test_window_forgets_old_fragments_and_never_chains_references() -> None:
    cache = BlockCache(window_fragments=2)
    cache.split(0, _blocks([(0, 0, 0)], [7]))
    assert cache.split(1, _blocks([(1, 0, 0)], [7])).ref_src_seq.tolist() == [0]
    assert cache.split(2, _blocks([(2, 0, 0)], [7])).ref_src_seq.tolist() == [0]  # 2 back: in
    s3 = cache.split(3, _blocks([(3, 0, 0)], [7]))
    # Fragment 0 left the window: the content is sent again and fragment 3 now owns it.
    assert s3.hits == 0 and len(s3.send.keys) == 1
    s4 = cache.split(4, _blocks([(4, 0, 0)], [7]))
    assert s4.ref_src_seq.tolist() == [3]  # the copy that carried voxels, never a reference
    assert len(cache) == 1  # memory bounded by the window
    with pytest.raises(ValueError, match="not after"):
        cache.split(4, _blocks([(5, 0, 0)], [1]))


def test_a_jump_in_seqs_references_nothing_older_than_the_window() -> None:
    """After an offload session the edge's next fragment number jumps (the fragments between were
    made elsewhere): a block it still holds from before the jump is sent, not referenced to a
    fragment the window (and the cloud's reference window) has left."""
    cache = BlockCache(window_fragments=4)
    for seq in range(10):
        cache.split(seq, _blocks([(seq, 0, 0)], [seq]))
    s50 = cache.split(50, _blocks([(50, 0, 0), (51, 0, 0)], [9, 6]))
    assert s50.hits == 0 and len(s50.send.keys) == 2 and len(s50.ref_keys) == 0
    assert cache.split(53, _blocks([(53, 0, 0)], [9])).ref_src_seq.tolist() == [50]  # 3 back: in
    assert len(cache) == 2  # fragment 50's two blocks; the ones from before the jump are gone


def test_counting_without_references_sends_everything() -> None:
    cache = BlockCache(window_fragments=4, send_references=False)
    cache.split(0, _blocks([(0, 0, 0)], [3]))
    s = cache.split(1, _blocks([(9, 0, 0)], [3]))
    assert s.hits == 1 and cache.hits == 1 and len(s.send.keys) == 1 and s.ref_keys.shape == (0, 3)
    assert s.bytes_saved_raw == 0


def test_missing_reference_is_a_clear_error() -> None:
    cache = BlockCache(window_fragments=4)
    a = _blocks([(0, 0, 0)], [3])
    cache.split(0, a)
    b = _blocks([(1, 0, 0)], [3])
    f1 = _fragment(1, b, cache.split(1, b))
    with pytest.raises(CacheMissError, match="fragment 0"):
        resolve_cached_blocks(f1, lambda s: None)
    with pytest.raises(CacheMissError, match=r"no block at key \[0, 0, 0\]"):
        resolve_cached_blocks(f1, lambda s: _blocks([(5, 5, 5)], [3]))


def test_fragment_validates_reference_fields() -> None:
    b = _blocks([(1, 0, 0)], [3])
    cache = BlockCache(window_fragments=4)
    cache.split(0, _blocks([(0, 0, 0)], [3]))
    split = cache.split(1, b)
    good = _fragment(1, b, split)
    with pytest.raises((ProtoError, ValueError), match="go together"):
        Fragment(**{**dict(good), "cached_block_src_seq": None})
    with pytest.raises((ProtoError, ValueError), match="earlier fragments"):
        Fragment(**{**dict(good), "seq": 0})
    dup = dataclasses.replace(split, ref_keys=split.send.keys.copy()) if len(split.send.keys) else None
    if dup is not None:
        with pytest.raises((ProtoError, ValueError), match="repeat a key"):
            _fragment(1, b, dup)
    with pytest.raises((ProtoError, ValueError), match="differ in length"):
        Fragment(**{**dict(good), "cached_block_src_seq": np.zeros(2, np.int32)})


def test_pipeline_counts_hits_for_a_camera_standing_still() -> None:
    """Exact depth, camera still: fragment 1 is fragment 0 again and travels as references."""
    src = SyntheticSource(SyntheticConfig.from_preset("room", width=80, height=60, frames=1))
    frame = src.frame(0)
    base = EdgeParams(fragment_frames=2, orb_features=0, integrate_width_px=0, integrate_max_gap_frames=0)
    base.tracking.track_width_px = 0

    def run(params: EdgeParams) -> tuple[EdgePipeline, list[Fragment]]:
        pipe = EdgePipeline("e0", src.intrinsics, params)
        out = []
        for i in range(6):
            out += pipe.process(dataclasses.replace(frame, index=i, timestamp_s=i / 30))
        last = pipe.finish()
        assert last is not None
        return pipe, [*out, last]

    # References off: hits counted, every block still sent.
    assert EdgeParams().cache_send_references  # on by default
    counted, plain = run(base.model_copy(update={"cache_send_references": False}))
    assert counted.stats.cache_hits > 0 and all(f.cached_block_keys is None for f in plain)
    assert len(plain[1].block_keys) == len(plain[0].block_keys)
    params = base.model_copy(update={"cache_send_references": True})
    pipe, out = run(params)
    st = pipe.stats
    assert st.cache_hits == counted.stats.cache_hits
    assert st.fragments == 3 and st.cache_accesses > 0
    assert st.cache_hit_ratio == pytest.approx(st.cache_hits / st.cache_accesses)
    assert st.cache_hit_ratio > 0.5  # fragments 1 and 2 are all hits
    assert len(out[1].block_keys) < len(out[0].block_keys) and out[1].cached_block_keys is not None
    assert st.as_dict()["cache_hit_ratio"] == st.cache_hit_ratio
    res = FragmentResolver(params.cache_window_fragments)
    full = [res.expand(decode(encode(f), Fragment)) for f in out]
    a, b = _sorted(fragment_blocks(full[0])), _sorted(fragment_blocks(full[1]))
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.tsdf_q, b.tsdf_q)
    assert np.array_equal(a.color_q, b.color_q)


def test_cloud_rebuilds_references_in_any_arrival_order() -> None:
    """The cloud fuses a fragment sent as references exactly as the same fragment sent whole,
    also when it arrives before the fragment it references (held until that one comes), and
    at finalize fuses what a fragment carries itself if a referenced one never comes."""
    from cloud_node.fusion import CloudFusion, CloudParams

    src = SyntheticSource(SyntheticConfig.from_preset("room", width=80, height=60, frames=1))
    frame = src.frame(0)
    base = EdgeParams(fragment_frames=2, orb_features=0, integrate_width_px=0, integrate_max_gap_frames=0)
    base.tracking.track_width_px = 0

    def fragments(refs: bool) -> list[Fragment]:
        pipe = EdgePipeline("e0", src.intrinsics, base.model_copy(update={"cache_send_references": refs}))
        out = []
        for i in range(6):
            out += pipe.process(dataclasses.replace(frame, index=i, timestamp_s=i / 30))
        return [*out, pipe.finish()]

    whole, delta = fragments(False), fragments(True)
    assert delta[1].cached_block_keys is not None and len(delta[1].block_keys) < len(whole[1].block_keys)

    def fused(frags: list[Fragment]) -> tuple[CloudFusion, list[tuple[np.ndarray, ...]]]:
        """The cloud and the blocks it holds per fragment (what it fuses), in seq order."""
        cf = CloudFusion(CloudParams(loop_closure=False))
        for f in frags:
            cf.add_fragment(decode(encode(f), Fragment))
        recs = cf.edges["e0"].fragments
        return cf, [(recs[s].blocks.keys, recs[s].blocks.tsdf, recs[s].blocks.weight) for s in sorted(recs)]

    def same(x: list[tuple[np.ndarray, ...]], y: list[tuple[np.ndarray, ...]]) -> bool:
        return len(x) == len(y) and all(
            np.array_equal(p, q) for a, b in zip(x, y, strict=True) for p, q in zip(a, b, strict=True)
        )

    _, ref = fused(whole)
    cf, got = fused(delta)
    assert len(ref) == 3 and ref[1][0].shape[0] > 0 and same(got, ref)
    assert cf.stats()["fragments_held"] == 0
    # Out of order: the referencing fragment first is held, then fused when its source comes.
    cf, got = fused([delta[1], delta[2], delta[0]])
    st = cf.stats()
    assert st["fragments_held"] >= 1 and st["fragments_waiting"] == 0 and st["fragments_fused"] == 3
    assert same(got, ref)
    # A source that never comes: held, then fused at finalize with its own blocks, counted.
    cf = CloudFusion(CloudParams(loop_closure=False))
    assert not cf.add_fragment(delta[1]) and cf.stats()["fragments_waiting"] == 1
    assert cf.resolve_held(force=True) == 1
    st = cf.stats()
    assert (
        st["fragments_waiting"] == 0 and st["fragments_refs_unresolved"] == 1 and st["fragments_fused"] == 1
    )
