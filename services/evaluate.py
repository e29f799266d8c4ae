"""Scores a run directory (``trajectory.txt`` + ``mesh.ply``) against a dataset's ground truth.

The reference surface is the dataset's ``gt_mesh.ply`` when it has one (synthetic scenes), or
else the surface seen by the ground-truth depth and poses (pseudo ground truth, for real data);
the result says which. The reconstruction is brought into the ground-truth frame with the ATE
alignment (the cloud's world frame is its anchor edge's first camera, not the dataset's).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from evaluation import ate, mesh_metrics, read_tum_trajectory, rpe, surface_from_depth
from evaluation.mesh import ply_header_vertex_count
from evaluation.trajectory import surface_alignment


def pseudo_gt_surface(dataset: Path, frame_stride: int = 10, voxel_size_m: float = 0.01) -> np.ndarray:
    """Points of the surface seen by the ground-truth depth and poses of a TUM-layout folder."""
    from edge_node.sources.tum import TumFolderSource

    src = TumFolderSource(dataset, stride=frame_stride)
    K = src.intrinsics.matrix()

    def frames():
        for f in src:
            if f.T_world_cam_gt is not None:
                yield f.depth_m, K, f.T_world_cam_gt

    return surface_from_depth(frames(), voxel_size_m=voxel_size_m, stride_px=2)


def _read_mesh(path: Path) -> o3d.geometry.TriangleMesh:
    """Open3D returns an empty mesh for a file it cannot parse; an unreadable mesh is an error,
    not a reconstruction that scores zero."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if not head.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    declared = ply_header_vertex_count(head)
    if declared == 0:
        return o3d.geometry.TriangleMesh()  # (Open3D's reader warns on the console about it)
    mesh = o3d.io.read_triangle_mesh(str(path))
    if declared and not mesh.has_vertices():
        raise ValueError(f"{path}: unreadable PLY (the header declares {declared} vertices)")
    return mesh


SCALE_WARN = 0.2  # a similarity fit of the path this far from 1 is named (accuracy.scale_warning)


def evaluate(
    dataset: Path,
    run_dir: Path,
    *,
    threshold_m: float = 0.05,
    n_samples: int = 200_000,
) -> dict[str, Any]:
    """The ``accuracy`` section of a report. Raises FileNotFoundError when inputs are missing."""
    dataset, run_dir = Path(dataset), Path(run_dir)
    gt_path = dataset / "groundtruth.txt"
    traj_path = run_dir / "trajectory.txt"
    mesh_path = run_dir / "mesh.ply"
    for p in (gt_path, traj_path, mesh_path):
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist")
    ts_gt, T_gt = read_tum_trajectory(gt_path)
    ts_est, T_est = read_tum_trajectory(traj_path)
    out: dict[str, Any] = {"trajectory_frames": len(ts_est), "groundtruth_frames": len(ts_gt)}
    if len(ts_est) >= 3:
        a = ate(ts_est, T_est, ts_gt, T_gt)
        r = rpe(ts_est, T_est, ts_gt, T_gt)
        out |= a.as_dict() | r.as_dict()
    # The mesh is scored in the ground truth's frame (by the poses where the path is too short
    # to pin the rotation of the ATE's position fit).
    T_gt_est, out["surface_alignment"] = surface_alignment(ts_est, T_est, ts_gt, T_gt)
    if out["surface_alignment"] == "positions":
        # A path the right shape but the wrong size: depth in other units than the dataset's
        # depth_scale says (mm read as 1/5000 m tracks a path 0.28x the ground truth's, and
        # nothing else shows it: every depth is still in range).
        scale = ate(ts_est, T_est, ts_gt, T_gt, with_scale=True).scale
        out["trajectory_scale"] = scale
        if abs(scale - 1.0) > SCALE_WARN:
            out["scale_warning"] = (
                f"the tracked path is {1 / scale:.2f}x the ground truth's size: is the dataset's "
                "depth_scale (raw depth units per metre) right?"
            )
    mesh = _read_mesh(mesh_path)
    gt_mesh = dataset / "gt_mesh.ply"
    if gt_mesh.exists():
        ref: Any = _read_mesh(gt_mesh)
        kind = "gt_mesh"
    else:
        ref = pseudo_gt_surface(dataset)
        kind = "pseudo_gt_depth"
    m = mesh_metrics(
        mesh, ref, threshold_m=threshold_m, n_samples=n_samples, T_ref_rec=T_gt_est, reference_kind=kind
    )
    out |= m.as_dict()
    return out
