"""Local TSDF fusion of RGB-D frames into one fragment's voxel blocks (Open3D tensor VoxelBlockGrid).

Why the tensor ``VoxelBlockGrid`` on ``CPU:0``: Open3D 0.20's legacy ``ScalableTSDFVolume``
divides float depth by the depth scale twice and integrates nothing. Facts this module relies on
(measured on Open3D 0.20, re-checked by ``tests/test_fusion.py``):

* float32 depth needs a float32 colour image in 0..1; the grid then stores colour in 0..255;
* each integration adds exactly 1 to a voxel's weight and Open3D never clamps it, so we clamp;
* the grid's storage is zero-filled at construction and growth, and ``.numpy()`` of an attribute
  is a view that shares memory with the grid (until the hash map grows and reallocates);
* extraction keeps voxels whose weight is strictly greater than the threshold it is given.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field, model_validator

from edge_node.blocks import BlockSet, decode_keys, empty_block_set, encode_keys

CPU = o3d.core.Device("CPU:0")
_ATTR_NAMES = ("tsdf", "weight", "color")

# Open3D allocates (and zero-fills) the whole block buffer up front: 40000 blocks of 16³ voxels
# is 3.4 GB and 5.8 s here. So a grid starts with about 84 MB and lets the hash map grow;
# ``block_count`` is the ceiling, not the first allocation.
_INITIAL_VOXELS = 1 << 22


class FusionError(ValueError):
    """Bad input to fusion (image shapes, intrinsics, poses, parameters)."""


class BlockBudgetExceededError(FusionError):
    """Integrating the frame would need more blocks than the volume's ``block_count``.

    Raised before anything is modified, so the caller can close the fragment and retry.
    """


class FusionParams(BaseModel):
    """TSDF grid parameters shared by the edge's fragments and the cloud's global model."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    voxel_size_m: float = Field(0.02, gt=0.0, le=1.0, description="TSDF voxel size in metres")
    block_resolution: int = Field(16, description="voxels along each side of a voxel block (8 or 16)")
    sdf_trunc_m: float = Field(
        0.08, gt=0.0, description="TSDF truncation distance in metres (at least one voxel)"
    )
    depth_max_m: float = Field(4.0, gt=0.0, description="depth beyond this many metres is not fused")
    block_count: int = Field(
        40000, ge=1, description="most voxel blocks a fragment may hold; a frame needing more closes it early"
    )
    weight_max: int = Field(
        255, ge=1, le=255, description="cap on a voxel's weight, which grows by one per fused frame"
    )

    @model_validator(mode="after")
    def _check(self) -> FusionParams:
        if self.block_resolution not in (8, 16):
            raise ValueError(f"block_resolution must be 8 or 16, got {self.block_resolution}")
        if self.sdf_trunc_m < self.voxel_size_m:
            raise ValueError(
                f"sdf_trunc_m ({self.sdf_trunc_m}) must be at least one voxel ({self.voxel_size_m})"
            )
        if self.depth_max_m <= self.sdf_trunc_m:
            raise ValueError(f"depth_max_m ({self.depth_max_m}) must exceed sdf_trunc_m ({self.sdf_trunc_m})")
        return self

    @property
    def trunc_voxel_multiplier(self) -> float:
        """Open3D's way of saying the truncation distance: ``sdf_trunc_m / voxel_size_m``."""
        return self.sdf_trunc_m / self.voxel_size_m


def make_voxel_block_grid(
    voxel_size_m: float, block_resolution: int, block_count: int, initial_blocks: int | None = None
) -> o3d.t.geometry.VoxelBlockGrid:
    """A CPU grid with float32 tsdf/weight/colour, sized for ``initial_blocks`` at first (default:
    ``_INITIAL_VOXELS`` worth), at most ``block_count``."""
    first = _INITIAL_VOXELS // block_resolution**3 if initial_blocks is None else int(initial_blocks)
    initial = int(max(1, min(block_count, first)))
    return o3d.t.geometry.VoxelBlockGrid(
        _ATTR_NAMES,
        (o3d.core.float32, o3d.core.float32, o3d.core.float32),
        ((1), (1), (3)),
        float(voxel_size_m),
        int(block_resolution),
        initial,
        CPU,
    )


def open3d_weight_threshold(weight_threshold: float) -> float:
    """Translate "weight ≥ t" (our API) to Open3D's "weight > t'" (what its extraction tests)."""
    if not np.isfinite(weight_threshold) or weight_threshold < 0:
        raise FusionError(f"weight_threshold must be a finite number ≥ 0, got {weight_threshold}")
    return max(float(weight_threshold) * (1.0 - 1e-6), 0.0)


def _keys_tensor(keys: np.ndarray) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.ascontiguousarray(keys, dtype=np.int32), device=CPU)


