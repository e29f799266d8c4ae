"""Loop-closure verification and place recognition on synthetic fragments.

Fragments are built the way the cloud receives them: SyntheticSource frames (160×120, Kinect-like
depth noise) through an EdgePipeline, two frames each. The sequence runs two laps, so frame
120 + s sees what frame s saw; each fragment's frame is its first camera, so ground-truth
relative transforms come from the source's poses.
"""

from __future__ import annotations

import os
import time

import numpy as np
import open3d as o3d
import pytest

from cloud_node.loop_closure import (
    FragmentKeypoints,
    LoopClosureError,
    LoopParams,
    _residuals_sq,
    degeneracy_ratio,
    fragment_point_cloud,
    kabsch,
    match_descriptors,
    ransac_rigid,
    surface_overlap,
    verify_candidate,
)
from cloud_node.place_recognition import (
    PlaceIndex,
    PlaceParams,
    PlaceRecognitionError,
    Vocabulary,
    hamming,
)
from cloud_node.posegraph import so3_exp
from edge_node.pipeline import EdgeParams, EdgePipeline
from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource

LAP = 120
DB_STARTS = (0, 20, 40, 60, 80, 100)  # lap 1, 60° of heading apart: little mutual overlap
QUERY_STARTS = (20, 40, 80, 100)  # revisited on lap 2, two frames (6°) later


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.fixture(scope="module")
def scene():
    cfg = SyntheticConfig.from_preset(
        "room", width=160, height=120, frames=2 * LAP, laps=2.0, depth_noise=True
    )
    src = SyntheticSource(cfg)

    def fragment(start: int):
        pipe = EdgePipeline("e", src.intrinsics, EdgeParams(fragment_frames=2))
        for i in (start, start + 1):
            assert pipe.process(src.frame(i)) == []
        frag = pipe.finish()
        assert frag is not None
        np.testing.assert_allclose(frag.T_edge_frag, np.eye(4))
        return frag

    db = {s: fragment(s) for s in DB_STARTS}
    queries = {s: fragment(LAP + s + 2) for s in QUERY_STARTS}
    pcds = {("db", s): fragment_point_cloud(f) for s, f in db.items()}
    pcds |= {("q", s): fragment_point_cloud(f) for s, f in queries.items()}
    return {"src": src, "gt": src.poses, "db": db, "queries": queries, "pcds": pcds}


# ------------------------------------------------------------------------------ surfaces
def test_fragment_point_cloud_lies_on_the_scene(scene):
    pcd = scene["pcds"][("db", 40)]
    assert len(pcd.points) > 2000 and pcd.has_normals()
    world = np.asarray(pcd.points) @ scene["gt"][40][:3, :3].T + scene["gt"][40][:3, 3]
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(scene["src"].scene_mesh()))
    d = rc.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
    assert np.median(d) < 0.01 and np.percentile(d, 90) < 0.02


