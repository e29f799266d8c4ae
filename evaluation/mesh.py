"""Surface accuracy of a reconstruction against a reference surface.

Both surfaces are turned into point samples (uniform by area for meshes) and compared
with nearest-neighbour distances (scipy ``cKDTree``), the usual practice of the
Tanks-and-Temples / ETH3D style evaluations:

- ``accuracy_m``: mean distance from reconstructed samples to the reference samples;
- ``completeness_m``: mean distance from reference samples to the reconstructed samples;
- ``chamfer_m``: the mean of the two;
- ``precision`` / ``recall``: fraction of those distances below ``threshold_m``;
  ``fscore`` their harmonic mean;
- ``rmse_m`` (seed eq. 34): ``sqrt(mean_i d(p_i, S_ref)^2)`` over the reconstructed
  samples ``p_i`` — the root-mean-square of the accuracy distances;
- ``iou`` (seed eq. 5): ``|V_rec ∩ V_ref| / |V_rec ∪ V_ref|`` where ``V`` is the set of
  voxels of edge ``iou_voxel_m`` occupied by each sample set.

Distances are to the other sample set, not to the exact surface, so they carry a small
positive bias of the order of the sample spacing (about ``0.5 * sqrt(area / n_samples)``
in-plane, much less along the normal for offsets larger than the spacing).

``reference_kind`` says what the reference is: ``"gt_mesh"`` (a synthetic scene's mesh)
or ``"pseudo_gt_depth"`` (points seen by the ground-truth depth and poses, for real data).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

__all__ = ["REFERENCE_KINDS", "MeshError", "MeshMetrics", "mesh_metrics", "sample_surface"]

REFERENCE_KINDS = ("gt_mesh", "pseudo_gt_depth")


class MeshError(ValueError):
    """Bad surface input: unknown geometry type, wrong shapes, bad parameters."""


def _as_points(arr: Any, name: str) -> np.ndarray:
    pts = np.asarray(arr, dtype=np.float64)
    if pts.size == 0:
        return np.zeros((0, 3), dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise MeshError(f"{name} must be an (N,3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise MeshError(f"{name} contains non-finite coordinates")
    return pts


def _sample_triangles(vertices: np.ndarray, triangles: np.ndarray, n_points: int, seed: int) -> np.ndarray:
    """Uniform-by-area samples on a triangle soup, with numpy's seeded generator.

    Done here rather than with Open3D's ``sample_points_uniformly`` so the result depends
    only on ``seed`` (Open3D's generator is process-global state).
    """
    a = vertices[triangles[:, 0]]
    b = vertices[triangles[:, 1]]
    c = vertices[triangles[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(areas.sum())
    if not math.isfinite(total) or total <= 0.0:
        # Degenerate (zero-area) mesh: its vertices are all the surface there is.
        return np.unique(vertices[triangles.reshape(-1)], axis=0)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(areas), size=n_points, p=areas / total)
    r1 = np.sqrt(rng.random(n_points))
    r2 = rng.random(n_points)
    w_a = 1.0 - r1
    w_b = r1 * (1.0 - r2)
    w_c = r1 * r2
    return w_a[:, None] * a[tri] + w_b[:, None] * b[tri] + w_c[:, None] * c[tri]


def sample_surface(mesh_or_points: Any, n_points: int, seed: int = 0) -> np.ndarray:
    """Points on a surface: ``n_points`` uniform-by-area samples of a mesh, or the points as given.

    Accepts an Open3D legacy ``TriangleMesh`` or ``PointCloud``, a tensor-API geometry
    (converted with ``to_legacy``), or an ``(N,3)`` array. Point sets pass through
    unchanged (they already are samples); a mesh without triangles gives its vertices.
    Returns ``(M,3)`` float64, possibly ``M == 0`` for empty input.
    """
    if int(n_points) != n_points or n_points < 1:
        raise MeshError(f"n_points must be a positive integer, got {n_points}")
    geom = mesh_or_points
    if hasattr(geom, "to_legacy") and not isinstance(geom, o3d.geometry.Geometry):
        geom = geom.to_legacy()
    if isinstance(geom, o3d.geometry.TriangleMesh):
        vertices = np.asarray(geom.vertices, dtype=np.float64)
        triangles = np.asarray(geom.triangles, dtype=np.int64)
        if len(vertices) == 0:
            return np.zeros((0, 3), dtype=np.float64)
        if not np.all(np.isfinite(vertices)):
            raise MeshError("mesh has non-finite vertex coordinates")
        if len(triangles) == 0:
            return vertices.copy()
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise MeshError("mesh triangles index vertices that do not exist")
        return _sample_triangles(vertices, triangles, int(n_points), seed)
    if isinstance(geom, o3d.geometry.PointCloud):
        return _as_points(np.asarray(geom.points), "point cloud")
    if isinstance(geom, np.ndarray | list | tuple):
        return _as_points(geom, "points")
    raise MeshError(
        f"cannot sample a surface from {type(mesh_or_points).__name__}: "
        "expected open3d TriangleMesh, PointCloud or an (N,3) array"
    )


def _none_if_not_finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class MeshMetrics:
    """Surface-accuracy figures of one reconstruction against one reference (see module doc)."""

    accuracy_m: float
    completeness_m: float
    chamfer_m: float
    precision: float
    recall: float
    fscore: float
    rmse_m: float
    iou: float
    threshold_m: float
    iou_voxel_m: float
    reference_kind: str
    n_rec_points: int
    n_ref_points: int

    def as_dict(self) -> dict[str, float | int | str | None]:
        """JSON-safe values: infinite distances (empty surfaces) become ``None``."""
        return {
            "accuracy_m": _none_if_not_finite(self.accuracy_m),
            "completeness_m": _none_if_not_finite(self.completeness_m),
            "chamfer_m": _none_if_not_finite(self.chamfer_m),
            "precision": _none_if_not_finite(self.precision),
            "recall": _none_if_not_finite(self.recall),
            "fscore": _none_if_not_finite(self.fscore),
            "rmse_m": _none_if_not_finite(self.rmse_m),
            "iou": _none_if_not_finite(self.iou),
            "threshold_m": float(self.threshold_m),
            "iou_voxel_m": float(self.iou_voxel_m),
            "reference_kind": self.reference_kind,
            "n_rec_points": int(self.n_rec_points),
            "n_ref_points": int(self.n_ref_points),
        }


def _voxel_iou(a: np.ndarray, b: np.ndarray, voxel_m: float) -> float:
    if len(a) == 0 or len(b) == 0:
        return 0.0
    va = np.unique(np.floor(a / voxel_m).astype(np.int64), axis=0)
    vb = np.unique(np.floor(b / voxel_m).astype(np.int64), axis=0)
    n_union = len(np.unique(np.concatenate([va, vb]), axis=0))
    n_inter = len(va) + len(vb) - n_union
    return float(n_inter) / float(n_union)


def _transform(points: np.ndarray, T: np.ndarray | None) -> np.ndarray:
    if T is None or len(points) == 0:
        return points
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise MeshError(f"T_ref_rec must be a finite 4x4 matrix, got shape {T.shape}")
    return points @ T[:3, :3].T + T[:3, 3]


def mesh_metrics(
    rec: Any,
    ref: Any,
    threshold_m: float = 0.05,
    n_samples: int = 200_000,
    T_ref_rec: np.ndarray | None = None,
    seed: int = 0,
    iou_voxel_m: float = 0.05,
    reference_kind: str = "gt_mesh",
) -> MeshMetrics:
    """Compare a reconstructed surface ``rec`` with a reference ``ref`` (meshes or points).

    ``T_ref_rec`` maps the reconstruction's frame into the reference frame (e.g. the ATE
    alignment ``T_gt_est``) and is applied to the reconstructed samples first. An empty
    side gives infinite distances, zero precision/recall/F-score and IoU 0.
    """
    if not (math.isfinite(threshold_m) and threshold_m > 0):
        raise MeshError(f"threshold_m must be a positive number, got {threshold_m}")
    if not (math.isfinite(iou_voxel_m) and iou_voxel_m > 0):
        raise MeshError(f"iou_voxel_m must be a positive number, got {iou_voxel_m}")
    if reference_kind not in REFERENCE_KINDS:
        raise MeshError(f"reference_kind must be one of {REFERENCE_KINDS}, got {reference_kind!r}")

    rec_pts = _transform(sample_surface(rec, n_samples, seed), T_ref_rec)
    # A different stream for the reference so that identical meshes are not sampled at
    # identical points (which would hide the sampling floor of the metric).
    ref_pts = sample_surface(ref, n_samples, seed + 1)

    inf = float("inf")
    if len(rec_pts) == 0 or len(ref_pts) == 0:
        return MeshMetrics(
            accuracy_m=inf,
            completeness_m=inf,
            chamfer_m=inf,
            precision=0.0,
            recall=0.0,
            fscore=0.0,
            rmse_m=inf,
            iou=0.0,
            threshold_m=float(threshold_m),
            iou_voxel_m=float(iou_voxel_m),
            reference_kind=reference_kind,
            n_rec_points=len(rec_pts),
            n_ref_points=len(ref_pts),
        )

    d_rec_ref, _ = cKDTree(ref_pts).query(rec_pts, k=1)
    d_ref_rec, _ = cKDTree(rec_pts).query(ref_pts, k=1)
    accuracy = float(np.mean(d_rec_ref))
    completeness = float(np.mean(d_ref_rec))
    precision = float(np.mean(d_rec_ref < threshold_m))
    recall = float(np.mean(d_ref_rec < threshold_m))
    fscore = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return MeshMetrics(
        accuracy_m=accuracy,
        completeness_m=completeness,
        chamfer_m=0.5 * (accuracy + completeness),
        precision=precision,
        recall=recall,
        fscore=float(fscore),
        rmse_m=float(np.sqrt(np.mean(d_rec_ref**2))),
        iou=_voxel_iou(rec_pts, ref_pts, iou_voxel_m),
        threshold_m=float(threshold_m),
        iou_voxel_m=float(iou_voxel_m),
        reference_kind=reference_kind,
        n_rec_points=len(rec_pts),
        n_ref_points=len(ref_pts),
    )


def ply_vertex_count(path: Path) -> int | None:
    """The vertex count a PLY file's header declares (None: no such file, or no count)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    return ply_header_vertex_count(head)


def ply_header_vertex_count(head: bytes) -> int | None:
    """The vertex count declared in a PLY file's first bytes (None: not a PLY, or no count)."""
    declared = re.search(rb"element vertex (\d+)", head) if head.startswith(b"ply") else None
    return int(declared.group(1)) if declared else None
