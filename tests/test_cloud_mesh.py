"""Global-model fusion fast paths and incremental meshing against straightforward references."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import cloud_node.global_model as gm
from cloud_node.global_model import GlobalTSDF
from edge_node.blocks import BlockSet, decode_keys, encode_keys

VOXEL_M = 0.02
R = 8
TRUNC_M = 0.06


def _sphere_blocks(center_m: np.ndarray, radius_m: float, holes: bool = True) -> BlockSet:
    """Analytic TSDF of a sphere shell (observed only near the surface, with unobserved holes)."""
    lo = np.floor((center_m - radius_m - 2 * TRUNC_M) / (VOXEL_M * R)).astype(int)
    hi = np.floor((center_m + radius_m + 2 * TRUNC_M) / (VOXEL_M * R)).astype(int)
    keys = np.stack(
        np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi, strict=True)], indexing="ij"), -1
    ).reshape(-1, 3)
    r = np.arange(R)
    zz, yy, xx = np.meshgrid(r, r, r, indexing="ij")
    local = np.stack([xx, yy, zz], -1)
    p = (keys[:, None, None, None, :] * R + local[None]) * VOXEL_M
    d = radius_m - np.linalg.norm(p - center_m, axis=-1)
    tsdf = np.clip(d / TRUNC_M, -1, 1).astype(np.float32)
    weight = np.where(np.abs(d) < 1.5 * TRUNC_M, 3.0, 0.0).astype(np.float32)
    if holes:  # an unobserved wedge, so the interpolation has missing neighbours to skip
        weight[(p[..., 0] - center_m[0] > 0.05) & (p[..., 1] - center_m[1] > 0.02)] = 0
    color = np.stack([p[..., 0] * 300 % 255, p[..., 1] * 200 % 255, np.full(d.shape, 90.0)], -1)
    keep = weight.reshape(len(keys), -1).max(axis=1) > 0
    return BlockSet(VOXEL_M, R, TRUNC_M, keys[keep], tsdf[keep], weight[keep], color[keep].astype(np.float32))


def _pose(rotvec: list[float], t_m: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t_m
    return T


def _reference_value(blocks: BlockSet, q: np.ndarray) -> tuple[float, float, float] | None:
    """Trilinear (tsdf, weight, observed mass) at fragment voxel coordinates ``q``, voxel by voxel."""
    index = {tuple(k): i for i, k in enumerate(blocks.keys.tolist())}
    base = np.floor(q).astype(int)
    f = q - base
    mass = t_acc = w_acc = 0.0
    for ox in (0, 1):
        for oy in (0, 1):
            for oz in (0, 1):
                v = base + np.array([ox, oy, oz])
                b = tuple(int(x) for x in np.floor_divide(v, R))
                a = (f[0] if ox else 1 - f[0]) * (f[1] if oy else 1 - f[1]) * (f[2] if oz else 1 - f[2])
                if b not in index:
                    continue
                lx, ly, lz = (int(x) for x in v - np.array(b) * R)
                w = float(blocks.weight[index[b], lz, ly, lx])
                if w > 0:
                    mass += a
                    t_acc += a * float(blocks.tsdf[index[b], lz, ly, lx])
                    w_acc += a * w
    if mass < 0.5 - 1e-6 or w_acc < 1e-3:
        return None
    return t_acc / mass, w_acc, mass


def _world_values(g: GlobalTSDF) -> dict[int, tuple[float, float]]:
    wb = g.extract_blocks()
    out = {}
    r = np.arange(R)
    zz, yy, xx = np.meshgrid(r, r, r, indexing="ij")
    vox = wb.keys.astype(np.int64)[:, None, None, None, :] * R + np.stack([xx, yy, zz], -1)[None]
    sel = wb.weight > 0
    codes = encode_keys(vox[sel])
    for c, t, w in zip(codes.tolist(), wb.tsdf[sel].tolist(), wb.weight[sel].tolist(), strict=True):
        out[c] = (t, w)
    return out


def test_fused_values_match_voxel_by_voxel_interpolation() -> None:
    blocks = _sphere_blocks(np.array([0.1, -0.05, 0.9]), 0.25)
    T = _pose([0.3, -0.5, 0.2], [0.013, -0.041, 0.027])
    g = GlobalTSDF(VOXEL_M, R, TRUNC_M, block_count=5000)
    g.fuse(blocks, T)
    got = _world_values(g)
    assert len(got) > 1000
    T_inv = np.linalg.inv(T)
    rng = np.random.default_rng(0)
    codes = np.array(list(got))
    for c in rng.choice(codes, 300, replace=False):
        g_vox = decode_keys(np.array([c]))[0].astype(float)
        q = T_inv[:3, :3] @ g_vox + T_inv[:3, 3] / VOXEL_M
        ref = _reference_value(blocks, q)
        assert ref is not None
        t, w = got[int(c)]
        assert abs(t - ref[0]) < 1e-4 and abs(w - ref[1]) < 1e-3


def test_dense_and_sorting_fallbacks_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """The bitmap/table fast paths and the sort/binary-search fallbacks fuse the same values."""
    blocks = _sphere_blocks(np.array([-0.2, 0.3, 1.1]), 0.2)
    T = _pose([-0.7, 0.1, 0.4], [0.2, 0.0, -0.1])
    fast = GlobalTSDF(VOXEL_M, R, TRUNC_M, block_count=5000)
    fast.fuse(blocks, T)
    monkeypatch.setattr(gm, "_BITMAP_MAX_VOXELS", 0)
    monkeypatch.setattr(gm, "_TABLE_MAX_BLOCKS", 0)
    slow = GlobalTSDF(VOXEL_M, R, TRUNC_M, block_count=5000)
    slow.fuse(blocks, T)
    a, b = _world_values(fast), _world_values(slow)
    assert a.keys() == b.keys()
    diff = max(max(abs(a[k][0] - b[k][0]), abs(a[k][1] - b[k][1])) for k in a)
    assert diff < 1e-5


def _same_triangles(a, b) -> bool:
    """Same set of triangles (vertex positions to 1 µm), regardless of vertex sharing."""
    Va, Fa = np.asarray(a.vertices), np.asarray(a.triangles)
    Vb, Fb = np.asarray(b.vertices), np.asarray(b.triangles)
    if Fa.shape != Fb.shape:
        return False
    ka = np.round(Va[Fa] * 1e6).astype(np.int64).reshape(-1, 9)
    kb = np.round(Vb[Fb] * 1e6).astype(np.int64).reshape(-1, 9)
    ka = ka[np.lexsort(ka.T[::-1])]
    kb = kb[np.lexsort(kb.T[::-1])]
    return bool(np.array_equal(ka, kb))


def test_incremental_mesh_equals_full_extraction() -> None:
    """Adding far-apart fragments and removing one re-extracts only what changed, exactly."""
    g = GlobalTSDF(VOXEL_M, R, TRUNC_M, block_count=20000)
    spheres = [
        (_sphere_blocks(np.array([x, 0.0, 1.0]), 0.2), _pose([0.0, 0.2 * i, 0.1], [0.0, 0.0, 0.0]))
        for i, x in enumerate([0.0, 1.5, 3.0, 4.5])
    ]
    for i, (b, T) in enumerate(spheres):
        g.fuse(b, T)
        inc = g.extract_mesh()
        stats = g.mesh_stats()
        assert len(inc.triangles) > 0
        assert _same_triangles(inc, g.extract_mesh(incremental=False))
        if i >= 2:  # a new sphere far from the others: only its own regions are redone
            assert stats["full"] is False and stats["blocks_copied"] < 0.5 * g.block_count()
        assert np.asarray(inc.vertex_colors).max() <= 1.0
        assert inc.has_vertex_normals()
    # Remove one sphere and re-add another under a moved pose (what re-fusing does).
    g.fuse(*spheres[1], sign=-1.0)
    b, T = spheres[2]
    g.fuse(b, T, sign=-1.0)
    g.fuse(b, _pose([0.05, 0.4, 0.1], [0.03, 0.01, -0.02]))
    inc = g.extract_mesh()
    assert g.mesh_stats()["full"] is False
    assert _same_triangles(inc, g.extract_mesh(incremental=False))
    # A mesh request with nothing changed re-extracts nothing and returns the same mesh.
    again = g.extract_mesh()
    assert g.mesh_stats()["regions_extracted"] == 0
    assert _same_triangles(again, inc)
    # A different weight threshold cannot reuse the cache.
    assert _same_triangles(g.extract_mesh(5.0), g.extract_mesh(5.0, incremental=False))
    g.clear()
    assert len(g.extract_mesh().triangles) == 0


def test_compiled_region_split_matches_numpy() -> None:
    """The compiled split of an extracted mesh into regions gives NumPy's regions exactly (same
    codes, vertices, triangles, colours, normals), for all regions and for a subset; a mesh
    spread too wide for dense region counting falls back to NumPy's sort and splits alike."""
    import open3d as o3d

    from cloud_node import kernels
    from cloud_node.incremental_mesh import IncrementalMesher

    if not kernels.usable():
        why = "numba is not installed, is disabled (EDGERECON_NUMBA=0) or cannot compile here"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{why}: it is a dependency")
        pytest.skip(f"{why}: only the NumPy path exists")
    g = GlobalTSDF(VOXEL_M, R, TRUNC_M, block_count=20000)
    g.fuse(_sphere_blocks(np.array([0.1, -0.2, 1.0]), 0.3), _pose([0.1, 0.2, 0.0], [0.0, 0.0, 0.0]))
    g.fuse(_sphere_blocks(np.array([0.9, 0.1, 1.2]), 0.25), _pose([0.0, -0.3, 0.1], [0.0, 0.01, 0.0]))
    legacy = g.extract_mesh(incremental=False)
    near = o3d.t.geometry.TriangleMesh.from_legacy(legacy)
    far_legacy = o3d.geometry.TriangleMesh(legacy)
    far_legacy += o3d.geometry.TriangleMesh(legacy).translate((200.0, 200.0, 200.0))
    far = o3d.t.geometry.TriangleMesh.from_legacy(far_legacy)

    def split(tm, keep, compiled: bool) -> dict:
        m = IncrementalMesher(VOXEL_M, R)
        m.use_kernels = compiled
        return m._split(tm, keep)

    everything = split(near, None, False)
    assert len(everything) > 8
    subset = np.array(sorted(everything)[::3], np.int64)
    for tm, keep in ((near, None), (near, subset), (far, None)):
        a, b = split(tm, keep, True), split(tm, keep, False)
        assert sorted(a) == sorted(b) and (keep is None or sorted(a) == sorted(keep.tolist()))
        for code, ra in a.items():
            rb = b[code]
            for name in ("vertices", "triangles", "colors", "normals"):
                assert np.array_equal(getattr(ra, name), getattr(rb, name)), (code, name)
    assert (
        kernels.region_groups(
            np.asarray(far.vertex.positions.numpy(), np.float64),
            far.triangle.indices.numpy().astype(np.int64),
            VOXEL_M * R * 2,
        )[0]
        is False
    )  # (the wide mesh did go the NumPy way)


