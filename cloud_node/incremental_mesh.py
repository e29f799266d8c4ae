"""Incremental marching-cubes meshing of a voxel block grid, region by region.

Why: extracting the whole world mesh after every fragment costs time that grows with the map,
while a fragment changes only the blocks it touched. The grid is cut into cubic *regions* of
``region_blocks³`` voxel blocks; each region's triangles are cached, and a mesh request
re-extracts only the regions whose voxels (or the neighbours their normals depend on) changed
since the last request, then stitches the cached regions into one mesh.

Exactness: a marching-cubes triangle depends only on the 8 corners of its cell (normals on
their ±1 neighbours), so a region's triangles are the same whether they are extracted from the
whole grid or from a copy of the region's blocks plus a one-block halo. Each triangle belongs to
exactly one region: the one holding ``floor(centroid)``, which is computed identically in every
extraction. The stitched mesh therefore has the same triangles (positions, colours, normals) as a
full extraction; only vertices on region boundaries are duplicated, once per region.

Which regions a changed block ``b`` dirties: the cells with a corner in ``b`` start in blocks
``b + {-1, 0}³``, and normals reach one voxel further, so ``b + {-1, 0, 1}³``.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from cloud_node import kernels
from cloud_node.ply import MeshArrays
from edge_node.blocks import decode_keys, encode_keys
from edge_node.fusion import CPU, make_voxel_block_grid, open3d_weight_threshold

_NEIGHBOURS = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)], np.int64)
_ATTRS = ("tsdf", "weight", "color")


class _RegionMesh:
    """One region's triangles with their own (compacted) vertex arrays."""

    __slots__ = ("colors", "normals", "triangles", "vertices")

    def __init__(
        self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, normals: np.ndarray
    ) -> None:
        self.vertices = vertices
        self.triangles = triangles
        self.colors = colors
        self.normals = normals