def _sorted_rows(pcd: o3d.geometry.PointCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    P, N, C = (np.asarray(a) for a in (pcd.points, pcd.normals, pcd.colors))
    order = np.lexsort(np.round(P, 5).T[::-1])
    return P[order], N[order], C[order]


def test_compiled_surface_points_are_open3ds(scene, monkeypatch):
    """The compiled zero-crossing extraction gives the points and colours Open3D's grid
    extraction gives, and the same normals except where a gradient meets a missing block
    (Open3D then keeps the component of the axis it looked at before); blocks spread too wide
    for its lookup table go through Open3D."""
    from cloud_node import kernels
    from edge_node.blocks import QuantisedBlocks, dequantise

    if not kernels.usable():
        why = "numba is not installed, is disabled (EDGERECON_NUMBA=0) or cannot compile here"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{why}: it is a dependency")
        pytest.skip(f"{why}: only Open3D's extraction is used")
    frag = scene["db"][40]
    blocks = dequantise(
        QuantisedBlocks(frag.block_keys, frag.tsdf_q, frag.weight_q, frag.color_q),
        frag.voxel_size_m,
        frag.block_resolution,
        frag.sdf_trunc_m,
    )
    compiled = fragment_point_cloud(blocks)
    monkeypatch.setattr(kernels, "usable", lambda: False)
    reference = fragment_point_cloud(blocks)
    monkeypatch.undo()
    P, N, C = _sorted_rows(compiled)
    Pr, Nr, Cr = _sorted_rows(reference)
    assert len(P) == len(Pr) > 2000
    np.testing.assert_allclose(P, Pr, atol=1e-6)
    np.testing.assert_allclose(C, Cr, atol=1e-6)
    differ = np.abs(N - Nr).max(axis=1) > 1e-5
    assert differ.mean() < 1e-3
    # Blocks thousands of blocks apart: no table; Open3D's extraction, the same points.
    far = dequantise(
        QuantisedBlocks(
            np.concatenate([frag.block_keys, frag.block_keys[:1] + 3000]),
            np.concatenate([frag.tsdf_q, frag.tsdf_q[:1]]),
            np.concatenate([frag.weight_q, frag.weight_q[:1]]),
            np.concatenate([frag.color_q, frag.color_q[:1]]),
        ),
        frag.voxel_size_m,
        frag.block_resolution,
        frag.sdf_trunc_m,
    )
    ok, *_ = kernels.surface_points(far.keys.astype(np.int32), far.tsdf, far.weight, far.color, 0.5)
    assert not ok
    assert len(fragment_point_cloud(far).points) > len(P)


# ------------------------------------------------------------------------------ verification
def test_overlapping_fragments_verify_with_the_true_transform(scene):
    a, b = scene["db"][40], scene["queries"][40]
    res = verify_candidate(
        FragmentKeypoints.from_fragment(a),
        FragmentKeypoints.from_fragment(b),
        scene["pcds"][("db", 40)],
        scene["pcds"][("q", 40)],
    )
    print(f"\nverify overlapping: {res.reason}; {res.seconds * 1e3:.0f} ms")
    assert res.success, res.reason
    T_gt = np.linalg.inv(scene["gt"][40]) @ scene["gt"][LAP + 40 + 2]
    E = np.linalg.inv(T_gt) @ res.T_a_b
    assert np.linalg.norm(E[:3, 3]) < 0.02
    assert _angle_deg(E[:3, :3]) < 1.0
    assert res.n_inliers >= LoopParams().min_inliers and res.fitness >= LoopParams().min_fitness
    info = res.information
    assert info.shape == (6, 6) and np.allclose(info, info.T)
    assert np.linalg.eigvalsh(info)[0] > 0
    # Open3D's convention: the translation block is the number of correspondences times I.
    np.testing.assert_allclose(info[3:, 3:], info[5, 5] * np.eye(3))
    assert surface_overlap(scene["pcds"][("db", 40)], scene["pcds"][("q", 40)], res.T_a_b, 0.02) > 0.5


# Loose matching lets wrong candidates through to RANSAC and the surface checks, which must
# then reject them on geometry.
LOOSE = LoopParams(ratio=1.0, mutual=False, max_hamming=256, min_inliers=4, min_inlier_ratio=0.0)


@pytest.mark.parametrize(
    ("sa", "sb", "params"),
    [(40, 100, None), (0, 60, None), (20, 80, None), (40, 100, LOOSE), (0, 60, LOOSE), (80, 100, LOOSE)],
)
def test_non_overlapping_fragments_are_rejected(scene, sa: int, sb: int, params: LoopParams | None):
    res = verify_candidate(
        FragmentKeypoints.from_fragment(scene["db"][sa]),
        FragmentKeypoints.from_fragment(scene["db"][sb]),
        scene["pcds"][("db", sa)],
        scene["pcds"][("db", sb)],
        params,
    )
    assert not res.success
    assert np.all(res.information == 0)
    if params is LOOSE:
        assert res.n_matches >= LOOSE.min_inliers
        assert any(w in res.reason for w in ("RANSAC", "overlaps", "ICP")), res.reason
    else:
        # Refused early: too few descriptor matches, or matches that agree on no rigid motion.
        assert "descriptor matches" in res.reason or "RANSAC inliers" in res.reason, res.reason


def _planes_cloud(normals_offsets, extent_m: float = 1.0, step_m: float = 0.02) -> o3d.geometry.PointCloud:
    """Points on the squares n·x = d (within the cube [-extent, extent]³) with normals."""
    g = np.arange(-extent_m, extent_m, step_m)
    u, v = np.meshgrid(g, g)
    pts, nrm = [], []
    for n, d in normals_offsets:
        n = np.asarray(n, float)
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        p = n * d + u.reshape(-1, 1) * a + v.reshape(-1, 1) * b
        pts.append(p)
        nrm.append(np.tile(n, (len(p), 1)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    pcd.normals = o3d.utility.Vector3dVector(np.concatenate(nrm))
    return pcd


def _synthetic_pair(pcd_a: o3d.geometry.PointCloud, T_a_b: np.ndarray, n_kp: int = 80, seed: int = 0):
    """Keypoints sampled on a's surface, the same points (and descriptors) seen from b."""
    rng = np.random.default_rng(seed)
    pa = np.asarray(pcd_a.points)
    pick = rng.choice(len(pa), n_kp, replace=False)
    desc = rng.integers(0, 256, (n_kp, 32), dtype=np.uint8)
    T_b_a = np.linalg.inv(T_a_b)
    kp_a = FragmentKeypoints(pa[pick], desc)
    kp_b = FragmentKeypoints(pa[pick] @ T_b_a[:3, :3].T + T_b_a[:3, 3], desc)
    pcd_b = o3d.geometry.PointCloud(pcd_a).transform(T_b_a)
    return kp_a, kp_b, pcd_b


def test_planar_only_alignment_is_rejected_as_degenerate():
    pcd_a = _planes_cloud([((0.0, 0.0, 1.0), 2.0)])
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.05, 0.0]
    kp_a, kp_b, pcd_b = _synthetic_pair(pcd_a, T)
    res = verify_candidate(kp_a, kp_b, pcd_a, pcd_b)
    assert not res.success
    assert "degenerate" in res.reason
    assert res.eigen_ratio < LoopParams().min_eigen_ratio


def test_corner_alignment_is_accepted_exactly():
    pcd_a = _planes_cloud([((1.0, 0.0, 0.0), -1.0), ((0.0, 1.0, 0.0), -1.0), ((0.0, 0.0, 1.0), -1.0)])
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([[0.05, -0.1, 0.2]]))[0]
    T[:3, 3] = [0.12, -0.07, 0.04]
    kp_a, kp_b, pcd_b = _synthetic_pair(pcd_a, T, seed=1)
    res = verify_candidate(kp_a, kp_b, pcd_a, pcd_b)
    assert res.success, res.reason
    E = np.linalg.inv(T) @ res.T_a_b
    assert np.linalg.norm(E[:3, 3]) < 1e-3 and _angle_deg(E[:3, :3]) < 0.05
    assert res.eigen_ratio > 0.05


def test_ransac_recovers_transform_among_outliers():
    rng = np.random.default_rng(3)
    pb = rng.uniform(-1.5, 1.5, (120, 3))
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([[0.3, -0.2, 1.0]]))[0]
    T[:3, 3] = [0.5, -1.0, 0.2]
    pa = pb @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.005, pb.shape)
    outliers = rng.choice(120, 60, replace=False)
    pa[outliers] = rng.uniform(-2, 2, (60, 3))
    T_est, mask = ransac_rigid(pb, pa, 0.05, seed=0)
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 0.01
    assert _angle_deg(T_est[:3, :3] @ T[:3, :3].T) < 0.5
    truth = np.ones(120, bool)
    truth[outliers] = False
    assert (mask == truth).mean() > 0.95
    np.testing.assert_allclose(kabsch(pb[truth], pb[truth] @ T[:3, :3].T + T[:3, 3]), T, atol=1e-9)


