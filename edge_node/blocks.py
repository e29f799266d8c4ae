"""Sparse sets of TSDF voxel blocks: the unit a fragment is packed, sent and fused in.

Layout (checked against Open3D 0.20's ``VoxelBlockGrid`` with
``voxel_coordinates_and_flattened_indices``; ``tests/test_fusion.py`` re-checks it):

* A block with integer key ``k = (kx, ky, kz)`` holds ``R³`` voxels (``R = block_resolution``).
* Within a block, the flattened voxel index is ``x + y·R + z·R²`` for the local coordinate
  ``(x, y, z)``: the per-block arrays are C-ordered and indexed ``[z, y, x]`` (colour
  ``[z, y, x, channel]``).
* A voxel's global integer index is ``v = k·R + (x, y, z)`` and it sits at ``v · voxel_size_m``
  in the grid's frame: the voxel *corner*, not ``(v + 0.5)·voxel_size_m``. Open3D both evaluates
  the SDF there when integrating and places marching-cubes vertices with that convention.
* ``tsdf`` is normalised by the truncation distance (Open3D's convention): a voxel ``d`` metres in
  front of the surface stores ``min(d / sdf_trunc_m, 1)``; unobserved voxels have ``weight == 0``.

Quantisation for the wire: ``tsdf_q = round(tsdf·127)`` as int8 (error ≤ 0.5/127 of
``sdf_trunc_m``), weights clipped to ``0..255`` as uint8 (lossless for the integer observation
counts that fragment volumes clamp to 255), colour rounded to uint8.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Block keys (and global voxel indices) are packed into one int64 with 21 bits per axis.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
KEY_MIN = -_KEY_OFFSET
KEY_MAX = _KEY_OFFSET - 1
_TSDF_Q_SCALE = 127.0


class BlockSetError(ValueError):
    """A block set (or its quantised form) has inconsistent shapes, dtypes or parameters."""


def check_key_range(keys: np.ndarray) -> None:
    """Raise :class:`BlockSetError` if any coordinate of ``keys`` cannot be encoded."""
    k = np.asarray(keys)
    if k.size and (k.min() < KEY_MIN or k.max() > KEY_MAX):
        raise BlockSetError(f"coordinates outside the encodable range [{KEY_MIN}, {KEY_MAX}]")


def encode_keys(keys: np.ndarray) -> np.ndarray:
    """Pack (N,3) integer coordinates into sortable int64 codes (21 bits per axis).

    Why: a single int64 per block lets fusion look blocks up with ``np.searchsorted`` and
    deduplicate with ``np.unique`` instead of Python dictionaries.
    """
    k = np.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3:
        raise BlockSetError(f"keys must have shape (N, 3), got {k.shape}")
    k = k.astype(np.int64, copy=False)
    check_key_range(k)
    k = k + _KEY_OFFSET
    return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


def decode_keys(codes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_keys`: int64 codes to (N,3) int64 coordinates."""
    c = np.asarray(codes, dtype=np.int64)
    mask = (1 << _KEY_BITS) - 1
    out = np.empty((c.shape[0], 3), dtype=np.int64)
    out[:, 0] = (c >> (2 * _KEY_BITS)) & mask
    out[:, 1] = (c >> _KEY_BITS) & mask
    out[:, 2] = c & mask
    return out - _KEY_OFFSET


def _check_params(voxel_size_m: float, block_resolution: int, sdf_trunc_m: float) -> None:
    if not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
        raise BlockSetError(f"voxel_size_m must be a positive finite number, got {voxel_size_m}")
    if int(block_resolution) != block_resolution or block_resolution < 1:
        raise BlockSetError(f"block_resolution must be a positive integer, got {block_resolution}")
    if not (np.isfinite(sdf_trunc_m) and sdf_trunc_m > 0):
        raise BlockSetError(f"sdf_trunc_m must be a positive finite number, got {sdf_trunc_m}")