class IncrementalMesher:
    """Caches per-region meshes of a ``VoxelBlockGrid`` and re-extracts only dirty regions.

    The owner calls :meth:`mark_dirty` with the block keys it changed (added to, removed from or
    erased) and :meth:`mesh` to get the current mesh.
    """

    def __init__(
        self,
        voxel_size_m: float,
        block_resolution: int,
        region_blocks: int = 2,
        full_fraction: float = 0.7,
    ) -> None:
        if int(region_blocks) != region_blocks or region_blocks < 1:
            raise ValueError(f"region_blocks must be a positive integer, got {region_blocks}")
        if not 0.0 < full_fraction <= 1.0:
            raise ValueError(f"full_fraction must be in (0, 1], got {full_fraction}")
        self.voxel_size_m = float(voxel_size_m)
        self.block_resolution = int(block_resolution)
        self.region_blocks = int(region_blocks)
        self.full_fraction = float(full_fraction)
        self._regions: dict[int, _RegionMesh] = {}
        self._dirty: list[np.ndarray] = []  # block codes changed since the last mesh
        self._all_dirty = True
        self._threshold: float | None = None
        # The compiled split (cloud_node.kernels) where it is there; False: NumPy's (the same regions).
        self.use_kernels = True
        self.last_stats: dict[str, float | int | bool] = {}

    def mark_dirty(self, block_keys: np.ndarray) -> None:
        """Blocks ``(n,3)`` whose voxels changed."""
        k = np.asarray(block_keys, dtype=np.int64).reshape(-1, 3)
        if k.shape[0]:
            self._dirty.append(encode_keys(k))

    def invalidate(self) -> None:
        """Forget every cached region (e.g. the grid was replaced)."""
        self._regions.clear()
        self._dirty.clear()
        self._all_dirty = True

    # ------------------------------------------------------------------ mesh
    def mesh(self, vbg: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> o3d.geometry.TriangleMesh:
        """The grid's mesh (weight ≥ ``weight_threshold``), re-extracting only dirty regions."""
        return to_legacy(self.mesh_arrays(vbg, weight_threshold))

    def mesh_arrays(self, vbg: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> MeshArrays:
        """As :meth:`mesh`, as arrays (no Open3D mesh built: e.g. for :func:`cloud_node.ply.encode_ply`)."""
        self._update(vbg, weight_threshold)
        return self._stitch()

    def _update(self, vbg: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> None:
        th = open3d_weight_threshold(weight_threshold)
        if self._threshold != th:
            self._threshold = th
            self._all_dirty = True
        hm = vbg.hashmap()
        n_blocks = int(hm.size())
        if n_blocks == 0:
            self._regions.clear()
            self._dirty.clear()
            self._all_dirty = False
            self.last_stats = {"regions": 0, "regions_extracted": 0, "full": False, "blocks_copied": 0}
            return
        if self._all_dirty:
            self._extract_full(vbg, th)
        elif self._dirty:
            codes = np.unique(np.concatenate(self._dirty))
            dirty_blocks = decode_keys(codes)
            near = (dirty_blocks[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)
            dirty_regions = np.unique(encode_keys(near // self.region_blocks))
            # Blocks to copy: the dirty regions' blocks and a one-block halo round them.
            G = self.region_blocks
            rk = decode_keys(dirty_regions)
            span = np.arange(-1, G + 1)
            box = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
            wanted = decode_keys(np.unique(encode_keys((rk[:, None, :] * G + box[None]).reshape(-1, 3))))
            keys = wanted.astype(np.int32)
            buf_t, found_t = hm.find(o3d.core.Tensor(keys, device=CPU))
            found = found_t.numpy().astype(bool)
            if int(found.sum()) >= self.full_fraction * n_blocks:
                self._extract_full(vbg, th)
            else:
                self._extract_some(vbg, th, keys[found], buf_t.numpy().astype(np.int64)[found], dirty_regions)
        else:
            self.last_stats = {
                "regions": len(self._regions),
                "regions_extracted": 0,
                "full": False,
                "blocks_copied": 0,
            }
        self._dirty.clear()
        self._all_dirty = False

    def _extract_full(self, vbg: o3d.t.geometry.VoxelBlockGrid, th: float) -> None:
        tm = vbg.extract_triangle_mesh(th)
        self._regions = self._split(tm, None)
        self.last_stats = {
            "regions": len(self._regions),
            "regions_extracted": len(self._regions),
            "full": True,
            "blocks_copied": 0,
        }

    def _extract_some(
        self,
        vbg: o3d.t.geometry.VoxelBlockGrid,
        th: float,
        keys: np.ndarray,
        buf: np.ndarray,
        dirty_regions: np.ndarray,
    ) -> None:
        """Re-extract ``dirty_regions`` from a copy of the blocks ``keys`` (buffer rows ``buf``)."""
        for code in dirty_regions.tolist():
            self._regions.pop(code, None)
        if buf.size:
            sub = make_voxel_block_grid(self.voxel_size_m, self.block_resolution, int(buf.size))
            sub_buf_t, _ = sub.hashmap().activate(o3d.core.Tensor(keys, device=CPU))
            sub_buf = sub_buf_t.numpy().astype(np.int64)
            for name in _ATTRS:
                sub.attribute(name).numpy()[sub_buf] = vbg.attribute(name).numpy()[buf]
            tm = sub.extract_triangle_mesh(th)
            self._regions.update(self._split(tm, dirty_regions))
        self.last_stats = {
            "regions": len(self._regions),
            "regions_extracted": int(dirty_regions.shape[0]),
            "full": False,
            "blocks_copied": int(buf.size),
        }

    def _split(
        self, tm: o3d.t.geometry.TriangleMesh, keep_regions: np.ndarray | None
    ) -> dict[int, _RegionMesh]:
        """Cut an extracted mesh into regions (only ``keep_regions`` when given)."""
        out: dict[int, _RegionMesh] = {}
        if "positions" not in tm.vertex or tm.vertex.positions.shape[0] == 0 or "indices" not in tm.triangle:
            return out
        V = tm.vertex.positions.numpy().astype(np.float64)
        F = tm.triangle.indices.numpy().astype(np.int64)
        if F.shape[0] == 0:
            return out
        C = tm.vertex.colors.numpy().astype(np.float64) if "colors" in tm.vertex else np.zeros_like(V)
        N = tm.vertex.normals.numpy().astype(np.float64) if "normals" in tm.vertex else np.zeros_like(V)
        region_size_m = self.voxel_size_m * self.block_resolution * self.region_blocks
        if self.use_kernels and kernels.usable():
            ok, order, starts, xyz = kernels.region_groups(V, F, region_size_m)
            if ok:  # (else a mesh spread too wide for dense counting: NumPy's sort below)
                codes = encode_keys(xyz)
                keep = np.ones(codes.shape[0], bool) if keep_regions is None else np.isin(codes, keep_regions)
                tri, t_at, verts, v_at = kernels.compact_regions(F, order, starts, keep, V.shape[0])
                for j, code in enumerate(codes[keep].tolist()):
                    used = verts[v_at[j] : v_at[j + 1]]
                    out[code] = _RegionMesh(V[used], tri[t_at[j] : t_at[j + 1]], C[used], N[used])
                return out
        centroid = V[F].mean(axis=1)
        rcodes = encode_keys(np.floor(centroid / region_size_m).astype(np.int64))
        if keep_regions is not None:
            sel = np.isin(rcodes, keep_regions)
            F, rcodes = F[sel], rcodes[sel]
        order = np.argsort(rcodes, kind="stable")
        F, rcodes = F[order], rcodes[order]
        starts = np.flatnonzero(np.r_[True, rcodes[1:] != rcodes[:-1]]) if rcodes.size else np.zeros(0, int)
        ends = np.r_[starts[1:], rcodes.shape[0]]
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            used, inv = np.unique(F[s:e].ravel(), return_inverse=True)
            out[int(rcodes[s])] = _RegionMesh(V[used], inv.reshape(-1, 3), C[used], N[used])
        return out

    def _stitch(self) -> MeshArrays:
        if not self._regions:
            z = np.zeros((0, 3))
            return MeshArrays(z, np.zeros((0, 3), np.int64), z, z)
        parts = [self._regions[k] for k in sorted(self._regions)]
        offsets = np.cumsum([0] + [p.vertices.shape[0] for p in parts[:-1]])
        V = np.concatenate([p.vertices for p in parts])
        F = np.concatenate([p.triangles + o for p, o in zip(parts, offsets, strict=True)])
        C = np.clip(np.concatenate([p.colors for p in parts]), 0, 1)
        N = np.concatenate([p.normals for p in parts])
        if not np.any(N):  # (Open3D's extraction gives normals; a mesh without them gets some)
            N = np.asarray(to_legacy(MeshArrays(V, F, C, N)).vertex_normals)
        return MeshArrays(V, F, C, N)


def to_legacy(m: MeshArrays) -> o3d.geometry.TriangleMesh:
    """An Open3D legacy mesh of the arrays (vertex normals computed when there are none)."""
    mesh = o3d.geometry.TriangleMesh()
    if m.vertices.shape[0] == 0:
        return mesh
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(m.vertices, np.float64))
    mesh.triangles = o3d.utility.Vector3iVector(np.asarray(m.triangles).astype(np.int32))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(m.colors, np.float64))
    if np.any(m.normals):
        mesh.vertex_normals = o3d.utility.Vector3dVector(np.asarray(m.normals, np.float64))
    else:
        mesh.compute_vertex_normals()
    return mesh


def from_legacy(mesh: o3d.geometry.TriangleMesh) -> MeshArrays:
    """The arrays of an Open3D legacy mesh (normals computed when it has none)."""
    V = np.asarray(mesh.vertices, np.float64).reshape(-1, 3)
    F = np.asarray(mesh.triangles, np.int64).reshape(-1, 3)
    C = (
        np.asarray(mesh.vertex_colors, np.float64).reshape(-1, 3)
        if mesh.has_vertex_colors()
        else np.zeros_like(V)
    )
    if V.shape[0] and not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    N = (
        np.asarray(mesh.vertex_normals, np.float64).reshape(-1, 3)
        if mesh.has_vertex_normals()
        else np.zeros_like(V)
    )
    return MeshArrays(V, F, C, N)