def test_ply_bytes_read_back_as_the_mesh(tmp_path) -> None:
    """The cloud's PLY (packed from arrays) reads back in Open3D as the incremental mesh: same
    triangles, positions and normals to float32, colours to 8 bits; bad arrays are refused."""
    import open3d as o3d

    from cloud_node.incremental_mesh import from_legacy
    from cloud_node.ply import MeshArrays, PlyError, encode_ply

    g = GlobalTSDF(VOXEL_M, R, TRUNC_M, block_count=20000)
    g.fuse(_sphere_blocks(np.array([0.0, 0.0, 1.0]), 0.2), _pose([0.0, 0.1, 0.1], [0.02, 0.0, 0.0]))
    arrays = g.extract_mesh_arrays()
    assert len(arrays.triangles) > 100
    path = tmp_path / "m.ply"
    path.write_bytes(encode_ply(arrays))
    back = o3d.io.read_triangle_mesh(str(path))
    assert np.array_equal(np.asarray(back.triangles), arrays.triangles)
    np.testing.assert_allclose(np.asarray(back.vertices), arrays.vertices, atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.vertex_normals), arrays.normals, atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.vertex_colors), arrays.colors, atol=0.5 / 255 + 1e-9)
    # The arrays are the same mesh as the Open3D one the mesher builds.
    legacy = from_legacy(g.extract_mesh())
    assert np.array_equal(legacy.triangles, arrays.triangles)
    np.testing.assert_allclose(legacy.vertices, arrays.vertices)
    # An empty mesh is a valid (empty) PLY.
    z = np.zeros((0, 3))
    assert b"element face 0" in encode_ply(MeshArrays(z, np.zeros((0, 3), np.int64), z, z))
    with pytest.raises(PlyError, match="indices"):
        encode_ply(arrays._replace(triangles=arrays.triangles + len(arrays.vertices)))
    with pytest.raises(PlyError, match="colors"):
        encode_ply(arrays._replace(colors=arrays.colors[:-1]))
