"""How far a dataset's ground-truth poses agree with its own depth images.

ATE and the pseudo ground-truth surface both trust the ground-truth poses. Where those poses were
themselves estimated (7-Scenes: KinectFusion on the same depth), a reconstruction that is
consistent with the depth can be scored worse for it. This module measures the disagreement
directly, with no reconstruction involved: for a pair of frames ``(i, j)`` that see the same
surface, the depth of ``j`` is aligned to the depth of ``i`` by point-to-plane ICP *started from
the ground-truth relative pose*, and the result is compared with that start:

* ``shift_m`` / ``shift_deg``: how far ICP moved the ground-truth relative pose;
* ``fitness_gt`` / ``fitness_icp``: the fraction of ``j``'s points within ``distance_m`` of
  ``i``'s surface at the ground-truth pose and after ICP.

On exact ground truth ICP only slides within its noise (a few millimetres) and the fitness does
not rise; a shift of centimetres *with* a clearly higher fitness means the depth images fit
together better somewhere other than where the ground truth puts them. Pairs a frame apart give
the noise floor of the check on the same data.

Pure numpy/Open3D on plain arrays (depth in metres, ``K``, ``T_world_cam``), like the rest of
``evaluation``; ``bench.gt_consistency`` reads a dataset and prints the figures.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from evaluation.pseudo_gt import PseudoGtError, backproject_depth

__all__ = [
    "ConsistencyError",
    "PairCheck",
    "check_pair",
    "gap_pairs",
    "revisit_pairs",
    "summarise",
]

_o3c = o3d.core
_reg = o3d.t.pipelines.registration


class ConsistencyError(ValueError):
    """Bad input to the consistency check: poses, depth images, parameters."""


@dataclass
class PairCheck:
    """One frame pair: how ICP from the ground-truth relative pose moved it."""

    i: int
    j: int
    shift_m: float
    shift_deg: float
    fitness_gt: float
    fitness_icp: float
    rmse_gt_m: float
    rmse_icp_m: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def _angle_deg(R: np.ndarray) -> float:
    # The rotation vector's magnitude, as evaluation.trajectory.rpe measures it (arccos of the
    # trace loses precision near 0, where the shifts of exact poses are).
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


def _check_poses(T_world_cam: np.ndarray) -> np.ndarray:
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise ConsistencyError(f"poses must be a finite (N,4,4) array, got shape {T.shape}")
    return T


def revisit_pairs(
    T_world_cam: np.ndarray,
    n_pairs: int,
    min_gap: int = 150,
    max_distance_m: float = 0.3,
    max_angle_deg: float = 15.0,
    seed: int = 0,
    max_tries: int = 200_000,
) -> list[tuple[int, int]]:
    """Up to ``n_pairs`` random pairs ``i < j`` at least ``min_gap`` frames apart whose
    ground-truth poses are within ``max_distance_m`` and ``max_angle_deg`` of each other (the
    camera came back to a place it saw before). Sorted; fewer when the sequence has fewer."""
    T = _check_poses(T_world_cam)
    n = len(T)
    if n_pairs < 1 or min_gap < 1:
        raise ConsistencyError(f"n_pairs and min_gap must be positive, got {n_pairs}, {min_gap}")
    if n <= min_gap:
        return []
    rng = np.random.default_rng(seed)
    found: set[tuple[int, int]] = set()
    for _ in range(max_tries):
        if len(found) >= n_pairs:
            break
        i = int(rng.integers(0, n - min_gap))
        j = int(rng.integers(i + min_gap, n))
        T_i_j = np.linalg.inv(T[i]) @ T[j]
        if np.linalg.norm(T_i_j[:3, 3]) <= max_distance_m and _angle_deg(T_i_j[:3, :3]) <= max_angle_deg:
            found.add((i, j))
    return sorted(found)


def gap_pairs(n_frames: int, gap: int, n_pairs: int) -> list[tuple[int, int]]:
    """``n_pairs`` pairs ``(i, i + gap)`` spread evenly over the sequence."""
    if gap < 1 or n_pairs < 1:
        raise ConsistencyError(f"gap and n_pairs must be positive, got {gap}, {n_pairs}")
    if n_frames <= gap:
        return []
    starts = np.unique(np.linspace(0, n_frames - gap - 1, n_pairs).round().astype(int))
    return [(int(i), int(i) + gap) for i in starts]


def _cloud(
    depth_m: np.ndarray, K: np.ndarray, voxel_m: float, depth_max_m: float
) -> o3d.t.geometry.PointCloud:
    try:
        pts = backproject_depth(depth_m, K, np.eye(4), stride_px=2, max_depth_m=depth_max_m)
    except PseudoGtError as e:
        raise ConsistencyError(str(e)) from e
    pc = o3d.t.geometry.PointCloud(_o3c.Tensor(np.ascontiguousarray(pts, dtype=np.float32)))
    if len(pc.point.positions) >= 100:
        pc = pc.voxel_down_sample(voxel_m)
    if len(pc.point.positions) < 100:
        raise ConsistencyError(f"a depth image gave {len(pc.point.positions)} points; at least 100 needed")
    pc.estimate_normals(max_nn=30, radius=5.0 * voxel_m)
    return pc


def check_pair(
    depth_i_m: np.ndarray,
    depth_j_m: np.ndarray,
    K: np.ndarray,
    T_world_i: np.ndarray,
    T_world_j: np.ndarray,
    *,
    i: int = 0,
    j: int = 1,
    voxel_m: float = 0.01,
    distance_m: float = 0.015,
    depth_max_m: float = 4.0,
) -> PairCheck:
    """ICP of frame ``j``'s depth onto frame ``i``'s from their ground-truth relative pose:
    first with correspondences up to twice ``distance_m``, then up to ``distance_m``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConsistencyError(f"K must be a finite 3x3 pinhole matrix, got {K.tolist()}")
    if voxel_m <= 0 or distance_m <= 0 or depth_max_m <= 0:
        raise ConsistencyError("voxel_m, distance_m and depth_max_m must be positive")
    T = _check_poses(np.stack([T_world_i, T_world_j]))
    T_gt = np.linalg.inv(T[0]) @ T[1]
    A = _cloud(depth_i_m, K, voxel_m, depth_max_m)
    B = _cloud(depth_j_m, K, voxel_m, depth_max_m)
    est = _reg.TransformationEstimationPointToPlane()
    crit = _reg.ICPConvergenceCriteria(1e-7, 1e-7, 50)
    res = _reg.icp(B, A, 2.0 * distance_m, _o3c.Tensor(T_gt), est, crit)
    res = _reg.icp(B, A, distance_m, res.transformation, est, crit)
    T_icp = res.transformation.numpy().astype(np.float64)
    before = _reg.evaluate_registration(B, A, distance_m, _o3c.Tensor(T_gt))
    after = _reg.evaluate_registration(B, A, distance_m, _o3c.Tensor(T_icp))
    D = np.linalg.inv(T_gt) @ T_icp
    return PairCheck(
        i=int(i),
        j=int(j),
        shift_m=float(np.linalg.norm(T_icp[:3, 3] - T_gt[:3, 3])),
        shift_deg=_angle_deg(D[:3, :3]),
        fitness_gt=float(before.fitness),
        fitness_icp=float(after.fitness),
        rmse_gt_m=float(before.inlier_rmse),
        rmse_icp_m=float(after.inlier_rmse),
    )


def summarise(checks: Sequence[PairCheck], fitness_margin: float = 0.03) -> dict[str, float | int | None]:
    """Median / p90 shift, median fitness at the ground truth and after ICP, and how many pairs
    ICP fitted better by more than ``fitness_margin``."""
    if not checks:
        return {
            "pairs": 0,
            "shift_m_median": None,
            "shift_m_p90": None,
            "shift_deg_median": None,
            "fitness_gt_median": None,
            "fitness_icp_median": None,
            "icp_fits_better": 0,
        }
    shift = np.array([c.shift_m for c in checks])
    return {
        "pairs": len(checks),
        "shift_m_median": float(np.median(shift)),
        "shift_m_p90": float(np.percentile(shift, 90)),
        "shift_deg_median": float(np.median([c.shift_deg for c in checks])),
        "fitness_gt_median": float(np.median([c.fitness_gt for c in checks])),
        "fitness_icp_median": float(np.median([c.fitness_icp for c in checks])),
        "icp_fits_better": int(sum(c.fitness_icp > c.fitness_gt + fitness_margin for c in checks)),
    }
