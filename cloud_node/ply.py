"""Binary PLY bytes of a coloured triangle mesh straight from numpy arrays.

Why: the cloud serves its mesh as PLY after every mesh build. Going through Open3D (a legacy
``TriangleMesh`` written to a file in doubles, then read back) took 166 ms for a 444k-triangle
room mesh on the bench host; packing float32 positions and normals, 8-bit colours and int32
faces with numpy takes 37 ms and gives two thirds of the bytes (12.3 MB against 18.1 MB). Open3D,
MeshLab and ``plyfile`` read the result as they read Open3D's own.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["MeshArrays", "PlyError", "encode_ply"]


class PlyError(ValueError):
    """Arrays that do not make a triangle mesh (shapes, indices out of range)."""


class MeshArrays(NamedTuple):
    """A triangle mesh as arrays: (V,3) positions in metres, (F,3) vertex indices, (V,3) colours
    in 0..1 and (V,3) normals (all zero: none)."""

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray
    normals: np.ndarray


_VERTEX = np.dtype([("p", "<f4", (3,)), ("n", "<f4", (3,)), ("c", "u1", (3,))])
_FACE = np.dtype([("k", "u1"), ("i", "<i4", (3,))])
_HEADER = (
    "ply\n"
    "format binary_little_endian 1.0\n"
    "comment edgerecon cloud mesh\n"
    "element vertex {nv}\n"
    "property float x\nproperty float y\nproperty float z\n"
    "property float nx\nproperty float ny\nproperty float nz\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    "element face {nf}\n"
    "property list uchar int vertex_indices\n"
    "end_header\n"
)


def encode_ply(mesh: MeshArrays) -> bytes:
    """Binary little-endian PLY: float32 position and normal, uchar colour per vertex; faces as
    ``uchar 3`` + three int32 indices."""
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    C = np.asarray(mesh.colors)
    N = np.asarray(mesh.normals)
    if V.ndim != 2 or V.shape[1] != 3:
        raise PlyError(f"vertices must be (V,3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise PlyError(f"triangles must be (F,3), got {F.shape}")
    for name, a in (("colors", C), ("normals", N)):
        if a.shape != V.shape:
            raise PlyError(f"{name} must be {V.shape} like the vertices, got {a.shape}")
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise PlyError(f"triangle indices must be in [0, {V.shape[0]}), got [{F.min()}, {F.max()}]")
    va = np.empty(V.shape[0], _VERTEX)
    va["p"] = V
    va["n"] = N
    va["c"] = np.clip(np.rint(C * 255.0), 0, 255)
    fa = np.empty(F.shape[0], _FACE)
    fa["k"] = 3
    fa["i"] = F
    head = _HEADER.format(nv=V.shape[0], nf=F.shape[0]).encode("ascii")
    return b"".join((head, va.tobytes(), fa.tobytes()))
