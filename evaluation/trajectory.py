"""Trajectory accuracy: timestamp association, Umeyama alignment, ATE and RPE.

The estimated and ground-truth trajectories live in different world frames (each
SLAM run picks its own origin), so ATE is measured after the rigid (or similarity)
transform that best maps the estimated positions onto the ground truth, as in the
TUM RGB-D benchmark tools. RPE compares relative motions and needs no alignment.

Poses are camera-to-world, ``T_world_cam`` (4x4 float64), as in TUM ``groundtruth.txt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "AteResult",
    "RpeResult",
    "TrajectoryError",
    "associate",
    "ate",
    "read_tum_trajectory",
    "rpe",
    "umeyama",
    "write_tum_trajectory",
]


class TrajectoryError(ValueError):
    """Bad trajectory input: wrong shapes, too few matches, degenerate geometry."""


# ---------------------------------------------------------------------------
# TUM files
# ---------------------------------------------------------------------------


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file (``ts tx ty tz qx qy qz qw`` per line, ``#`` comments).

    Returns ``(timestamps_s (N,), T (N,4,4))`` sorted by timestamp. Kept here (rather than
    imported from the data sources) so evaluation depends on nothing but numpy/scipy.
    """
    path = Path(path)
    rows: list[list[float]] = []
    with path.open("r", encoding="utf-8") as fh:
        for line_no, raw in enumerate(fh, start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 8:
                raise TrajectoryError(
                    f"{path}:{line_no}: expected 8 values 'ts tx ty tz qx qy qz qw', got {len(parts)}"
                )
            try:
                rows.append([float(p) for p in parts])
            except ValueError as exc:
                raise TrajectoryError(f"{path}:{line_no}: non-numeric value in {line!r}") from exc
    if not rows:
        return np.zeros(0, dtype=np.float64), np.zeros((0, 4, 4), dtype=np.float64)
    data = np.asarray(rows, dtype=np.float64)
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    quat = data[:, 4:8]
    norms = np.linalg.norm(quat, axis=1)
    if np.any(norms < 1e-9) or not np.all(np.isfinite(data)):
        raise TrajectoryError(f"{path}: zero-norm quaternion or non-finite value")
    T = np.tile(np.eye(4), (len(data), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(quat / norms[:, None]).as_matrix()  # scipy: (x, y, z, w)
    T[:, :3, 3] = data[:, 1:4]
    return data[:, 0].copy(), T


def write_tum_trajectory(path: str | Path, timestamps: np.ndarray, T: np.ndarray) -> None:
    """Write poses as a TUM trajectory file (``ts tx ty tz qx qy qz qw``)."""
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T = _check_poses(T, "T")
    if len(ts) != len(T):
        raise TrajectoryError(f"timestamps ({len(ts)}) and poses ({len(T)}) differ in length")
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
    with Path(path).open("w", encoding="utf-8") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for k in range(len(ts)):
            t = T[k, :3, 3]
            q = quat[k]
            fh.write(
                f"{ts[k]:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )


# ---------------------------------------------------------------------------
# Association and alignment
# ---------------------------------------------------------------------------


def _check_poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise TrajectoryError(f"{name} must have shape (N,4,4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise TrajectoryError(f"{name} contains non-finite values")
    return T


def _check_ts(ts: np.ndarray, name: str) -> np.ndarray:
    ts = np.asarray(ts, dtype=np.float64)
    if ts.ndim != 1:
        raise TrajectoryError(f"{name} must be 1-D, got shape {ts.shape}")
    if not np.all(np.isfinite(ts)):
        raise TrajectoryError(f"{name} contains non-finite timestamps")
    return ts


def associate(ts_est: np.ndarray, ts_gt: np.ndarray, max_dt_s: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Match estimated to ground-truth timestamps, nearest first, one-to-one.

    Candidate pairs are each estimate's nearest ground-truth stamp (either neighbour in
    sorted order) within ``max_dt_s``; they are accepted in order of increasing time
    difference so that no index is used twice (as TUM's ``associate.py`` does).
    Returns index arrays ``(idx_est, idx_gt)`` sorted by ``idx_est``.
    """
    ts_est = _check_ts(ts_est, "ts_est")
    ts_gt = _check_ts(ts_gt, "ts_gt")
    if max_dt_s < 0:
        raise TrajectoryError(f"max_dt_s must be >= 0, got {max_dt_s}")
    empty = np.zeros(0, dtype=np.int64)
    if len(ts_est) == 0 or len(ts_gt) == 0:
        return empty, empty.copy()

    gt_order = np.argsort(ts_gt, kind="stable")
    gt_sorted = ts_gt[gt_order]
    pos = np.searchsorted(gt_sorted, ts_est)
    # Both neighbours of each estimate are candidates, so a stamp taken by a closer
    # estimate can still leave the other neighbour available.
    cand_est = np.concatenate([np.arange(len(ts_est)), np.arange(len(ts_est))])
    cand_pos = np.concatenate([pos - 1, pos])
    valid = (cand_pos >= 0) & (cand_pos < len(gt_sorted))
    cand_est, cand_pos = cand_est[valid], cand_pos[valid]
    dt = np.abs(ts_est[cand_est] - gt_sorted[cand_pos])
    keep = dt <= max_dt_s
    cand_est, cand_pos, dt = cand_est[keep], cand_pos[keep], dt[keep]
    order = np.lexsort((cand_pos, cand_est, dt))

    used_est = np.zeros(len(ts_est), dtype=bool)
    used_gt = np.zeros(len(gt_sorted), dtype=bool)
    out_est: list[int] = []
    out_gt: list[int] = []
    for k in order:
        e, g = cand_est[k], cand_pos[k]
        if used_est[e] or used_gt[g]:
            continue
        used_est[e] = True
        used_gt[g] = True
        out_est.append(int(e))
        out_gt.append(int(gt_order[g]))
    if not out_est:
        return empty, empty.copy()
    idx_est = np.asarray(out_est, dtype=np.int64)
    idx_gt = np.asarray(out_gt, dtype=np.int64)
    srt = np.argsort(idx_est, kind="stable")
    return idx_est[srt], idx_gt[srt]


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` minimising ``sum ||dst_i - (s R src_i + t)||^2`` (Umeyama 1991).

    ``R`` is always a proper rotation (det +1): when the SVD would give a reflection the
    smallest singular direction is flipped, which is the correct constrained optimum.
    ``s`` is 1.0 unless ``with_scale``. Raises :class:`TrajectoryError` for fewer than
    3 points or a degenerate (coincident or collinear) source or destination set, where
    the rotation is not determined.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise TrajectoryError(f"src and dst must both be (N,3), got {src.shape} and {dst.shape}")
    n = len(src)
    if n < 3:
        raise TrajectoryError(f"umeyama needs at least 3 point pairs, got {n}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise TrajectoryError("umeyama input contains non-finite values")

    mu_src = src.mean(axis=0)
    mu_dst = dst.mean(axis=0)
    xs = src - mu_src
    xd = dst - mu_dst
    var_src = float(np.mean(np.sum(xs * xs, axis=1)))
    extent = max(float(np.max(np.abs(src))), float(np.max(np.abs(dst))), 1.0)
    if var_src <= (1e-12 * extent) ** 2:
        raise TrajectoryError("umeyama: source points coincide (zero spread); alignment undetermined")

    sigma = xd.T @ xs / n  # cross-covariance, dst x src
    U, d, Vt = np.linalg.svd(sigma)
    # Rank < 2 (collinear / coincident sets) leaves a rotation about the line free.
    if d[1] <= 1e-10 * max(d[0], 1e-300):
        raise TrajectoryError("umeyama: points are collinear or coincident (cross-covariance rank < 2)")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_src) if with_scale else 1.0
    if with_scale and s <= 0:
        raise TrajectoryError("umeyama: non-positive scale; point sets are degenerate")
    t = mu_dst - s * R @ mu_src
    return R, t, s


# ---------------------------------------------------------------------------
# ATE / RPE
# ---------------------------------------------------------------------------


def _float_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error over matched poses, after alignment (metres).

    ``T_gt_est`` maps estimated-world points into the ground-truth world; with
    ``with_scale`` its upper-left block is ``s R`` (a similarity, not a rigid transform).
    """

    ate_rmse_m: float
    ate_mean_m: float
    ate_median_m: float
    ate_max_m: float
    matched: int
    T_gt_est: np.ndarray = field(repr=False)
    scale: float = 1.0
    aligned: bool = True

    def as_dict(self) -> dict[str, float | int | bool | None]:
        """JSON-safe scalars (the alignment matrix is left out)."""
        return {
            "ate_rmse_m": _float_or_none(self.ate_rmse_m),
            "ate_mean_m": _float_or_none(self.ate_mean_m),
            "ate_median_m": _float_or_none(self.ate_median_m),
            "ate_max_m": _float_or_none(self.ate_max_m),
            "ate_matched": int(self.matched),
            "ate_scale": _float_or_none(self.scale),
            "ate_aligned": bool(self.aligned),
        }


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over pose pairs ``delta_frames`` apart in the matched sequence."""

    rpe_trans_rmse_m: float
    rpe_rot_rmse_deg: float
    pairs: int
    delta_frames: int = 1

    def as_dict(self) -> dict[str, float | int | None]:
        """JSON-safe scalars."""
        return {
            "rpe_trans_rmse_m": _float_or_none(self.rpe_trans_rmse_m),
            "rpe_rot_rmse_deg": _float_or_none(self.rpe_rot_rmse_deg),
            "rpe_pairs": int(self.pairs),
            "rpe_delta_frames": int(self.delta_frames),
        }


def _matched(
    ts_est: np.ndarray, T_est: np.ndarray, ts_gt: np.ndarray, T_gt: np.ndarray, max_dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    ts_est = _check_ts(ts_est, "ts_est")
    ts_gt = _check_ts(ts_gt, "ts_gt")
    T_est = _check_poses(T_est, "T_est")
    T_gt = _check_poses(T_gt, "T_gt")
    if len(ts_est) != len(T_est):
        raise TrajectoryError(f"ts_est ({len(ts_est)}) and T_est ({len(T_est)}) differ in length")
    if len(ts_gt) != len(T_gt):
        raise TrajectoryError(f"ts_gt ({len(ts_gt)}) and T_gt ({len(T_gt)}) differ in length")
    idx_est, idx_gt = associate(ts_est, ts_gt, max_dt_s)
    return T_est[idx_est], T_gt[idx_gt]


def ate(
    ts_est: np.ndarray,
    T_est: np.ndarray,
    ts_gt: np.ndarray,
    T_gt: np.ndarray,
    max_dt_s: float = 0.02,
    with_scale: bool = False,
    align: bool = True,
) -> AteResult:
    """Absolute trajectory error of camera positions after Umeyama alignment.

    ``align=False`` measures in the given frames (both trajectories already share the
    ground-truth world), which is what a tracker seeded with the GT first pose reports.
    Raises :class:`TrajectoryError` if fewer than 3 poses match (1 when not aligning).
    """
    P_est, P_gt = _matched(ts_est, T_est, ts_gt, T_gt, max_dt_s)
    n = len(P_est)
    need = 3 if align else 1
    if n < need:
        raise TrajectoryError(f"ATE needs at least {need} matched poses within {max_dt_s} s, got {n}")
    p_est = P_est[:, :3, 3]
    p_gt = P_gt[:, :3, 3]
    T_gt_est = np.eye(4)
    s = 1.0
    if align:
        R, t, s = umeyama(p_est, p_gt, with_scale=with_scale)
        T_gt_est[:3, :3] = s * R
        T_gt_est[:3, 3] = t
    p_aligned = p_est @ T_gt_est[:3, :3].T + T_gt_est[:3, 3]
    err = np.linalg.norm(p_gt - p_aligned, axis=1)
    return AteResult(
        ate_rmse_m=float(np.sqrt(np.mean(err**2))),
        ate_mean_m=float(np.mean(err)),
        ate_median_m=float(np.median(err)),
        ate_max_m=float(np.max(err)),
        matched=int(n),
        T_gt_est=T_gt_est,
        scale=float(s),
        aligned=bool(align),
    )


# A trajectory pins the rotation of a position-only fit when it spreads this far (standard
# deviation along its main axis, metres) and its second axis this fraction of the first.
SURFACE_ALIGN_MIN_SPREAD_M = 0.1
SURFACE_ALIGN_MIN_RATIO = 0.1


def pose_alignment(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """The rigid ``T_gt_est`` fitted to matched poses, orientations included: the rotation is
    the chordal mean of ``R_gt_i R_est_iᵀ``, the translation the mean of ``t_gt_i − R t_est_i``.
    Determined by a single pose, where positions alone leave the rotation free."""
    T_est = _check_poses(T_est, "T_est")
    T_gt = _check_poses(T_gt, "T_gt")
    if len(T_est) != len(T_gt) or len(T_est) == 0:
        raise TrajectoryError(f"pose_alignment needs matched poses, got {len(T_est)} and {len(T_gt)}")
    M = np.einsum("nij,nkj->ik", T_gt[:, :3, :3], T_est[:, :3, :3])  # Σ R_gt R_estᵀ
    U, _, Vt = np.linalg.svd(M)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ S @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.mean(T_gt[:, :3, 3] - T_est[:, :3, 3] @ R.T, axis=0)
    return T


def surface_alignment(
    ts_est: np.ndarray, T_est: np.ndarray, ts_gt: np.ndarray, T_gt: np.ndarray, max_dt_s: float = 0.02
) -> tuple[np.ndarray, str]:
    """How to bring a reconstruction into the ground truth's frame: ``(T_gt_est, method)``.

    ``"positions"``: the ATE's Umeyama fit, where the camera path spreads enough to pin its
    rotation; ``"poses"`` (:func:`pose_alignment`) on a short or nearly straight path, where it
    does not (a correct 30-frame mesh scored F 0.00 turned 118° by the position fit, 0.99
    aligned by its poses), and with fewer than 3 matched frames.
    """
    P_est, P_gt = _matched(ts_est, T_est, ts_gt, T_gt, max_dt_s)
    if len(P_est) == 0:
        raise TrajectoryError(f"no estimated pose matches the ground truth within {max_dt_s} s")
    p = P_est[:, :3, 3]
    if len(p) >= 3:
        sd = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / math.sqrt(len(p))
        if sd[0] >= SURFACE_ALIGN_MIN_SPREAD_M and sd[1] >= SURFACE_ALIGN_MIN_RATIO * sd[0]:
            return ate(ts_est, T_est, ts_gt, T_gt, max_dt_s).T_gt_est, "positions"
    return pose_alignment(P_est, P_gt), "poses"


def _rigid_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a stack of rigid transforms (N,4,4)."""
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    out = np.tile(np.eye(4), (len(T), 1, 1))
    Rt = np.transpose(R, (0, 2, 1))
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, t)
    return out


def rpe(
    ts_est: np.ndarray,
    T_est: np.ndarray,
    ts_gt: np.ndarray,
    T_gt: np.ndarray,
    delta_frames: int = 1,
    max_dt_s: float = 0.02,
) -> RpeResult:
    """Relative pose error (TUM definition) over matched pose pairs ``delta_frames`` apart.

    For matched poses ``i`` and ``j = i + delta_frames`` (indices into the associated
    sequence), ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with ``Q`` ground truth and ``P``
    estimated; the translational error is ``||trans(E)||`` and the rotational error
    the angle of ``rot(E)``. Independent of either world frame, so no alignment.
    """
    if int(delta_frames) != delta_frames or delta_frames < 1:
        raise TrajectoryError(f"delta_frames must be a positive integer, got {delta_frames}")
    delta_frames = int(delta_frames)
    P, Q = _matched(ts_est, T_est, ts_gt, T_gt, max_dt_s)
    n_pairs = len(P) - delta_frames
    if n_pairs < 1:
        raise TrajectoryError(f"RPE needs more than {delta_frames} matched poses, got {len(P)}")
    rel_est = _rigid_inv(P[:-delta_frames]) @ P[delta_frames:]
    rel_gt = _rigid_inv(Q[:-delta_frames]) @ Q[delta_frames:]
    E = _rigid_inv(rel_gt) @ rel_est
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    # Rotation-vector magnitude rather than arccos(trace): arccos loses precision near 0.
    rot_deg = np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude())
    return RpeResult(
        rpe_trans_rmse_m=float(np.sqrt(np.mean(trans**2))),
        rpe_rot_rmse_deg=float(np.sqrt(np.mean(rot_deg**2))),
        pairs=int(n_pairs),
        delta_frames=delta_frames,
    )