def test_ransac_scores_every_hypothesis_like_moving_the_points():
    """The one-GEMM residuals equal moving every point under every hypothesis."""
    rng = np.random.default_rng(5)
    pb, pa = rng.uniform(-3, 3, (70, 3)), rng.uniform(-3, 3, (70, 3))
    T = np.tile(np.eye(4), (40, 1, 1))
    T[:, :3, :3] = so3_exp(rng.normal(size=(40, 3)))
    T[:, :3, 3] = rng.normal(size=(40, 3))
    moved = np.stack([pb @ t[:3, :3].T + t[:3, 3] for t in T])
    direct = np.sum((moved - pa[None]) ** 2, axis=2)
    np.testing.assert_allclose(_residuals_sq(T, pb, pa), direct, atol=1e-9)


def test_descriptor_matching_ratio_and_mutual():
    rng = np.random.default_rng(4)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = a[::-1].copy()
    flip = rng.integers(0, 256, b.shape, dtype=np.uint8) & 0x01  # flip a few low bits
    b ^= flip
    pairs = match_descriptors(a, b)
    assert len(pairs) == 50
    assert np.all(pairs[:, 0] == 49 - pairs[:, 1])
    # A duplicated descriptor in a makes the ratio test ambiguous: that match is dropped.
    a2 = np.vstack([a, a[:1]])
    assert 49 not in set(match_descriptors(a2, b)[:, 1].tolist())


