"""The cloud's global TSDF in the world frame, fed with fragments' voxel blocks under rigid poses.

A fragment arrives as a :class:`~edge_node.blocks.BlockSet` in its own frame. Its voxel lattice is,
after ``T_world_frag``, rotated against the world lattice, so fusing it is a resampling problem:

1. Take the fragment's near-surface voxels (``weight > 0`` and ``|tsdf| < 1``), move them to the
   world and collect the 8 corners of the world cell each lands in (deduplicated). Every world
   voxel whose nearest fragment voxel is near the surface is among them (that voxel is less than
   one voxel away along each axis, so the world voxel is a corner of its cell).
2. Map each such world voxel back into the fragment (``inv(T_world_frag)``) and interpolate the
   fragment trilinearly from its 8 neighbouring voxels, found by binary search over the sorted
   int64 block codes. Unobserved neighbours (missing block or ``weight == 0``) are left out: TSDF
   and colour are renormalised over the observed neighbours, the weight is interpolated with
   unobserved ones counted as 0 (so a voxel that is only partly supported counts less), and a
   world voxel is skipped when the observed neighbours carry less than ``min_observed_fraction``
   of the trilinear mass (extrapolating further would invent surface at the fragment's rim).
3. Accumulate into the world grid with the running weighted average
   ``tsdf = (tsdf·W + t·w) / (W + w)`` (colour alike), ``W`` clamped at ``weight_max``.
   ``sign = -1`` subtracts the same resampled contribution, which is exact (up to float32
   rounding) as long as no voxel hit ``weight_max``: that is how a fragment is re-fused after
   its pose changes (remove under the old pose, add under the new one).

Steps 1 to 3 run as compiled loops (:mod:`cloud_node.kernels`, numba) where numba is installed
and works, else as the NumPy code here, which computes the same values.

Storage is an Open3D ``VoxelBlockGrid``: its hash map turns block keys into buffer indices and
the attribute arrays are written in place through ``.numpy()`` views (they share memory with the
grid; views are re-taken after every activation, because growth reallocates them). That keeps
``extract_triangle_mesh`` / ``extract_point_cloud`` available without copying.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from cloud_node import kernels
from cloud_node.incremental_mesh import IncrementalMesher
from cloud_node.ply import MeshArrays
from edge_node.blocks import BlockSet, check_key_range, decode_keys, empty_block_set, encode_keys
from edge_node.fusion import (
    CPU,
    check_rigid,
    gather_blocks,
    grid_mesh,
    grid_point_cloud,
    invert_rigid,
    make_voxel_block_grid,
)

# Contributions lighter than this are dropped (both when adding and when removing, so the two
# stay symmetric), and a voxel whose weight falls below it after removal is emptied.
_MIN_WEIGHT = 1e-3
# World voxels resampled per chunk: bounds the temporaries (8 neighbours × several arrays).
_CHUNK_VOXELS = 1 << 18
# Largest cell bounding box (voxels) marked in a dense bitmap, and largest fragment block
# bounding box looked up through a dense table; beyond them fusion sorts instead.
_BITMAP_MAX_VOXELS = 1 << 27
_TABLE_MAX_BLOCKS = 1 << 22
_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.int64)


def _find_blocks(
    block_keys: np.ndarray, sorted_codes: np.ndarray, order: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Index into the fragment's block arrays of each (n,3) block key, and whether it exists."""
    codes = encode_keys(block_keys)
    pos = np.searchsorted(sorted_codes, codes)
    pos = np.minimum(pos, sorted_codes.shape[0] - 1)
    found = sorted_codes[pos] == codes
    return order[pos].astype(np.int64), found


def _empty_resample() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    empty = np.zeros((0,), np.float64)
    return np.zeros((0, 3), np.int64), empty, empty, np.zeros((0, 3), np.float64)