@dataclass
class BlockSet:
    """A sparse set of TSDF voxel blocks in one frame (see the module docstring for layout)."""

    voxel_size_m: float
    block_resolution: int
    sdf_trunc_m: float
    keys: np.ndarray  # (N,3) int32 block coordinates
    tsdf: np.ndarray  # (N,R,R,R) float32, [z,y,x], distance / sdf_trunc_m in [-1, 1]
    weight: np.ndarray  # (N,R,R,R) float32
    color: np.ndarray  # (N,R,R,R,3) float32 in 0..255

    def __post_init__(self) -> None:
        _check_params(self.voxel_size_m, self.block_resolution, self.sdf_trunc_m)
        self.block_resolution = int(self.block_resolution)
        R = self.block_resolution
        self.keys = np.ascontiguousarray(self.keys, dtype=np.int32)
        if self.keys.ndim != 2 or self.keys.shape[1] != 3:
            raise BlockSetError(f"keys must have shape (N, 3), got {self.keys.shape}")
        n = self.keys.shape[0]
        self.tsdf = np.ascontiguousarray(self.tsdf, dtype=np.float32)
        self.weight = np.ascontiguousarray(self.weight, dtype=np.float32)
        self.color = np.ascontiguousarray(self.color, dtype=np.float32)
        for name, arr, shape in (
            ("tsdf", self.tsdf, (n, R, R, R)),
            ("weight", self.weight, (n, R, R, R)),
            ("color", self.color, (n, R, R, R, 3)),
        ):
            if arr.shape != shape:
                raise BlockSetError(f"{name} must have shape {shape}, got {arr.shape}")

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    @property
    def voxels_per_block(self) -> int:
        return self.block_resolution**3

    @property
    def nbytes(self) -> int:
        """Raw float32 payload size, for budgets and reports."""
        return int(self.keys.nbytes + self.tsdf.nbytes + self.weight.nbytes + self.color.nbytes)

    def voxel_indices(self) -> np.ndarray:
        """(N,R,R,R,3) int64 global voxel indices ``key·R + (x, y, z)`` matching the [z,y,x] layout."""
        R = self.block_resolution
        r = np.arange(R, dtype=np.int64)
        zz, yy, xx = np.meshgrid(r, r, r, indexing="ij")
        local = np.stack([xx, yy, zz], axis=-1)  # [z,y,x] -> (x,y,z)
        return self.keys.astype(np.int64)[:, None, None, None, :] * R + local[None]

    def voxel_positions_m(self) -> np.ndarray:
        """(N,R,R,R,3) float64 voxel positions in the block set's frame (``v · voxel_size_m``)."""
        return self.voxel_indices().astype(np.float64) * self.voxel_size_m


@dataclass
class QuantisedBlocks:
    """The compact wire form of a :class:`BlockSet` (grid parameters travel separately)."""

    keys: np.ndarray  # (N,3) int32
    tsdf_q: np.ndarray  # (N,R,R,R) int8 = round(tsdf·127)
    weight_q: np.ndarray  # (N,R,R,R) uint8 = clip(round(weight), 0, 255)
    color_q: np.ndarray  # (N,R,R,R,3) uint8

    def __post_init__(self) -> None:
        for name, arr, dtype in (
            ("keys", self.keys, np.int32),
            ("tsdf_q", self.tsdf_q, np.int8),
            ("weight_q", self.weight_q, np.uint8),
            ("color_q", self.color_q, np.uint8),
        ):
            if np.asarray(arr).dtype != dtype:
                raise BlockSetError(f"{name} must have dtype {np.dtype(dtype)}, got {np.asarray(arr).dtype}")
        if self.keys.ndim != 2 or self.keys.shape[1] != 3:
            raise BlockSetError(f"keys must have shape (N, 3), got {self.keys.shape}")
        n = self.keys.shape[0]
        if self.tsdf_q.ndim != 4 or self.tsdf_q.shape[0] != n:
            raise BlockSetError(f"tsdf_q must have shape (N={n}, R, R, R), got {self.tsdf_q.shape}")
        R = self.tsdf_q.shape[1]
        if self.tsdf_q.shape != (n, R, R, R):
            raise BlockSetError(f"tsdf_q must have cubic blocks, got {self.tsdf_q.shape}")
        if self.weight_q.shape != (n, R, R, R):
            raise BlockSetError(f"weight_q must have shape {(n, R, R, R)}, got {self.weight_q.shape}")
        if self.color_q.shape != (n, R, R, R, 3):
            raise BlockSetError(f"color_q must have shape {(n, R, R, R, 3)}, got {self.color_q.shape}")

    @property
    def block_resolution(self) -> int:
        return int(self.tsdf_q.shape[1])

    @property
    def nbytes(self) -> int:
        return int(self.keys.nbytes + self.tsdf_q.nbytes + self.weight_q.nbytes + self.color_q.nbytes)


