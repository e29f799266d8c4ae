"""TSDF fusion on analytic surfaces: fragments (edge) and the resampling global model (cloud).

Depth is rendered analytically (ray/plane and ray/sphere intersections) for a 160×120 pinhole
camera, so every expected surface is known exactly.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cloud_node.global_model import GlobalModelError, GlobalTSDF
from edge_node.blocks import (
    BlockSet,
    BlockSetError,
    QuantisedBlocks,
    concat,
    decode_keys,
    dequantise,
    encode_keys,
    quantise,
    subset,
)
from edge_node.fusion import BlockBudgetExceededError, FragmentVolume, FusionError, FusionParams

W, H = 160, 120
K = np.array([[140.0, 0.0, 79.5], [0.0, 140.0, 59.5], [0.0, 0.0, 1.0]])
VOXEL_M = 0.02
PARAMS = FusionParams(voxel_size_m=VOXEL_M, block_resolution=8, sdf_trunc_m=0.08, block_count=4000)
SPHERE_C = np.array([0.05, -0.03, 1.0])  # in the fragment frame (= first camera's frame)
SPHERE_R = 0.3


# ---------------------------------------------------------------- analytic rendering helpers
def _rays_cam() -> np.ndarray:
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def render_plane(T_world_cam: np.ndarray, n: np.ndarray, d0: float) -> np.ndarray:
    """Depth (z in camera) of the plane n·X = d0 (world frame); 0 where not hit in front."""
    n = n / np.linalg.norm(n)
    D = _rays_cam() @ T_world_cam[:3, :3].T
    C = T_world_cam[:3, 3]
    denom = D @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (d0 - n @ C) / denom
    return np.where(np.isfinite(s) & (s > 0), s, 0.0).astype(np.float32)


def render_sphere(T_world_cam: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Depth of the near intersection with the sphere |X - c| = r; 0 where the ray misses."""
    D = _rays_cam() @ T_world_cam[:3, :3].T
    oc = T_world_cam[:3, 3] - c
    a = np.sum(D * D, axis=-1)
    b = 2.0 * D @ oc
    cc = oc @ oc - r * r
    disc = b * b - 4 * a * cc
    s = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where((disc > 0) & (s > 0), s, 0.0).astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` looking at ``target`` (z forward, y down)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def rot_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * Kx @ Kx


def sphere_views(center: np.ndarray, yaw_deg: list[float], dist_m: float = 0.9) -> list[np.ndarray]:
    """Camera poses on a horizontal circle around ``center``, yaw 0 = looking along +z."""
    poses = []
    for yaw in np.deg2rad(yaw_deg):
        eye = center + dist_m * np.array([-np.sin(yaw), 0.0, -np.cos(yaw)])
        poses.append(look_at(eye, center))
    return poses


def sphere_fragment(
    center_world: np.ndarray, T_world_cams: list[np.ndarray], params: FusionParams = PARAMS
) -> tuple[FragmentVolume, np.ndarray]:
    """A fragment whose frame is its first camera's; returns it and T_world_frag."""
    T_world_frag = T_world_cams[0]
    T_frag_world = np.linalg.inv(T_world_frag)
    vol = FragmentVolume(params)
    for T_wc in T_world_cams:
        depth = render_sphere(T_wc, center_world, SPHERE_R)
        color = np.zeros((H, W, 3), np.uint8)
        color[..., 0] = 200
        color[..., 1] = 80
        color[..., 2] = 20
        vol.integrate(depth, color, K, T_frag_world @ T_wc)
    return vol, T_world_frag


def sphere_dist_vox(points: np.ndarray, center: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(points - center, axis=1) - SPHERE_R) / VOXEL_M


@pytest.fixture(scope="module")
def sphere_frag() -> tuple[FragmentVolume, np.ndarray]:
    """Sphere seen by five cameras within ±40° yaw; fragment frame = world frame."""
    poses = sphere_views(SPHERE_C, [0.0, -40.0, -20.0, 20.0, 40.0])
    T0_inv = np.linalg.inv(poses[0])
    # Express everything relative to the first camera, so the fragment frame is the world here.
    poses = [T0_inv @ P for P in poses]
    vol, T_world_frag = sphere_fragment(T0_inv[:3, :3] @ SPHERE_C + T0_inv[:3, 3], poses)
    assert np.allclose(T_world_frag, np.eye(4))
    return vol, T0_inv[:3, :3] @ SPHERE_C + T0_inv[:3, 3]


# ---------------------------------------------------------------- blocks
def test_layout_and_voxel_position_convention() -> None:
    """Arrays are [z,y,x] and voxel v sits at v·voxel_size (checked on a fronto-parallel plane).

    Depth is valid only for u ≥ 100, v ≤ 40 (x > 0, y < 0 in the camera), so observed voxels
    must lie on that side: a transposed layout or half-voxel offset fails this.
    """
    z_plane = 1.013
    depth = np.full((H, W), z_plane, np.float32)
    depth[:, :100] = 0
    depth[41:, :] = 0
    vol = FragmentVolume(PARAMS)
    vol.integrate(depth, None, K, np.eye(4))
    blocks = vol.extract_blocks()
    pos = blocks.voxel_positions_m()[blocks.weight > 0]
    tsdf = blocks.tsdf[blocks.weight > 0]
    assert pos.shape[0] > 1000
    expected = np.minimum((z_plane - pos[:, 2]) / PARAMS.sdf_trunc_m, 1.0)
    assert np.max(np.abs(tsdf - expected)) < 1e-4
    u = K[0, 0] * pos[:, 0] / pos[:, 2] + K[0, 2]
    v = K[1, 1] * pos[:, 1] / pos[:, 2] + K[1, 2]
    assert u.min() > 99.0 - 1.0 and v.max() < 41.0 + 1.0
    # The flattened in-block index is x + y·R + z·R²: the [z,y,x] C-order of the arrays.
    R = blocks.block_resolution
    idx = blocks.voxel_indices()
    assert np.array_equal(idx[0, 1, 2, 3] - blocks.keys[0] * R, [3, 2, 1])


def test_key_codes_round_trip_and_sort_like_tuples() -> None:
    rng = np.random.default_rng(0)
    keys = rng.integers(-5000, 5000, size=(1000, 3))
    assert np.array_equal(decode_keys(encode_keys(keys)), keys)
    order = np.argsort(encode_keys(keys))
    assert np.array_equal(keys[order], keys[np.lexsort(keys.T[::-1])])
    with pytest.raises(BlockSetError):
        encode_keys(np.array([[1 << 21, 0, 0]]))


def test_quantise_round_trip_error_bounded(sphere_frag: tuple[FragmentVolume, np.ndarray]) -> None:
    vol, _ = sphere_frag
    blocks = vol.extract_blocks()
    q = quantise(blocks)
    assert q.tsdf_q.dtype == np.int8 and q.weight_q.dtype == np.uint8 and q.color_q.dtype == np.uint8
    assert q.nbytes * 3 < blocks.nbytes
    back = dequantise(q, blocks.voxel_size_m, blocks.block_resolution, blocks.sdf_trunc_m)
    assert np.array_equal(back.keys, blocks.keys)
    err_trunc = np.abs(back.tsdf - blocks.tsdf).max()
    assert err_trunc <= 0.5 / 127 + 1e-6
    assert err_trunc > 0  # the bound is tight enough to matter: quantisation did change values
    assert np.array_equal(back.weight, blocks.weight)  # integer weights ≤ 255: lossless
    assert np.abs(back.color - blocks.color).max() <= 0.5 + 1e-3
    with pytest.raises(BlockSetError):
        dequantise(q, blocks.voxel_size_m, 16, blocks.sdf_trunc_m)


def test_blockset_validation_subset_concat() -> None:
    R = 4
    rng = np.random.default_rng(1)

    def make(keys: np.ndarray) -> BlockSet:
        n = len(keys)
        return BlockSet(
            0.02,
            R,
            0.08,
            keys,
            rng.uniform(-1, 1, (n, R, R, R)),
            rng.integers(0, 9, (n, R, R, R)).astype(np.float32),
            rng.uniform(0, 255, (n, R, R, R, 3)),
        )

    a = make(np.array([[0, 0, 0], [1, 2, 3]]))
    b = make(np.array([[-1, 0, 5]]))
    ab = concat([a, b])
    assert len(ab) == 3 and ab.keys.dtype == np.int32
    s = subset(ab, np.array([False, True, True]))
    assert np.array_equal(s.keys, [[1, 2, 3], [-1, 0, 5]])
    assert np.array_equal(subset(ab, np.array([2])).tsdf, b.tsdf)
    with pytest.raises(BlockSetError):
        concat([a, a])
    with pytest.raises(BlockSetError):
        BlockSet(0.02, R, 0.08, a.keys, a.tsdf[:, :2], a.weight, a.color)
    with pytest.raises(BlockSetError):
        subset(ab, np.array([True]))
    with pytest.raises(BlockSetError):
        QuantisedBlocks(a.keys, a.tsdf, a.weight, a.color)


# ---------------------------------------------------------------- fragment volume
def test_fragment_integrates_tilted_plane() -> None:
    n = np.array([0.3, -0.2, -1.0])
    n = n / np.linalg.norm(n)
    d0 = -1.2
    vol = FragmentVolume(PARAMS)
    T_frag_cam = np.eye(4)
    touched = 0
    for dx in (0.0, 0.03, -0.03):
        T_frag_cam[:3, 3] = [dx, 0.0, 0.0]
        depth = render_plane(T_frag_cam, n, d0)
        touched = vol.integrate(depth, None, K, T_frag_cam)
    assert touched > 0 and vol.frame_count == 3
    pcd = vol.point_cloud()
    pts = np.asarray(pcd.points)
    assert len(pts) > 5000 and pcd.has_normals() and not pcd.has_colors()
    dist_vox = np.abs(pts @ n - d0) / VOXEL_M
    assert dist_vox.mean() < 0.1  # brief asks < 0.3; measured 0.03
    normals = np.asarray(pcd.normals)
    assert np.median(np.abs(normals @ n)) > 0.99


def test_fragment_sphere_mesh_on_sphere(sphere_frag: tuple[FragmentVolume, np.ndarray]) -> None:
    vol, center = sphere_frag
    mesh = vol.mesh()
    v = np.asarray(mesh.vertices)
    assert len(v) > 1000 and len(mesh.triangles) > 1500
    assert sphere_dist_vox(v, center).mean() < 0.25  # brief asks < 0.5; measured 0.11
    colors = np.asarray(mesh.vertex_colors)
    assert np.allclose(np.median(colors, axis=0), [200 / 255, 80 / 255, 20 / 255], atol=0.01)


def test_fragment_bookkeeping_budget_clamp_reset() -> None:
    params = FusionParams(voxel_size_m=VOXEL_M, block_resolution=8, sdf_trunc_m=0.08, weight_max=3)
    vol = FragmentVolume(params)
    depth = render_sphere(np.eye(4), SPHERE_C, SPHERE_R)
    vol.integrate(depth, None, K, np.eye(4))
    vol.integrate(depth, None, K, np.eye(4))
    assert vol.extract_blocks().weight.max() == 2.0  # Open3D adds exactly 1 per frame
    for _ in range(3):
        n = vol.integrate(depth, None, K, np.eye(4))
    blocks = vol.extract_blocks()
    assert blocks.weight.max() == 3.0  # clamped, so uint8 quantisation stays lossless
    assert len(vol.touched_keys()) == n == vol.block_count() >= len(blocks) > 0
    assert np.isin(encode_keys(blocks.keys), encode_keys(vol.touched_keys())).all()
    some = vol.extract_blocks(only_keys=np.vstack([blocks.keys[:3], [[999, 999, 999]]]))
    assert len(some) == 3
    vol.reset()
    assert vol.block_count() == 0 and len(vol.touched_keys()) == 0 and len(vol.extract_blocks()) == 0
    assert len(vol.point_cloud().points) == 0

    tiny = FragmentVolume(FusionParams(voxel_size_m=VOXEL_M, block_resolution=8, block_count=10))
    with pytest.raises(BlockBudgetExceededError):
        tiny.integrate(depth, None, K, np.eye(4))
    assert tiny.block_count() == 0  # unchanged
    with pytest.raises(FusionError):
        vol.integrate(depth, np.zeros((H, W, 3), np.float32), K, np.eye(4))
    with pytest.raises(FusionError):
        vol.integrate(depth, None, K, 2 * np.eye(4))
    with pytest.raises(ValueError):
        FusionParams(block_resolution=12)
    with pytest.raises(ValueError):
        FusionParams(voxel_size_m=0.02, sdf_trunc_m=0.01)


def test_reset_volume_extracts_exactly_like_a_fresh_one() -> None:
    """``reset`` reuses the grid's memory: stale voxels of the last fragment must not leak in."""
    reused = FragmentVolume(PARAMS)
    for T in sphere_views(SPHERE_C, [0.0, 30.0]):  # a first fragment, then reset
        reused.integrate(render_sphere(T, SPHERE_C, SPHERE_R), np.full((H, W, 3), 90, np.uint8), K, T)
    before = reused.block_count()
    reused.reset()
    fresh = FragmentVolume(PARAMS)
    # The second fragment overlaps part of the first one's blocks and adds new ones.
    for T in sphere_views(SPHERE_C, [20.0, -30.0]):
        depth = render_sphere(T, SPHERE_C, SPHERE_R)
        color = np.full((H, W, 3), 200, np.uint8)
        assert reused.integrate(depth, color, K, T) == fresh.integrate(depth, color, K, T)
    a, b = reused.extract_blocks(), fresh.extract_blocks()
    assert before > 0 and len(a) == len(b) > 0
    assert np.array_equal(encode_keys(a.keys), np.sort(encode_keys(a.keys)))  # ordered by key
    for name in ("keys", "tsdf", "weight", "color"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# ---------------------------------------------------------------- global model
def _global() -> GlobalTSDF:
    return GlobalTSDF(PARAMS.voxel_size_m, PARAMS.block_resolution, PARAMS.sdf_trunc_m, block_count=20000)


def test_global_identity_pose_reproduces_fragment(sphere_frag: tuple[FragmentVolume, np.ndarray]) -> None:
    vol, _ = sphere_frag
    blocks = vol.extract_blocks()
    g = _global()
    touched = g.fuse(blocks, np.eye(4))
    assert touched == g.block_count() > 0
    frag_pts = np.asarray(vol.point_cloud().points)
    glob_pts = np.asarray(g.extract_point_cloud().points)
    assert abs(len(glob_pts) - len(frag_pts)) < 0.02 * len(frag_pts)
    d, _ = cKDTree(frag_pts).query(glob_pts)
    assert np.percentile(d, 99) < 1e-4
    # Voxel values themselves are copied exactly at every near-surface voxel.
    world = g.extract_blocks()
    codes_f = encode_keys(blocks.keys)
    codes_w = encode_keys(world.keys)
    common, i_f, i_w = np.intersect1d(codes_f, codes_w, return_indices=True)
    assert len(common) == len(world)
    band = (blocks.weight[i_f] > 0) & (np.abs(blocks.tsdf[i_f]) < 1)
    assert np.allclose(world.tsdf[i_w][band], blocks.tsdf[i_f][band], atol=1e-6)
    assert np.allclose(world.weight[i_w][band], blocks.weight[i_f][band], atol=1e-4)


def test_global_rotated_fragment_lies_on_transformed_sphere(
    sphere_frag: tuple[FragmentVolume, np.ndarray],
) -> None:
    """The key resampling test: 30° about an oblique axis plus a non-voxel-multiple shift."""
    vol, center_frag = sphere_frag
    T = np.eye(4)
    T[:3, :3] = rot_axis_angle(np.array([1.0, 2.0, 3.0]), np.deg2rad(30.0))
    T[:3, 3] = [0.373, -0.211, 0.557]
    g = _global()
    g.fuse(vol.extract_blocks(), T)
    center_world = T[:3, :3] @ center_frag + T[:3, 3]
    mesh = g.extract_mesh()
    v = np.asarray(mesh.vertices)
    frag_v = np.asarray(vol.mesh().vertices)
    assert len(v) > 0.8 * len(frag_v)
    dist = sphere_dist_vox(v, center_world)
    # Brief asks mean < 0.6; measured 0.09 (p95 0.23). Tighter, so a half-voxel shift fails.
    assert dist.mean() < 0.25
    assert np.percentile(dist, 95) < 0.6
    assert mesh.has_vertex_colors()
    assert np.allclose(
        np.median(np.asarray(mesh.vertex_colors), axis=0), [200 / 255, 80 / 255, 20 / 255], atol=0.02
    )
    # Wrong pose (the identity) must not pass the same check: the test can fail.
    assert sphere_dist_vox(v, center_frag).mean() > 5


def test_global_fuse_then_remove_leaves_nothing(sphere_frag: tuple[FragmentVolume, np.ndarray]) -> None:
    vol, _ = sphere_frag
    blocks = vol.extract_blocks()
    T = np.eye(4)
    T[:3, :3] = rot_axis_angle(np.array([0.0, 1.0, 1.0]), np.deg2rad(20.0))
    T[:3, 3] = [0.011, 0.2, -0.05]
    g = _global()
    g.fuse(blocks, T)
    assert g.block_count() > 0
    g.fuse(blocks, T, sign=-1.0)
    assert g.block_count() == 0
    assert len(g.extract_point_cloud().points) == 0

    # Re-fusion after a pose change: add under T, add another copy, remove the first: equals
    # the second alone.
    T2 = np.eye(4)
    T2[:3, 3] = [0.1, 0.0, 0.0]
    ref = _global()
    ref.fuse(blocks, T2)
    g.fuse(blocks, T)
    g.fuse(blocks, T2)
    g.fuse(blocks, T, sign=-1.0)
    assert g.block_count() == ref.block_count()
    a, b = g.extract_blocks(), ref.extract_blocks()
    oa, ob = np.argsort(encode_keys(a.keys)), np.argsort(encode_keys(b.keys))
    assert np.array_equal(a.keys[oa], b.keys[ob])
    assert np.abs(a.weight[oa] - b.weight[ob]).max() < 1e-3
    observed = b.weight[ob] > 0
    assert np.abs(a.tsdf[oa] - b.tsdf[ob])[observed].max() < 1e-3


def test_two_fragments_fuse_into_one_surface_and_wrong_pose_doubles_it() -> None:
    """Two fragments from different views under their true poses agree; 5 cm off, they do not."""
    center = np.array([0.2, 0.1, 1.5])
    frag_a, T_world_a = sphere_fragment(center, sphere_views(center, [0.0, -15.0, 15.0]))
    frag_b, T_world_b = sphere_fragment(center, sphere_views(center, [50.0, 35.0, 65.0]))
    blocks_a, blocks_b = frag_a.extract_blocks(), frag_b.extract_blocks()

    def fuse(parts: list[tuple[BlockSet, np.ndarray]]) -> np.ndarray:
        g = _global()
        for blocks, T in parts:
            g.fuse(blocks, T)
        return np.asarray(g.extract_point_cloud().points)

    pts_a = fuse([(blocks_a, T_world_a)])
    tree_a = cKDTree(pts_a)
    wrong_T = T_world_b.copy()
    wrong_T[:3, 3] += [0.05 / np.sqrt(2), 0.0, 0.05 / np.sqrt(2)]
    stats = {}
    for name, T_b in (("true", T_world_b), ("wrong", wrong_T)):
        # Agreement where the two fragments overlap: B's surface against A's, both in the world.
        d_ab, _ = tree_a.query(fuse([(blocks_b, T_b)]))
        overlap = d_ab < 0.1
        assert overlap.mean() > 0.3
        fused = sphere_dist_vox(fuse([(blocks_a, T_world_a), (blocks_b, T_b)]), center)
        stats[name] = (np.median(d_ab[overlap]) / VOXEL_M, fused.mean(), np.percentile(fused, 95))
    ab, mean, p95 = stats["true"]
    assert ab < 0.5 and mean < 0.3 and p95 < 0.6  # one thin shell (measured: 0.22, 0.11, 0.29)
    ab, mean, p95 = stats["wrong"]
    assert ab > 1.5 and mean > 0.5 and p95 > 1.5  # two shells (measured: 2.3, 0.79, 1.9)


def test_global_grid_growth_keeps_values(
    sphere_frag: tuple[FragmentVolume, np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Starting from a tiny allocation, the hash map grows (reallocating the attribute views)."""
    import edge_node.fusion as fusion

    vol, _ = sphere_frag
    blocks = vol.extract_blocks()
    T = np.eye(4)
    T[:3, :3] = rot_axis_angle(np.array([1.0, 0.0, 1.0]), np.deg2rad(25.0))
    ref = _global()
    ref.fuse(blocks, T)
    monkeypatch.setattr(fusion, "_INITIAL_VOXELS", 4 * PARAMS.block_resolution**3)
    small = _global()
    small.fuse(subset(blocks, np.arange(len(blocks)) % 2 == 0), T)
    small.fuse(subset(blocks, np.arange(len(blocks)) % 2 == 1), T)
    small.fuse(blocks, T)
    small.fuse(subset(blocks, np.arange(len(blocks)) % 2 == 0), T, sign=-1.0)
    small.fuse(subset(blocks, np.arange(len(blocks)) % 2 == 1), T, sign=-1.0)
    pts_ref = np.asarray(ref.extract_point_cloud().points)
    pts = np.asarray(small.extract_point_cloud().points)
    # Fusing halves of a fragment is not identical to fusing it whole near the halves' seams
    # (interpolation sees fewer neighbours), but adding and removing them exactly cancels.
    assert small.block_count() == ref.block_count() > 4
    assert len(pts) == len(pts_ref)
    d, _ = cKDTree(pts_ref).query(pts)
    assert d.max() < 1e-4

    frag = FragmentVolume(PARAMS)
    depth = render_sphere(np.eye(4), SPHERE_C, SPHERE_R)
    frag.integrate(depth, None, K, np.eye(4))
    assert frag.block_count() > 4
    assert len(frag.point_cloud().points) > 1000


def test_global_rejects_bad_input(sphere_frag: tuple[FragmentVolume, np.ndarray]) -> None:
    vol, _ = sphere_frag
    blocks = vol.extract_blocks()
    g = GlobalTSDF(0.01, 8, 0.08)
    with pytest.raises(GlobalModelError):
        g.fuse(blocks, np.eye(4))
    g = _global()
    with pytest.raises(ValueError):
        g.fuse(blocks, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(GlobalModelError):
        g.fuse(blocks, np.eye(4), sign=0.5)
    small = GlobalTSDF(PARAMS.voxel_size_m, PARAMS.block_resolution, PARAMS.sdf_trunc_m, block_count=5)
    with pytest.raises(GlobalModelError):
        small.fuse(blocks, np.eye(4))
    assert small.block_count() == 0
    g.fuse(blocks, np.eye(4))
    g.clear()
    assert g.block_count() == 0 and len(g.extract_mesh().vertices) == 0


def test_compiled_fusion_kernels_give_numpys_grid(sphere_frag: tuple[FragmentVolume, np.ndarray]) -> None:
    """cloud_node.kernels (numba) and the NumPy path fuse, overlap and remove the same way (also
    a removal partly over blocks the model never had): the same blocks, weights and colours,
    tsdf to float32 rounding; also with the world cells' bounding box too large for the bitmap
    (the NumPy sort path stays in use there)."""
    from cloud_node import global_model as gm
    from cloud_node import kernels

    if not kernels.usable():
        why = "numba is not installed, is disabled (EDGERECON_NUMBA=0) or cannot compile here"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{why}: it is a dependency")
        pytest.skip(f"{why}: only the NumPy path exists")
    vol, _ = sphere_frag
    blocks = vol.extract_blocks()
    T1 = np.eye(4)
    T1[:3, :3] = rot_axis_angle(np.array([0.3, 1.0, 0.2]), np.deg2rad(33.0))
    T1[:3, 3] = [0.013, -0.2, 0.07]
    T2 = np.eye(4)
    T2[:3, :3] = rot_axis_angle(np.array([1.0, 0.0, 0.5]), np.deg2rad(-12.0))
    T2[:3, 3] = [0.05, 0.004, -0.03]

    def run(use_kernels: bool) -> tuple[int, object]:
        g = _global()
        g.use_kernels = use_kernels
        g.fuse(blocks, T1)
        g.fuse(blocks, T2)
        g.fuse(blocks, T1, sign=-1.0)
        g.fuse(blocks, T1)
        T3 = T1.copy()
        T3[:3, 3] += [0.15, 0.0, 0.0]  # partly over blocks the model never had: those are skipped
        g.fuse(blocks, T3, sign=-1.0)
        return g.block_count(), g.extract_blocks()

    n_np, a = run(False)
    n_k, b = run(True)
    assert n_np == n_k > 0
    oa, ob = np.argsort(encode_keys(a.keys)), np.argsort(encode_keys(b.keys))
    assert np.array_equal(a.keys[oa], b.keys[ob])
    assert np.abs(a.weight[oa] - b.weight[ob]).max() < 1e-4
    assert np.abs(a.tsdf[oa] - b.tsdf[ob]).max() < 1e-5
    assert np.abs(a.color[oa] - b.color[ob]).max() < 1e-3

    # A tiny bitmap limit: the corners come from the sort path, the rest from the kernels.
    old = gm._BITMAP_MAX_VOXELS
    gm._BITMAP_MAX_VOXELS = 1
    try:
        n_sorted, c = run(True)
    finally:
        gm._BITMAP_MAX_VOXELS = old
    oc = np.argsort(encode_keys(c.keys))
    assert n_sorted == n_np
    assert np.abs(c.weight[oc] - a.weight[oa]).max() < 1e-4


@pytest.mark.parametrize("use_kernels", [False, True])
def test_colour_zeroed_away_from_the_surface_does_not_darken_the_mesh(use_kernels: bool) -> None:
    """The edge zeroes colour where |tsdf| >= color_band (to compress it away). The cloud's
    resampling averaged those zeros in as black: a sphere of red 200 fused at a pose off the
    world grid came out at a mean red of 161-165, over half its vertices below 180. Colour is
    now renormalised over the neighbours that carry one (geometry unchanged)."""
    from cloud_node import kernels
    from edge_node.blocks import dequantise, quantise

    if use_kernels and not kernels.usable():
        pytest.skip("numba is not usable here: the NumPy path only")
    center = np.array([0.0, 0.0, 1.0])
    vol, T0 = sphere_fragment(center, sphere_views(center, [0.0, -20.0, 20.0]))
    q = quantise(vol.extract_blocks())
    q.color_q[np.abs(q.tsdf_q.astype(np.int16)) >= round(0.375 * 127)] = 0  # as EdgePipeline packs it
    banded = dequantise(q, PARAMS.voxel_size_m, PARAMS.block_resolution, PARAMS.sdf_trunc_m)
    T = T0.copy()
    T[:3, :3] = rot_axis_angle(np.array([1.0, 1.0, 0.3]), np.deg2rad(30.0)) @ T0[:3, :3]
    T[:3, 3] += [0.013, -0.007, 0.004]
    g = GlobalTSDF(PARAMS.voxel_size_m, PARAMS.block_resolution, PARAMS.sdf_trunc_m, block_count=20000)
    g.use_kernels = use_kernels
    g.fuse(banded, T)
    red = g.extract_mesh_arrays(1.0).colors[:, 0] * 255
    assert len(red) > 500 and red.mean() > 195 and np.mean(red < 180) < 0.02, (red.mean(), np.mean(red < 180))


def test_a_frame_with_no_depth_in_range_fuses_nothing_and_does_not_raise() -> None:
    """Open3D raises "No block is touched" for a depth image with nothing within depth_max_m (a
    covered lens, depth in other units): that ended an edge on its first frame."""
    vol = FragmentVolume(PARAMS)
    for depth in (np.zeros((120, 160), np.float32), np.full((120, 160), 50.0, np.float32)):
        assert vol.integrate(depth, None, K, np.eye(4)) == 0
    assert vol.frame_count == 2