def grid_point_cloud(vbg: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> o3d.geometry.PointCloud:
    """Zero-crossing points (with normals and colours) of a grid; empty for an empty grid."""
    th = open3d_weight_threshold(weight_threshold)
    if vbg.hashmap().size() == 0:
        return o3d.geometry.PointCloud()
    return vbg.extract_point_cloud(th).to_legacy()


def grid_mesh(vbg: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> o3d.geometry.TriangleMesh:
    """Marching-cubes mesh (vertex colours in 0..1, vertex normals) of a grid; empty if empty."""
    th = open3d_weight_threshold(weight_threshold)
    if vbg.hashmap().size() == 0:
        return o3d.geometry.TriangleMesh()
    mesh = vbg.extract_triangle_mesh(th).to_legacy()
    if len(mesh.vertices) and not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    return mesh


def gather_blocks(
    vbg: o3d.t.geometry.VoxelBlockGrid,
    buf_indices: np.ndarray,
    voxel_size_m: float,
    block_resolution: int,
    sdf_trunc_m: float,
    only_observed: bool = True,
) -> BlockSet:
    """Copy blocks out of a grid by buffer index through ``.numpy()`` views (7× faster than tensors)."""
    buf = np.asarray(buf_indices, dtype=np.int64)
    keys = vbg.hashmap().key_tensor().numpy()[buf]
    weight = vbg.attribute("weight").numpy()[buf][..., 0]
    if only_observed and buf.size:
        keep = weight.reshape(buf.size, -1).max(axis=1) > 0
        if not keep.all():
            buf, keys, weight = buf[keep], keys[keep], weight[keep]
    tsdf = vbg.attribute("tsdf").numpy()[buf][..., 0]
    color = vbg.attribute("color").numpy()[buf]
    return BlockSet(
        voxel_size_m=voxel_size_m,
        block_resolution=block_resolution,
        sdf_trunc_m=sdf_trunc_m,
        keys=keys,
        tsdf=tsdf,
        weight=weight,
        color=color,
    )


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise FusionError(f"K must be a finite 3x3 intrinsic matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0:
        raise FusionError("K must have positive focal lengths and K[2,2] == 1")
    return K


def check_rigid(T: np.ndarray, name: str) -> np.ndarray:
    """A 4×4 float64 rigid transform, or a FusionError naming ``name``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise FusionError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    Rm = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or not np.allclose(Rm @ Rm.T, np.eye(3), atol=1e-5):
        raise FusionError(f"{name} must be rigid (orthonormal rotation, last row 0 0 0 1)")
    if np.linalg.det(Rm) < 0:
        raise FusionError(f"{name} has a reflection (det < 0)")
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 transform without a general matrix inverse."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


class FragmentVolume:
    """One fragment's TSDF in the fragment frame; integrates frames posed by ``T_frag_cam``."""

    def __init__(self, params: FusionParams) -> None:
        self.params = params
        self._vbg = make_voxel_block_grid(params.voxel_size_m, params.block_resolution, params.block_count)
        self._touched_codes = np.zeros(0, dtype=np.int64)
        self._frames = 0
        self._has_color = False

    @property
    def frame_count(self) -> int:
        """Frames integrated since the last reset."""
        return self._frames

    def block_count(self) -> int:
        """Blocks allocated in the volume."""
        return int(self._vbg.hashmap().size())

    def integrate(
        self,
        depth_m: np.ndarray,
        color: np.ndarray | None,
        K: np.ndarray,
        T_frag_cam: np.ndarray,
    ) -> int:
        """Fuse one frame; returns how many blocks it touched.

        ``depth_m`` is HxW metres (0, negative or non-finite = no depth), ``color`` HxWx3 uint8 RGB
        or None. Raises :class:`BlockBudgetExceededError` (volume unchanged) if the frame would
        push the volume past ``params.block_count`` blocks.
        """
        p = self.params
        depth = np.asarray(depth_m)
        if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
            raise FusionError(f"depth_m must be an HxW array, got shape {depth.shape}")
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        bad = ~np.isfinite(depth) | (depth < 0)
        if bad.any():
            depth = np.where(bad, np.float32(0), depth)
        Kt = o3d.core.Tensor(_check_K(K), o3d.core.float64)
        T = check_rigid(T_frag_cam, "T_frag_cam")
        Et = o3d.core.Tensor(invert_rigid(T), o3d.core.float64)
        color_img = None
        if color is not None:
            c = np.asarray(color)
            if c.shape != (*depth.shape, 3):
                raise FusionError(f"color must have shape {(*depth.shape, 3)}, got {c.shape}")
            if c.dtype != np.uint8:
                raise FusionError(f"color must be uint8, got {c.dtype}")
            # Open3D pairs float depth only with float colour in 0..1 (it stores colour ×255).
            color_img = o3d.t.geometry.Image(
                o3d.core.Tensor(np.ascontiguousarray(c, dtype=np.float32) * np.float32(1 / 255), device=CPU)
            )
        depth_img = o3d.t.geometry.Image(o3d.core.Tensor(depth, device=CPU))
        mult = p.trunc_voxel_multiplier
        hm = self._vbg.hashmap()
        if not np.any((depth > 0) & (depth <= p.depth_max_m)):
            # Nothing to fuse (a lens cap, open sky, depth in other units): Open3D raises "No
            # block is touched" for such a frame, which ended the edge on its first frame.
            self._frames += 1
            return 0
        bc = self._vbg.compute_unique_block_coordinates(depth_img, Kt, Et, 1.0, p.depth_max_m, mult)
        n = int(bc.shape[0])
        if n == 0:
            self._frames += 1
            return 0
        _, found = hm.find(bc)
        n_new = n - int(found.numpy().sum())
        if hm.size() + n_new > p.block_count:
            raise BlockBudgetExceededError(
                f"frame needs {n_new} new blocks; volume has {hm.size()} of block_count={p.block_count}"
            )
        if color_img is None:
            self._vbg.integrate(bc, depth_img, Kt, Et, 1.0, p.depth_max_m, mult)
        else:
            self._vbg.integrate(bc, depth_img, color_img, Kt, Et, 1.0, p.depth_max_m, mult)
            self._has_color = True
        self._frames += 1
        # Each integration adds at most 1 to a voxel's weight, so clamping is only needed once a
        # voxel may have been seen more than weight_max times.
        if self._frames > p.weight_max:
            buf, _ = hm.find(bc)
            b = buf.numpy().astype(np.int64)
            w = self._vbg.attribute("weight").numpy()
            w[b] = np.minimum(w[b], np.float32(p.weight_max))
        self._touched_codes = np.union1d(self._touched_codes, encode_keys(bc.numpy()))
        return n

    def touched_keys(self) -> np.ndarray:
        """(M,3) int32 keys of the blocks any frame touched since the last reset (sorted)."""
        return decode_keys(self._touched_codes).astype(np.int32)

    def extract_blocks(self, only_keys: np.ndarray | None = None) -> BlockSet:
        """Copy out the observed blocks (some voxel with weight > 0), optionally only ``only_keys``.

        Keys in ``only_keys`` that the volume does not hold are left out silently.
        """
        p = self.params
        hm = self._vbg.hashmap()
        if hm.size() == 0:
            return empty_block_set(p.voxel_size_m, p.block_resolution, p.sdf_trunc_m)
        if only_keys is None:
            buf = hm.active_buf_indices().numpy().astype(np.int64)
            # Ordered by key, not by buffer slot: slots depend on the order Open3D's threads
            # activated blocks in and on the slots earlier fragments freed (``reset`` reuses
            # them), keys do not, so a fragment's bytes are the same run after run.
            keys = hm.key_tensor().numpy()[buf]
            buf = buf[np.argsort(encode_keys(keys), kind="stable")]
        else:
            keys = np.asarray(only_keys)
            if keys.ndim != 2 or keys.shape[1] != 3:
                raise FusionError(f"only_keys must have shape (N, 3), got {keys.shape}")
            if keys.shape[0] == 0:
                return empty_block_set(p.voxel_size_m, p.block_resolution, p.sdf_trunc_m)
            b, m = hm.find(_keys_tensor(keys))
            buf = b.numpy().astype(np.int64)[m.numpy().astype(bool)]
        return gather_blocks(self._vbg, buf, p.voxel_size_m, p.block_resolution, p.sdf_trunc_m)

    def point_cloud(self, weight_threshold: float = 1.0) -> o3d.geometry.PointCloud:
        """Surface points (legacy cloud, with normals; colours if any frame had colour)."""
        pcd = grid_point_cloud(self._vbg, weight_threshold)
        if not self._has_color and pcd.has_colors():
            pcd.colors = o3d.utility.Vector3dVector(np.zeros((0, 3)))
        return pcd

    def mesh(self, weight_threshold: float = 1.0) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh of the fragment (legacy; colours if any frame had colour)."""
        mesh = grid_mesh(self._vbg, weight_threshold)
        if not self._has_color and mesh.has_vertex_colors():
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.zeros((0, 3)))
        return mesh

    def reset(self) -> None:
        """Empty the volume for the next fragment, keeping its memory.

        Why not a fresh grid: Open3D zero-fills the whole initial block buffer when a grid is
        made (84 MB, ~50 ms here, holding the GIL), once per fragment. Erased blocks' buffers are
        reused by later activations *without* being zeroed, so the slots in use are zeroed here
        first (one contiguous prefix covering every slot in use), which leaves the
        grid exactly as a fresh one would integrate and extract.
        """
        hm = self._vbg.hashmap()
        if hm.size():
            buf = hm.active_buf_indices().numpy().astype(np.int64)
            top = int(buf.max()) + 1
            for name in _ATTR_NAMES:
                self._vbg.attribute(name).numpy()[:top] = 0
            hm.erase(_keys_tensor(hm.key_tensor().numpy()[buf]))
        self._touched_codes = np.zeros(0, dtype=np.int64)
        self._frames = 0
        self._has_color = False