def test_bad_keypoints_raise():
    with pytest.raises(LoopClosureError, match="shape"):
        FragmentKeypoints(np.zeros((5, 2)), np.zeros((5, 32), np.uint8))
    with pytest.raises(LoopClosureError, match="uint8"):
        FragmentKeypoints(np.zeros((5, 3)), np.zeros((5, 32), np.float32))
    with pytest.raises(LoopClosureError, match="PointCloud"):
        kp = FragmentKeypoints(np.zeros((5, 3)), np.zeros((5, 32), np.uint8))
        verify_candidate(kp, kp, np.zeros((3, 3)), o3d.geometry.PointCloud())
    assert degeneracy_ratio(np.zeros((3, 3)), np.ones((3, 3))) == 0.0


# ------------------------------------------------------------------------------ place recognition
def test_revisited_place_ranks_first(scene):
    index = PlaceIndex(PlaceParams())
    for s, frag in scene["db"].items():
        assert index.add(("e", s), frag.descriptors)
    for s, frag in scene["queries"].items():
        t0 = time.perf_counter()
        ranked = index.query(frag.descriptors, k=3)
        ms = (time.perf_counter() - t0) * 1e3
        print(f"\nquery {s}: {[(k[1], round(v, 3)) for k, v in ranked]} in {ms:.1f} ms")
        assert ranked[0][0] == ("e", s)
        assert ranked[0][1] > ranked[1][1]
        # Excluding the best (e.g. as a temporal neighbour) hands back the rest in order.
        rest = index.query(frag.descriptors, k=2, exclude={("e", s)})
        assert [k for k, _ in rest] == [k for k, _ in ranked[1:3]]
        same_place = ("e", s)
        assert index.query(frag.descriptors, k=3, exclude=same_place.__eq__)[0][0] != same_place
    assert index.trained and len(index) == len(DB_STARTS)


def test_vocabulary_recovers_clusters():
    rng = np.random.default_rng(5)
    centres = rng.integers(0, 256, (8, 32), dtype=np.uint8)
    noisy = []
    for c in centres:
        bits = np.unpackbits(np.tile(c, (60, 1)), axis=1)
        flips = rng.random(bits.shape) < 0.05  # ~13 of 256 bits
        noisy.append(np.packbits(bits ^ flips, axis=1))
    vocab = Vocabulary.train(np.concatenate(noisy), 8, seed=0)
    d = hamming(vocab.words, centres)
    assert np.all(d.min(axis=1) <= 4)  # every word is (almost) a true centre
    assert len(set(d.argmin(axis=1).tolist())) == 8  # and every centre has one
    words = vocab.quantise(np.concatenate(noisy))
    assert len(np.unique(words)) == 8


def test_index_is_fast_for_hundreds_of_fragments():
    rng = np.random.default_rng(6)
    places = rng.integers(0, 256, (400, 300, 32), dtype=np.uint8)
    index = PlaceIndex(PlaceParams(n_words=256, train_max_descriptors=8000))
    t0 = time.perf_counter()
    for i, d in enumerate(places):
        index.add(i, d)
    add_s = time.perf_counter() - t0
    q = places[123].copy()
    q[:, 0] ^= 1  # one bit off: mostly the same words
    t0 = time.perf_counter()
    for _ in range(20):
        ranked = index.query(q, k=5)
    query_ms = (time.perf_counter() - t0) / 20 * 1e3
    print(f"\n400 fragments × 300 descriptors: add+train {add_s:.2f} s, query {query_ms:.2f} ms")
    assert ranked[0][0] == 123
    assert query_ms < 100.0


def test_index_input_errors_and_removal():
    index = PlaceIndex(PlaceParams(train_min_descriptors=50, n_words=8))
    with pytest.raises(PlaceRecognitionError, match="uint8"):
        index.add("x", np.zeros((20, 32), np.float32))
    assert index.query(np.zeros((5, 32), np.uint8)) == []  # empty index
    rng = np.random.default_rng(7)
    assert not index.add("tiny", rng.integers(0, 256, (3, 32), dtype=np.uint8))  # too few to index
    d = rng.integers(0, 256, (60, 32), dtype=np.uint8)
    index.add("a", d)
    index.add("b", rng.integers(0, 256, (60, 32), dtype=np.uint8))
    with pytest.raises(PlaceRecognitionError, match="already"):
        index.add("a", d)
    assert index.query(d, k=1)[0][0] == "a"
    index.remove("a")
    assert "a" not in index and all(k != "a" for k, _ in index.query(d, k=5))
    with pytest.raises(PlaceRecognitionError, match="not indexed"):
        index.remove("a")
    with pytest.raises(PlaceRecognitionError, match="k must"):
        index.query(d, k=0)