def _block_table(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A dense table over the (n,3) block keys' bounding box: the index of the block at each
    position, -1 where there is none; with the box's lowest key and its shape. None when the box
    holds more than ``_TABLE_MAX_BLOCKS`` positions."""
    k = keys.astype(np.int64)
    lo = k.min(axis=0)
    shape = k.max(axis=0) - lo + 1
    if int(np.prod(shape)) > _TABLE_MAX_BLOCKS:
        return None
    table = np.full(int(np.prod(shape)), -1, dtype=np.int64)
    rel = k - lo
    table[(rel[:, 0] * shape[1] + rel[:, 1]) * shape[2] + rel[:, 2]] = np.arange(k.shape[0])
    return table, lo, shape


class _FragmentLookup:
    """A fragment's voxels packed for trilinear interpolation at arbitrary points.

    Each voxel row holds ``[observed, tsdf·observed, weight, colour·coloured, coloured]``
    (float32), with a zero row appended for voxels the fragment does not have. ``coloured``:
    observed with a colour; the edge zeroes colour away from the surface (``color_band``), and
    averaging those zeros in as black darkened the mesh (a red of 200 came out at 161-165 on
    fragments not aligned with the world grid), so colour is renormalised over coloured
    neighbours only (black where none is). Every quantity the interpolation
    needs is then a trilinear sum of rows: one gather per corner instead of five, and a missing
    neighbour needs no special case. Blocks are found through a dense table over the blocks'
    bounding box (binary search over sorted codes when the box is too large).
    """

    def __init__(self, blocks: BlockSet) -> None:
        R = blocks.block_resolution
        self.R = R
        n = len(blocks)
        obs = (blocks.weight > 0).reshape(-1).astype(np.float32)
        packed = np.empty((n * R**3 + 1, 7), dtype=np.float32)
        color = blocks.color.reshape(-1, 3)
        coloured = obs * (color.max(axis=1) > 0)
        packed[:-1, 0] = obs
        packed[:-1, 1] = blocks.tsdf.reshape(-1) * obs
        packed[:-1, 2] = blocks.weight.reshape(-1)
        packed[:-1, 3:6] = color * coloured[:, None]
        packed[:-1, 6] = coloured
        packed[-1] = 0.0
        self.packed = packed
        self.missing = n * R**3
        keys = blocks.keys.astype(np.int64)
        table = _block_table(keys)
        self.table: np.ndarray | None = None
        if table is not None:
            self.table, self.lo, self.shape = table
        else:
            codes = encode_keys(keys)
            self.order = np.argsort(codes, kind="stable")
            self.sorted_codes = codes[self.order]

    def _block_index(self, bx: np.ndarray, by: np.ndarray, bz: np.ndarray) -> np.ndarray:
        """Index of block (bx, by, bz) in the fragment, or -1."""
        if self.table is not None:
            rx, ry, rz = bx - self.lo[0], by - self.lo[1], bz - self.lo[2]
            inside = (
                (rx >= 0)
                & (rx < self.shape[0])
                & (ry >= 0)
                & (ry < self.shape[1])
                & (rz >= 0)
                & (rz < self.shape[2])
            )
            lin = np.where(inside, (rx * self.shape[1] + ry) * self.shape[2] + rz, 0)
            return np.where(inside, self.table[lin], -1)
        idx, found = _find_blocks(np.stack([bx, by, bz], axis=1), self.sorted_codes, self.order)
        return np.where(found, idx, -1)

    def interpolate(
        self, q: np.ndarray, min_observed_fraction: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Trilinear tsdf, weight, colour and keep-mask at (M,3) points ``q`` in fragment voxels."""
        R = self.R
        base = np.floor(q)
        frac = (q - base).astype(np.float32)
        base = base.astype(np.int64)
        # Per axis and offset (0 or 1): block coordinate and local voxel coordinate.
        blk = [[None, None], [None, None], [None, None]]
        loc = [[None, None], [None, None], [None, None]]
        for axis in range(3):
            for off in (0, 1):
                c = base[:, axis] + off
                b = c // R
                blk[axis][off] = b
                loc[axis][off] = c - b * R
        acc = np.zeros((q.shape[0], 7), dtype=np.float32)
        rows = np.empty_like(acc)
        axis_w = [(1.0 - frac[:, a], frac[:, a]) for a in range(3)]
        for ox, oy, oz in _CORNERS:
            bi = self._block_index(blk[0][ox], blk[1][oy], blk[2][oz])
            flat = bi * R**3 + loc[2][oz] * (R * R) + loc[1][oy] * R + loc[0][ox]
            flat = np.where(bi >= 0, flat, self.missing)
            a = axis_w[0][ox] * axis_w[1][oy] * axis_w[2][oz]
            # np.take into a reused buffer: about 4x faster than fancy-indexing rows.
            np.take(self.packed, flat, axis=0, out=rows)
            rows *= a[:, None]
            acc += rows
        mass = acc[:, 0].astype(np.float64)
        w = acc[:, 2].astype(np.float64)
        keep = (mass >= min_observed_fraction - 1e-6) & (w >= _MIN_WEIGHT)
        safe = np.where(mass > 0, mass, 1.0)
        t = np.clip(acc[:, 1] / safe, -1.0, 1.0)
        cmass = acc[:, 6:7].astype(np.float64)
        c = acc[:, 3:6] / np.where(cmass > 0, cmass, 1.0)
        return t, w, c, keep


class GlobalModelError(ValueError):
    """Bad input to the global model (grid mismatch, non-rigid pose, bad sign, over budget)."""


class GlobalTSDF:
    """World-frame TSDF built from fragments; same voxel size/resolution/truncation as they have."""

    def __init__(
        self,
        voxel_size_m: float,
        block_resolution: int,
        sdf_trunc_m: float,
        block_count: int = 200000,
        weight_max: float = 1e4,
        min_observed_fraction: float = 0.5,
        initial_blocks: int | None = None,
    ) -> None:
        if not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise GlobalModelError(f"voxel_size_m must be positive, got {voxel_size_m}")
        if int(block_resolution) != block_resolution or block_resolution < 1:
            raise GlobalModelError(f"block_resolution must be a positive integer, got {block_resolution}")
        if not (np.isfinite(sdf_trunc_m) and sdf_trunc_m >= voxel_size_m):
            raise GlobalModelError(f"sdf_trunc_m must be at least one voxel, got {sdf_trunc_m}")
        if int(block_count) != block_count or block_count < 1:
            raise GlobalModelError(f"block_count must be a positive integer, got {block_count}")
        if not weight_max > 0:
            raise GlobalModelError(f"weight_max must be positive, got {weight_max}")
        if not 0.0 < min_observed_fraction <= 1.0:
            raise GlobalModelError(f"min_observed_fraction must be in (0, 1], got {min_observed_fraction}")
        self.voxel_size_m = float(voxel_size_m)
        self.block_resolution = int(block_resolution)
        self.sdf_trunc_m = float(sdf_trunc_m)
        self.max_block_count = int(block_count)
        self.weight_max = float(weight_max)
        self.min_observed_fraction = float(min_observed_fraction)
        # Blocks the grid has room for before its hash map grows. Growing re-hashes every block
        # (Open3D 0.20: 0.6 s here from 1024 blocks, 2.4 s from 3000 to 8192), so the cloud
        # service makes its grids roomy ahead of need; None: Open3D's buffer of 84 MB.
        self.initial_blocks = None if initial_blocks is None else int(initial_blocks)
        if self.initial_blocks is not None and self.initial_blocks < 1:
            raise GlobalModelError(f"initial_blocks must be a positive integer, got {initial_blocks}")
        # The compiled resampling (cloud_node.kernels) where it is there; False: NumPy's.
        self.use_kernels = True
        self._vbg = make_voxel_block_grid(
            self.voxel_size_m, self.block_resolution, self.max_block_count, self.initial_blocks
        )
        self._mesher = IncrementalMesher(self.voxel_size_m, self.block_resolution)

    # ------------------------------------------------------------------ public API
    def fuse(self, blocks: BlockSet, T_world_frag: np.ndarray, sign: float = +1.0) -> int:
        """Add (``sign=+1``) or remove (``sign=-1``) a fragment posed by ``T_world_frag``.

        Returns the number of global blocks touched.
        """
        self._check_grid(blocks)
        T = check_rigid(T_world_frag, "T_world_frag")
        if sign not in (1.0, -1.0):
            raise GlobalModelError(f"sign must be +1 or -1, got {sign}")
        if len(blocks) == 0:
            return 0
        world_vox, t, w, c = self._resample(blocks, T)
        if world_vox.shape[0] == 0:
            return 0
        return self._accumulate(world_vox, t, w, c, float(sign))

    def extract_mesh(
        self, weight_threshold: float = 1.0, incremental: bool = True
    ) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh of voxels with weight ≥ ``weight_threshold`` (vertex colours 0..1).

        Incremental by default: only the regions changed since the previous call are
        re-extracted (see :mod:`cloud_node.incremental_mesh`); the triangles are the same as a
        full extraction's, with vertices on region boundaries duplicated.
        """
        if not incremental:
            return grid_mesh(self._vbg, weight_threshold)
        return self._mesher.mesh(self._vbg, weight_threshold)

    def extract_mesh_arrays(self, weight_threshold: float = 1.0) -> MeshArrays:
        """The incremental mesh of :meth:`extract_mesh` as arrays (no Open3D mesh built)."""
        return self._mesher.mesh_arrays(self._vbg, weight_threshold)

    def mesh_stats(self) -> dict:
        """What the last incremental extraction did (regions cached / re-extracted, full or not)."""
        return dict(self._mesher.last_stats)

    def extract_point_cloud(self, weight_threshold: float = 1.0) -> o3d.geometry.PointCloud:
        """Zero-crossing points (normals, colours 0..1) of voxels with weight ≥ ``weight_threshold``."""
        return grid_point_cloud(self._vbg, weight_threshold)

    def extract_blocks(self) -> BlockSet:
        """All observed world blocks, e.g. to persist the model or serve it as blocks."""
        hm = self._vbg.hashmap()
        if hm.size() == 0:
            return empty_block_set(self.voxel_size_m, self.block_resolution, self.sdf_trunc_m)
        buf = np.sort(hm.active_buf_indices().numpy().astype(np.int64))
        return gather_blocks(self._vbg, buf, self.voxel_size_m, self.block_resolution, self.sdf_trunc_m)

    def block_count(self) -> int:
        """Blocks currently allocated in the world grid."""
        return int(self._vbg.hashmap().size())

    def block_capacity(self) -> int:
        """Blocks the grid holds before its hash map has to grow."""
        return int(self._vbg.hashmap().capacity())

    def clear(self) -> None:
        """Forget everything (a fresh grid: Open3D reuses erased buffers without zeroing them)."""
        self._vbg = make_voxel_block_grid(
            self.voxel_size_m, self.block_resolution, self.max_block_count, self.initial_blocks
        )
        self._mesher.invalidate()

    # ------------------------------------------------------------------ internals
    @property
    def _kernels(self) -> bool:
        """Fuse with the compiled loops (``use_kernels`` and numba usable here)."""
        return self.use_kernels and kernels.usable()

    def _check_grid(self, blocks: BlockSet) -> None:
        if not isinstance(blocks, BlockSet):
            raise GlobalModelError(f"blocks must be a BlockSet, got {type(blocks).__name__}")
        mine = (self.voxel_size_m, self.block_resolution, self.sdf_trunc_m)
        theirs = (blocks.voxel_size_m, blocks.block_resolution, blocks.sdf_trunc_m)
        if blocks.block_resolution != self.block_resolution or not np.allclose(mine, theirs, rtol=1e-6):
            raise GlobalModelError(
                f"fragment grid (voxel_size_m, block_resolution, sdf_trunc_m)={theirs} differs from the "
                f"global grid's {mine}"
            )

    def _resample(
        self, blocks: BlockSet, T_world_frag: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World voxels near the moved fragment surface and the fragment's values there.

        Returns (M,3) int64 world voxel indices, grouped by world block in block-code order
        (so :meth:`_accumulate` can find the blocks without sorting), and, per voxel, tsdf,
        weight (float64) and colour (M,3 float64).
        """
        vs = self.voxel_size_m
        # 1. Near-surface fragment voxels in world voxel units; the 8 corners of their cells.
        if self._kernels:
            rot_w = np.ascontiguousarray(T_world_frag[:3, :3])
            cell = kernels.surface_cells(
                blocks.keys, blocks.tsdf, blocks.weight, rot_w, T_world_frag[:3, 3] / vs
            )
            if cell.shape[0] == 0:
                return _empty_resample()
        else:
            surf = (blocks.weight > 0) & (np.abs(blocks.tsdf) < 1.0)
            b, z, y, x = np.nonzero(surf)
            if b.size == 0:
                return _empty_resample()
            R = self.block_resolution
            v = blocks.keys[b].astype(np.int64) * R + np.stack([x, y, z], axis=1)
            del b, x, y, z
            p_world = v.astype(np.float64) @ T_world_frag[:3, :3].T + T_world_frag[:3, 3] / vs
            cell = np.floor(p_world).astype(np.int64)
            del p_world, v
        world_vox = self._cell_corners(cell)
        del cell

        # 2. Interpolate the fragment at each world voxel mapped back into it: in one compiled
        # pass where numba is there and the fragment's block table fits, else chunk by chunk.
        T_frag_world = invert_rigid(T_world_frag)
        rot = np.ascontiguousarray(T_frag_world[:3, :3].T)
        shift = T_frag_world[:3, 3] / vs
        if self._kernels:
            table = _block_table(blocks.keys)
            if table is not None:
                tbl, lo, shape = table
                return kernels.interpolate_world_voxels(
                    world_vox,
                    rot,
                    shift,
                    blocks.tsdf,
                    blocks.weight,
                    blocks.color,
                    tbl,
                    lo,
                    shape,
                    self.min_observed_fraction,
                    _MIN_WEIGHT,
                )
        lookup = _FragmentLookup(blocks)
        out_vox, out_t, out_w, out_c = [], [], [], []
        for start in range(0, world_vox.shape[0], _CHUNK_VOXELS):
            g = world_vox[start : start + _CHUNK_VOXELS]
            q = g.astype(np.float64) @ rot + shift
            t, w, c, keep = lookup.interpolate(q, self.min_observed_fraction)
            if keep.any():
                out_vox.append(g[keep])
                out_t.append(t[keep])
                out_w.append(w[keep])
                out_c.append(c[keep])
        if not out_vox:
            return _empty_resample()
        return (
            np.concatenate(out_vox),
            np.concatenate(out_t),
            np.concatenate(out_w),
            np.concatenate(out_c),
        )

    def _cell_corners(self, cell: np.ndarray) -> np.ndarray:
        """Distinct corners of the (N,3) world cells, as (M,3) int64 voxels grouped by block.

        Why a bitmap: ``np.unique`` over the 8·N corner codes (millions) was the largest single
        cost of fusing; marking a dense bitmap over the cells' bounding box (laid out block by
        block, so its non-zero positions come out in block-code order) is several times cheaper.
        Falls back to sorting when the bounding box is too large for a bitmap.
        """
        R = self.block_resolution
        R3 = R**3
        if self._kernels:
            lo, hi = kernels.bounds(cell)
            hi = hi + 1
        else:
            lo = cell.min(axis=0)
            hi = cell.max(axis=0) + 1
        blo = lo // R
        nb = hi // R - blo + 1
        size = int(np.prod(nb)) * R3
        if size > _BITMAP_MAX_VOXELS:
            corners = (cell[:, None, :] + _CORNERS[None]).reshape(-1, 3)
            codes = np.unique(encode_keys(corners))
            vox = decode_keys(codes)
            order = np.argsort(encode_keys(vox // R), kind="stable")
            return vox[order]
        if self._kernels:
            return kernels.cell_corners(cell, blo, nb, R)
        # Per axis, the linear offset of coordinate c and of c + 1 (block part and voxel part).
        strides_block = np.array([nb[1] * nb[2] * R3, nb[2] * R3, R3], dtype=np.int64)
        strides_local = np.array([1, R, R * R], dtype=np.int64)  # x + y·R + z·R²
        parts = []
        for axis in range(3):
            c = cell[:, axis]
            per = []
            for off in (0, 1):
                cc = c + off
                bb = cc // R
                per.append((bb - blo[axis]) * strides_block[axis] + (cc - bb * R) * strides_local[axis])
            parts.append(per)
        bitmap = np.zeros(size, dtype=bool)
        for ox, oy, oz in _CORNERS:
            bitmap[parts[0][ox] + parts[1][oy] + parts[2][oz]] = True
        lin = np.flatnonzero(bitmap)
        del bitmap
        blk, rem = np.divmod(lin, R3)
        bx, r2 = np.divmod(blk, nb[1] * nb[2])
        by, bz = np.divmod(r2, nb[2])
        lz, r3 = np.divmod(rem, R * R)
        ly, lx = np.divmod(r3, R)
        out = np.empty((lin.shape[0], 3), dtype=np.int64)
        out[:, 0] = (bx + blo[0]) * R + lx
        out[:, 1] = (by + blo[1]) * R + ly
        out[:, 2] = (bz + blo[2]) * R + lz
        return out

    def _accumulate_numpy(
        self,
        T_view: np.ndarray,
        W_view: np.ndarray,
        C_view: np.ndarray,
        flat: np.ndarray,
        t: np.ndarray,
        w: np.ndarray,
        c: np.ndarray,
        sign: float,
    ) -> None:
        """NumPy's running weighted average (``kernels.accumulate_voxels`` compiled)."""
        W_old = W_view[flat].astype(np.float64)
        T_old = T_view[flat].astype(np.float64)
        C_old = C_view[flat].astype(np.float64)
        W_new = W_old + sign * w
        live = W_new >= _MIN_WEIGHT
        denom = np.where(live, W_new, 1.0)
        T_new = np.where(live, (T_old * W_old + sign * t * w) / denom, 0.0)
        C_sum = C_old * W_old[:, None] + sign * c * w[:, None]
        C_new = np.where(live[:, None], C_sum / denom[:, None], 0.0)
        W_new = np.where(live, np.minimum(W_new, self.weight_max), 0.0)
        T_view[flat] = np.clip(T_new, -1.0, 1.0)
        W_view[flat] = W_new
        C_view[flat] = np.clip(C_new, 0.0, 255.0)

    def _accumulate(self, vox: np.ndarray, t: np.ndarray, w: np.ndarray, c: np.ndarray, sign: float) -> int:
        """Running weighted average of (t, w, c) into world voxels ``vox`` (sign -1: remove)."""
        R = self.block_resolution
        R3 = R**3
        # Compiled, block run by block run, where the voxels come grouped by block in code order
        # (as _resample leaves them); else NumPy, through a per-voxel index into the blocks.
        runs = kernels.block_runs(vox, R) if self._kernels else None
        compiled = runs is not None and runs[3]
        if compiled:
            ukeys64, starts, local_idx, _ = runs
            check_key_range(ukeys64)
            ukeys = ukeys64.astype(np.int32)
        else:
            block = vox // R
            local = vox - block * R
            bcodes = encode_keys(block)
            if bcodes.shape[0] and np.all(bcodes[1:] >= bcodes[:-1]):  # grouped (from _resample)
                run_starts = np.flatnonzero(np.r_[True, bcodes[1:] != bcodes[:-1]])
                ucodes = bcodes[run_starts]
                inverse = np.repeat(
                    np.arange(run_starts.shape[0]), np.diff(np.r_[run_starts, bcodes.shape[0]])
                )
            else:
                ucodes, inverse = np.unique(bcodes, return_inverse=True)
            ukeys = decode_keys(ucodes).astype(np.int32)
        hm = self._vbg.hashmap()
        keys_t = o3d.core.Tensor(ukeys, device=CPU)
        if sign > 0:
            _, found = hm.find(keys_t)
            n_new = ukeys.shape[0] - int(found.numpy().sum())
            if hm.size() + n_new > self.max_block_count:
                raise GlobalModelError(
                    f"fusing needs {n_new} new blocks; the model has {hm.size()} of "
                    f"block_count={self.max_block_count}"
                )
            if n_new:
                new_buf, new_mask = hm.activate(keys_t)
                fresh = new_buf.numpy().astype(np.int64)[new_mask.numpy().astype(bool)]
                # Erased buffers come back with their old contents: start new blocks empty.
                for name in ("tsdf", "weight", "color"):
                    self._vbg.attribute(name).numpy()[fresh] = 0
        buf_t, found_t = hm.find(keys_t)
        buf = buf_t.numpy().astype(np.int64)
        found = found_t.numpy().astype(bool)

        # Views share memory with the grid; taken after activation, which may reallocate.
        T_view = self._vbg.attribute("tsdf").numpy().reshape(-1)
        W_view = self._vbg.attribute("weight").numpy().reshape(-1)
        C_view = self._vbg.attribute("color").numpy().reshape(-1, 3)
        if compiled:  # a block the grid lacks (on removal) is skipped
            base = np.where(found, buf * R3, -1)
            kernels.accumulate_voxels(
                T_view, W_view, C_view, base, starts, local_idx, t, w, c, sign, _MIN_WEIGHT, self.weight_max
            )
        else:
            vox_found = found[inverse]
            if not vox_found.all():  # removal from blocks the model never had: nothing to take away
                inverse, local, t, w, c = (
                    inverse[vox_found],
                    local[vox_found],
                    t[vox_found],
                    w[vox_found],
                    c[vox_found],
                )
            flat = buf[inverse] * R3 + local[:, 2] * (R * R) + local[:, 1] * R + local[:, 0]
            self._accumulate_numpy(T_view, W_view, C_view, flat, t, w, c, sign)

        touched = int(found.sum())
        self._mesher.mark_dirty(ukeys[found])
        if sign < 0:
            self._erase_empty(buf[found], ukeys[found])
        return touched

    def _erase_empty(self, buf: np.ndarray, keys: np.ndarray) -> None:
        """Free blocks whose voxels all lost their weight (after a removal)."""
        if buf.size == 0:
            return
        W = self._vbg.attribute("weight").numpy()
        empty = W[buf].reshape(buf.size, -1).max(axis=1) <= 0
        if empty.any():
            for name in ("tsdf", "weight", "color"):
                self._vbg.attribute(name).numpy()[buf[empty]] = 0
            self._vbg.hashmap().erase(o3d.core.Tensor(keys[empty], device=CPU))