def quantise(blocks: BlockSet) -> QuantisedBlocks:
    """Quantise a block set to int8 TSDF / uint8 weight / uint8 colour (about 4× smaller than f32)."""
    tsdf_q = np.rint(np.clip(blocks.tsdf, -1.0, 1.0) * _TSDF_Q_SCALE).astype(np.int8)
    weight_q = np.clip(np.rint(blocks.weight), 0, 255).astype(np.uint8)
    color_q = np.clip(np.rint(blocks.color), 0, 255).astype(np.uint8)
    return QuantisedBlocks(blocks.keys.astype(np.int32), tsdf_q, weight_q, color_q)


def dequantise(
    q: QuantisedBlocks, voxel_size_m: float, block_resolution: int, sdf_trunc_m: float
) -> BlockSet:
    """Rebuild a float32 block set from its quantised form and the grid parameters."""
    if q.block_resolution != block_resolution:
        raise BlockSetError(
            f"quantised blocks have resolution {q.block_resolution}, expected {block_resolution}"
        )
    return BlockSet(
        voxel_size_m=float(voxel_size_m),
        block_resolution=int(block_resolution),
        sdf_trunc_m=float(sdf_trunc_m),
        keys=q.keys.astype(np.int32),
        tsdf=q.tsdf_q.astype(np.float32) / np.float32(_TSDF_Q_SCALE),
        weight=q.weight_q.astype(np.float32),
        color=q.color_q.astype(np.float32),
    )


def empty_block_set(voxel_size_m: float, block_resolution: int, sdf_trunc_m: float) -> BlockSet:
    """A block set with no blocks (what an empty volume extracts to)."""
    R = int(block_resolution)
    return BlockSet(
        voxel_size_m=float(voxel_size_m),
        block_resolution=R,
        sdf_trunc_m=float(sdf_trunc_m),
        keys=np.zeros((0, 3), np.int32),
        tsdf=np.zeros((0, R, R, R), np.float32),
        weight=np.zeros((0, R, R, R), np.float32),
        color=np.zeros((0, R, R, R, 3), np.float32),
    )


def subset(blocks: BlockSet, mask: np.ndarray) -> BlockSet:
    """Blocks selected by a boolean mask of length N or by an integer index array."""
    sel = np.asarray(mask)
    if sel.dtype == bool:
        if sel.shape != (len(blocks),):
            raise BlockSetError(f"boolean mask must have shape ({len(blocks)},), got {sel.shape}")
    elif np.issubdtype(sel.dtype, np.integer):
        if sel.ndim != 1:
            raise BlockSetError(f"index array must be 1-D, got shape {sel.shape}")
        if sel.size and (sel.min() < -len(blocks) or sel.max() >= len(blocks)):
            raise BlockSetError(f"block index out of range for {len(blocks)} blocks")
    else:
        raise BlockSetError(f"mask must be boolean or integer, got dtype {sel.dtype}")
    return BlockSet(
        voxel_size_m=blocks.voxel_size_m,
        block_resolution=blocks.block_resolution,
        sdf_trunc_m=blocks.sdf_trunc_m,
        keys=blocks.keys[sel],
        tsdf=blocks.tsdf[sel],
        weight=blocks.weight[sel],
        color=blocks.color[sel],
    )


def concat(parts: Sequence[BlockSet]) -> BlockSet:
    """Join block sets of one grid; a key may appear only once (a block set is a set)."""
    if len(parts) == 0:
        raise BlockSetError("concat needs at least one block set")
    first = parts[0]
    for p in parts[1:]:
        if (p.voxel_size_m, p.block_resolution, p.sdf_trunc_m) != (
            first.voxel_size_m,
            first.block_resolution,
            first.sdf_trunc_m,
        ):
            raise BlockSetError(
                "cannot concat block sets with different grids: "
                f"{(p.voxel_size_m, p.block_resolution, p.sdf_trunc_m)} vs "
                f"{(first.voxel_size_m, first.block_resolution, first.sdf_trunc_m)}"
            )
    keys = np.concatenate([p.keys for p in parts], axis=0)
    if np.unique(encode_keys(keys)).shape[0] != keys.shape[0]:
        raise BlockSetError("concat would duplicate block keys")
    return BlockSet(
        voxel_size_m=first.voxel_size_m,
        block_resolution=first.block_resolution,
        sdf_trunc_m=first.sdf_trunc_m,
        keys=keys,
        tsdf=np.concatenate([p.tsdf for p in parts], axis=0),
        weight=np.concatenate([p.weight for p in parts], axis=0),
        color=np.concatenate([p.color for p in parts], axis=0),
    )
