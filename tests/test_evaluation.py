"""Tests of the evaluation package on hand-made cases whose answers are known exactly."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from evaluation import (
    MeshError,
    PseudoGtError,
    TrajectoryError,
    associate,
    ate,
    backproject_depth,
    mesh_metrics,
    read_tum_trajectory,
    rpe,
    sample_surface,
    surface_from_depth,
    umeyama,
    write_tum_trajectory,
)
from tests.datadir import shared_data_dir

REDKITCHEN = shared_data_dir() / "7scenes-redkitchen"


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _helix_trajectory(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A camera moving on a helix while turning: non-degenerate for alignment."""
    ts = np.arange(n) / 30.0
    T = np.tile(np.eye(4), (n, 1, 1))
    ang = np.linspace(0, 2 * np.pi, n)
    T[:, :3, 3] = np.stack([np.cos(ang), np.sin(ang), 0.3 * ang], axis=1)
    T[:, :3, :3] = Rotation.from_euler(
        "zyx", np.stack([ang, 0.2 * np.sin(ang), 0.1 * ang], axis=1)
    ).as_matrix()
    return ts, T


def _transform_world(T: np.ndarray, T_new_old: np.ndarray) -> np.ndarray:
    return T_new_old[None] @ T


# ---------------------------------------------------------------------------
# TUM I/O and association
# ---------------------------------------------------------------------------


def test_tum_roundtrip_with_comments(tmp_path: Path) -> None:
    ts, T = _helix_trajectory(10)
    path = tmp_path / "traj.txt"
    write_tum_trajectory(path, ts, T)
    text = "# leading comment\n\n" + path.read_text() + "# trailing\n"
    path.write_text(text)
    ts2, T2 = read_tum_trajectory(path)
    np.testing.assert_allclose(ts2, ts, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-7)


def test_tum_reader_rejects_short_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.txt"
    path.write_text("0.0 1 2 3 0 0 0\n")
    with pytest.raises(TrajectoryError, match="expected 8 values"):
        read_tum_trajectory(path)


def test_associate_one_to_one_nearest_first() -> None:
    # Both estimates want gt[0]; the closer one (est 1) wins, est 0 has nothing else near.
    idx_est, idx_gt = associate(np.array([0.0, 0.011]), np.array([0.01, 0.5]), max_dt_s=0.02)
    assert idx_est.tolist() == [1]
    assert idx_gt.tolist() == [0]
    # Unsorted ground truth, every estimate has its own neighbour.
    idx_est, idx_gt = associate(np.array([0.0, 0.1, 0.2]), np.array([0.205, 0.003, 0.099]), max_dt_s=0.01)
    assert idx_est.tolist() == [0, 1, 2]
    assert idx_gt.tolist() == [1, 2, 0]
    # Losing the nearest stamp falls back to the other neighbour when it is close enough.
    idx_est, idx_gt = associate(np.array([0.0, 0.011]), np.array([-0.005, 0.01]), max_dt_s=0.02)
    assert idx_est.tolist() == [0, 1]
    assert idx_gt.tolist() == [0, 1]


# ---------------------------------------------------------------------------
# Umeyama
# ---------------------------------------------------------------------------


def test_umeyama_recovers_rigid_and_similarity() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 3))
    R0 = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    t0 = np.array([1.5, -2.0, 0.25])
    R, t, s = umeyama(src, src @ R0.T + t0)
    np.testing.assert_allclose(R, R0, atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    assert s == 1.0
    s0 = 2.5
    R, t, s = umeyama(src, s0 * src @ R0.T + t0, with_scale=True)
    np.testing.assert_allclose(R, R0, atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    assert s == pytest.approx(s0, abs=1e-12)


def test_umeyama_mirrored_cloud_gives_best_proper_rotation() -> None:
    # Box corners with half-extents 3 > 2 > 1, mirrored in z: the unconstrained optimum is
    # the mirror (det -1). The best proper rotation keeps the two large axes and gives up
    # the smallest one, i.e. R = I, with residual 2 * z on every point.
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    src = signs * np.array([3.0, 2.0, 1.0])
    dst = src * np.array([1.0, 1.0, -1.0])
    U, _, Vt = np.linalg.svd(dst.T @ src)
    assert np.linalg.det(U @ Vt) < 0  # the naive Kabsch answer would be a reflection
    R, t, _ = umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t, 0.0, atol=1e-12)


def test_umeyama_planar_points_with_reflection_ambiguity() -> None:
    # Points in z = 0: the mirror in z changes nothing, so the SVD's third axis has an
    # arbitrary sign and the determinant check must still give the true rotation.
    rng = np.random.default_rng(2)
    src = np.zeros((30, 3))
    src[:, :2] = rng.uniform(-1, 1, size=(30, 2))
    R0 = Rotation.from_rotvec([0.5, 0.4, -0.7]).as_matrix()
    t0 = np.array([0.1, 0.2, 0.3])
    dst = (src * np.array([1.0, 1.0, -1.0])) @ R0.T + t0
    R, t, _ = umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R, R0, atol=1e-10)
    np.testing.assert_allclose(t, t0, atol=1e-10)


def test_umeyama_rejects_degenerate_input() -> None:
    with pytest.raises(TrajectoryError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(TrajectoryError, match="collinear"):
        umeyama(line, line + 1.0)
    with pytest.raises(TrajectoryError, match="coincide"):
        umeyama(np.ones((4, 3)), np.ones((4, 3)))
    with pytest.raises(TrajectoryError, match=r"\(N,3\)"):
        umeyama(np.zeros((4, 2)), np.zeros((4, 2)))


# ---------------------------------------------------------------------------
# ATE
# ---------------------------------------------------------------------------


def test_ate_trajectory_against_itself_is_zero() -> None:
    ts, T = _helix_trajectory()
    res = ate(ts, T, ts, T)
    assert res.ate_rmse_m < 1e-12
    assert res.ate_max_m < 1e-12
    assert res.matched == len(ts)
    np.testing.assert_allclose(res.T_gt_est, np.eye(4), atol=1e-12)
    d = res.as_dict()
    json.dumps(d, allow_nan=False)
    assert d["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)


def test_ate_constant_offset_and_rigid_world_change() -> None:
    ts, T = _helix_trajectory()
    offset = np.array([0.01, -0.02, 0.03])
    T_est = T.copy()
    T_est[:, :3, 3] += offset
    assert ate(ts, T_est, ts, T).ate_rmse_m < 1e-12
    unaligned = ate(ts, T_est, ts, T, align=False)
    assert unaligned.ate_rmse_m == pytest.approx(np.linalg.norm(offset), abs=1e-12)
    assert unaligned.ate_max_m == pytest.approx(np.linalg.norm(offset), abs=1e-12)

    # The estimate lives in another world frame; the alignment must recover it.
    T_est_gt = _pose(Rotation.from_rotvec([0.2, -0.5, 1.1]).as_matrix(), np.array([3.0, -1.0, 2.0]))
    res = ate(ts, _transform_world(T, T_est_gt), ts, T)
    assert res.ate_rmse_m < 1e-10
    np.testing.assert_allclose(res.T_gt_est, np.linalg.inv(T_est_gt), atol=1e-10)


def test_ate_known_noise_pattern_after_alignment() -> None:
    # GT at the corners of a 6x4x2 m box. The noise on corner (sx, sy, sz) is
    # eps * sx*sy*sz * u: it sums to zero and is uncorrelated with every coordinate
    # (sum sx * sx*sy*sz = sum sy*sz = 0), so the optimal alignment is exactly the
    # rigid motion that was applied and the residual of every pose is eps * |u|.
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    p_gt = signs * np.array([3.0, 2.0, 1.0]) + np.array([0.5, 0.5, 1.5])
    eps = 0.004
    u = np.array([1.0, 2.0, 2.0])  # |u| = 3
    noise = eps * np.prod(signs, axis=1)[:, None] * u
    T_gt = np.tile(np.eye(4), (8, 1, 1))
    T_gt[:, :3, 3] = p_gt
    T_noisy = T_gt.copy()
    T_noisy[:, :3, 3] += noise
    T_est_gt = _pose(Rotation.from_rotvec([0.0, 0.3, -0.4]).as_matrix(), np.array([0.2, 0.1, -0.3]))
    T_est = _transform_world(T_noisy, T_est_gt)
    ts = np.arange(8) / 30.0
    res = ate(ts, T_est, ts, T_gt)
    expected = eps * 3.0
    assert res.ate_rmse_m == pytest.approx(expected, abs=1e-12)
    assert res.ate_mean_m == pytest.approx(expected, abs=1e-12)
    assert res.ate_max_m == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(res.T_gt_est, np.linalg.inv(T_est_gt), atol=1e-12)


def test_ate_with_scale() -> None:
    ts, T = _helix_trajectory()
    s0 = 0.4  # e.g. a monocular estimate at the wrong scale
    T_est = T.copy()
    T_est[:, :3, 3] = T[:, :3, 3] * s0 + np.array([1.0, 2.0, 3.0])
    res = ate(ts, T_est, ts, T, with_scale=True)
    assert res.ate_rmse_m < 1e-10
    assert res.scale == pytest.approx(1.0 / s0, rel=1e-10)
    assert ate(ts, T_est, ts, T).ate_rmse_m > 0.1


def test_ate_matches_timestamps_and_rejects_too_few() -> None:
    ts, T = _helix_trajectory()
    # The estimate runs at half rate with 5 ms jitter: only matched poses count.
    res = ate(ts[::2] + 0.005, T[::2], ts, T, max_dt_s=0.01)
    assert res.matched == len(ts[::2])
    assert res.ate_rmse_m < 1e-12
    with pytest.raises(TrajectoryError, match="at least 3 matched"):
        ate(ts + 100.0, T, ts, T)
    with pytest.raises(TrajectoryError, match="differ in length"):
        ate(ts[:-1], T, ts, T)


# ---------------------------------------------------------------------------
# RPE
# ---------------------------------------------------------------------------


def test_rpe_translational_drift() -> None:
    n = 20
    ts = np.arange(n) / 30.0
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    T_gt[:, 0, 3] = 0.10 * np.arange(n)
    T_est = T_gt.copy()
    T_est[:, 0, 3] = 0.11 * np.arange(n)  # 1 cm too far per frame
    res = rpe(ts, T_est, ts, T_gt)
    assert res.rpe_trans_rmse_m == pytest.approx(0.01, abs=1e-12)
    assert res.rpe_rot_rmse_deg == pytest.approx(0.0, abs=1e-9)
    assert res.pairs == n - 1
    res2 = rpe(ts, T_est, ts, T_gt, delta_frames=2)
    assert res2.rpe_trans_rmse_m == pytest.approx(0.02, abs=1e-12)
    assert res2.pairs == n - 2
    json.dumps(res.as_dict(), allow_nan=False)


def test_rpe_rotational_drift_and_world_invariance() -> None:
    n = 15
    ts = np.arange(n) / 30.0
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    T_est = T_gt.copy()
    T_est[:, :3, :3] = Rotation.from_euler(
        "z", np.arange(n, dtype=float)[:, None], degrees=True
    ).as_matrix()  # 1 deg/frame
    res = rpe(ts, T_est, ts, T_gt)
    assert res.rpe_rot_rmse_deg == pytest.approx(1.0, abs=1e-9)
    assert res.rpe_trans_rmse_m == pytest.approx(0.0, abs=1e-12)
    assert rpe(ts, T_est, ts, T_gt, delta_frames=3).rpe_rot_rmse_deg == pytest.approx(3.0, abs=1e-9)

    ts_h, T_h = _helix_trajectory()
    T_other = _pose(Rotation.from_rotvec([1.0, 0.0, 0.5]).as_matrix(), np.array([5.0, 0.0, -1.0]))
    res_h = rpe(ts_h, _transform_world(T_h, T_other), ts_h, T_h)
    assert res_h.rpe_trans_rmse_m < 1e-12
    assert res_h.rpe_rot_rmse_deg < 1e-6
    with pytest.raises(TrajectoryError, match="delta_frames"):
        rpe(ts, T_est, ts, T_gt, delta_frames=0)


# ---------------------------------------------------------------------------
# Mesh metrics
# ---------------------------------------------------------------------------


def test_sample_surface_is_area_weighted_and_seeded() -> None:
    # Two triangles in z = 0 with areas 0.5 and 1.5.
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(
            np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [2, 3, 0], [3, 0, 0]], float)
        ),
        o3d.utility.Vector3iVector(np.array([[0, 1, 2], [3, 4, 5]])),
    )
    pts = sample_surface(mesh, 40_000, seed=3)
    assert pts.shape == (40_000, 3)
    assert np.all(pts[:, 2] == 0.0)
    in_first = (pts[:, 0] + pts[:, 1] <= 1.0 + 1e-12) & (pts[:, 0] <= 1.0)
    assert in_first.mean() == pytest.approx(0.25, abs=0.01)
    # Uniform in the first triangle: its centroid is (1/3, 1/3).
    np.testing.assert_allclose(pts[in_first, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)
    np.testing.assert_array_equal(pts, sample_surface(mesh, 40_000, seed=3))
    assert not np.array_equal(pts, sample_surface(mesh, 40_000, seed=4))
    arr = np.random.default_rng(0).normal(size=(7, 3))
    np.testing.assert_array_equal(sample_surface(arr, 100, 0), arr)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(arr))
    np.testing.assert_array_equal(sample_surface(pcd, 100, 0), arr)
    with pytest.raises(MeshError, match="cannot sample"):
        sample_surface("not a mesh", 10, 0)


def test_mesh_against_itself() -> None:
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=30)
    pts = sample_surface(sphere, 50_000, seed=0)
    m = mesh_metrics(pts, pts, threshold_m=0.01)
    assert m.chamfer_m == 0.0
    assert m.rmse_m == 0.0
    assert m.fscore == 1.0
    assert m.iou == 1.0
    # Two independent samplings of one mesh: only the sampling floor remains.
    m2 = mesh_metrics(sphere, sphere, threshold_m=0.02, n_samples=50_000)
    assert m2.chamfer_m < 0.005
    assert m2.fscore == 1.0
    assert m2.iou > 0.9  # surface voxels barely touched are hit or missed by chance


def test_sphere_offset_radius() -> None:
    r = 1.0
    ref = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=60)
    tau = 0.05
    for delta in (0.02, 0.1):
        rec = o3d.geometry.TriangleMesh.create_sphere(radius=r + delta, resolution=60)
        m = mesh_metrics(rec, ref, threshold_m=tau, n_samples=100_000, iou_voxel_m=0.05)
        # Distances are to the other sample set, so they exceed delta by ~E[rho^2]/(2 delta).
        assert m.accuracy_m == pytest.approx(delta, abs=0.003)
        assert m.completeness_m == pytest.approx(delta, abs=0.003)
        assert m.rmse_m >= m.accuracy_m
        assert m.rmse_m == pytest.approx(delta, abs=0.004)
        if delta < tau:
            assert m.fscore == 1.0
        else:
            assert m.fscore < 0.01
    # Moving the reconstruction away and handing the inverse motion back changes nothing.
    rec = o3d.geometry.TriangleMesh.create_sphere(radius=r + 0.02, resolution=60)
    base = mesh_metrics(rec, ref, n_samples=20_000)
    T_rec_ref = _pose(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), np.array([1.0, 2.0, 3.0]))
    rec.transform(T_rec_ref)
    moved = mesh_metrics(rec, ref, n_samples=20_000, T_ref_rec=np.linalg.inv(T_rec_ref))
    assert moved.accuracy_m == pytest.approx(base.accuracy_m, abs=1e-9)
    assert moved.fscore == base.fscore


def test_rmse_precision_and_iou_by_hand() -> None:
    # Reference: a 1 cm grid in z = 0. Reconstruction: three points straight above grid
    # nodes, so each distance is exactly its height.
    g = np.arange(0.0, 0.2, 0.01)
    xx, yy = np.meshgrid(g, g)
    ref = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    heights = np.array([0.003, 0.004, 0.012])
    rec = np.array([[0.05, 0.05, 0.0], [0.10, 0.10, 0.0], [0.15, 0.05, 0.0]])
    rec[:, 2] = heights
    m = mesh_metrics(rec, ref, threshold_m=0.01, reference_kind="pseudo_gt_depth")
    assert m.accuracy_m == pytest.approx(heights.mean(), abs=1e-12)
    assert m.rmse_m == pytest.approx(math.sqrt(np.mean(heights**2)), abs=1e-12)
    assert m.precision == pytest.approx(2 / 3)
    assert m.reference_kind == "pseudo_gt_depth"
    # IoU: rec occupies voxels {A, B}, ref occupies {B, C} -> 1/3.
    a = np.array([[0.01, 0.01, 0.01], [0.11, 0.01, 0.01]])
    b = np.array([[0.12, 0.02, 0.02], [0.21, 0.01, 0.01]])
    assert mesh_metrics(a, b, iou_voxel_m=0.1).iou == pytest.approx(1 / 3)


def test_empty_reconstruction() -> None:
    ref = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=10)
    m = mesh_metrics(o3d.geometry.TriangleMesh(), ref, n_samples=1000)
    assert m.fscore == 0.0
    assert m.iou == 0.0
    assert math.isinf(m.accuracy_m)
    d = m.as_dict()
    assert d["accuracy_m"] is None and d["chamfer_m"] is None and d["rmse_m"] is None
    assert d["fscore"] == 0.0
    json.dumps(d, allow_nan=False)
    with pytest.raises(MeshError, match="reference_kind"):
        mesh_metrics(ref, ref, reference_kind="mesh")


# ---------------------------------------------------------------------------
# Pseudo ground truth
# ---------------------------------------------------------------------------


def _plane_depth(K: np.ndarray, w: int, h: int, n_c: np.ndarray, d_c: float) -> np.ndarray:
    """Depth image of the plane n_c . X = d_c seen by a pinhole camera K."""
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return (d_c / (rays @ n_c)).astype(np.float32)


def test_backproject_depth_by_hand() -> None:
    K = np.eye(3)  # fx = fy = 1, cx = cy = 0: pixel (u, v) at depth z -> (u z, v z, z)
    depth = np.array([[1.0, 0.0, 2.0], [np.nan, 3.0, 9.0]], dtype=np.float32)
    T = _pose(np.eye(3), np.array([10.0, 0.0, 0.0]))
    pts = backproject_depth(depth, K, T, stride_px=1, max_depth_m=4.0)
    expected = np.array([[0, 0, 1.0], [4.0, 0, 2.0], [3.0, 3.0, 3.0]]) + np.array([10.0, 0, 0])
    np.testing.assert_allclose(pts, expected)
    pts2 = backproject_depth(depth, K, T, stride_px=2, max_depth_m=4.0)
    np.testing.assert_allclose(pts2, expected[:2])
    with pytest.raises(PseudoGtError, match="K must be"):
        backproject_depth(depth, np.zeros((3, 3)), T)
    with pytest.raises(PseudoGtError, match="2-D"):
        backproject_depth(depth[None], K, T)


def test_surface_from_depth_plane() -> None:
    w, h = 160, 120
    K = np.array([[120.0, 0, 80.0], [0, 120.0, 60.0], [0, 0, 1]])
    n_c = np.array([0.2, -0.1, 1.0])
    n_c /= np.linalg.norm(n_c)
    d_c = 1.5
    depth = _plane_depth(K, w, h, n_c, d_c)
    T_world_cam = _pose(Rotation.from_rotvec([0.3, -0.2, 0.8]).as_matrix(), np.array([1.0, -2.0, 0.5]))
    n_w = T_world_cam[:3, :3] @ n_c
    d_w = d_c + n_w @ T_world_cam[:3, 3]
    voxel = 0.02
    pts = surface_from_depth(iter([(depth, K, T_world_cam)]), voxel_size_m=voxel, stride_px=2)
    assert len(pts) > 100
    # float32 depth of ~1.5 m carries ~1e-7 relative error.
    np.testing.assert_allclose(pts @ n_w - d_w, 0.0, atol=1e-6)
    keys = np.floor(pts / voxel).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(pts)  # one point per voxel
    n_valid = depth[::2, ::2].size
    assert len(pts) < n_valid
    # The same frame twice gives the same centroids.
    twice = surface_from_depth([(depth, K, T_world_cam)] * 2, voxel_size_m=voxel, stride_px=2)
    np.testing.assert_allclose(twice, pts, atol=1e-12)
    # Depth beyond max_depth_m is dropped.
    assert len(surface_from_depth([(depth, K, T_world_cam)], max_depth_m=0.5)) == 0
    with pytest.raises(PseudoGtError, match="voxel_size_m"):
        surface_from_depth([], voxel_size_m=0.0)


# ---------------------------------------------------------------------------
# Real data
# ---------------------------------------------------------------------------


def _require_redkitchen() -> Path:
    gt = REDKITCHEN / "groundtruth.txt"
    if not gt.is_file():
        msg = f"real data missing: {gt} (7-Scenes redkitchen in ../shared/data)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return gt


def test_redkitchen_gt_against_offset_copy() -> None:
    ts, T_gt = read_tum_trajectory(_require_redkitchen())
    assert len(ts) == 1000
    np.testing.assert_allclose(np.linalg.det(T_gt[:, :3, :3]), 1.0, atol=1e-6)
    T_est = T_gt.copy()
    T_est[:, :3, 3] += 0.01  # 1 cm on each axis
    aligned = ate(ts, T_est, ts, T_gt)
    assert aligned.matched == 1000
    assert aligned.ate_rmse_m < 1e-9
    np.testing.assert_allclose(aligned.T_gt_est[:3, 3], -0.01, atol=1e-9)
    unaligned = ate(ts, T_est, ts, T_gt, align=False)
    assert unaligned.ate_rmse_m == pytest.approx(0.01 * math.sqrt(3.0), abs=1e-12)
    assert rpe(ts, T_est, ts, T_gt).rpe_trans_rmse_m < 1e-9


def test_a_short_path_is_aligned_to_the_ground_truth_by_its_poses() -> None:
    """A few centimetres of nearly straight path pin the rotation of a position-only fit hardly
    at all: the mesh of a correct 30-frame run was scored turned 118° (F-score 0.00; aligned by
    its poses 0.99, the edge review). Such a path is aligned by its poses; a path that spreads
    keeps the ATE's fit."""
    from evaluation.trajectory import pose_alignment, surface_alignment

    rng = np.random.default_rng(3)
    T_world = np.eye(4)  # where the estimate's frame sits in the ground truth's
    T_world[:3, :3] = Rotation.from_euler("xyz", [20, -70, 35], degrees=True).as_matrix()
    T_world[:3, 3] = [1.0, -2.0, 0.5]

    def path(n: int, length_m: float, radius_m: float) -> np.ndarray:
        T = np.tile(np.eye(4), (n, 1, 1))
        for i in range(n):
            a = i / n * length_m / max(radius_m, 1e-9)
            T[i, :3, :3] = Rotation.from_euler("y", a).as_matrix()
            T[i, :3, 3] = [radius_m * math.sin(a), 0.01 * rng.standard_normal(), radius_m * (1 - math.cos(a))]
        return T

    ts = np.arange(30) / 30.0
    for n, length_m, radius_m, want in ((30, 0.05, 2.0, "poses"), (30, 6.0, 1.0, "positions")):
        T_gt = path(n, length_m, radius_m)
        T_est = np.linalg.inv(T_world) @ T_gt  # exact, in its own frame
        T_est[:, :3, 3] += 0.002 * rng.standard_normal((n, 3))
        T, method = surface_alignment(ts[:n], T_est, ts[:n], T_gt)
        assert method == want
        err = np.linalg.inv(T_world) @ T
        assert np.linalg.norm(err[:3, 3]) < 0.02 and Rotation.from_matrix(
            err[:3, :3]
        ).magnitude() < math.radians(1)
    T, method = surface_alignment(ts[:1], T_est[:1], ts[:1], T_gt[:1])  # one frame: its pose
    assert method == "poses" and np.allclose(T, T_gt[0] @ np.linalg.inv(T_est[0]))
    np.testing.assert_allclose(
        pose_alignment(T_est[:1], T_gt[:1]), T_gt[0] @ np.linalg.inv(T_est[0]), atol=1e-12
    )


@pytest.mark.parametrize("size", [1.0, 0.28])
def test_a_path_of_the_wrong_size_is_named(tmp_path: Path, size: float) -> None:
    """Depth in millimetres read as 1/5000 m keeps every depth in range: the path (and the
    mesh) come out 0.28x the ground truth's, with no word anywhere (the edge review). The
    evaluation fits a similarity too and names a scale this far from 1."""
    from evaluation.trajectory import write_tum_trajectory
    from services.evaluate import evaluate

    n = 60
    ts = np.arange(n) / 30.0
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = 2 * math.pi * i / n
        T_gt[i, :3, :3] = Rotation.from_euler("y", a).as_matrix()
        T_gt[i, :3, 3] = [1.5 * math.sin(a), 0.1 * math.cos(3 * a), 1.5 * math.cos(a)]
    data, run = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    run.mkdir()
    write_tum_trajectory(data / "groundtruth.txt", ts, T_gt)
    T_est = T_gt.copy()
    T_est[:, :3, 3] *= size
    write_tum_trajectory(run / "trajectory.txt", ts, T_est)
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.5)
    o3d.io.write_triangle_mesh(str(data / "gt_mesh.ply"), sphere)
    o3d.io.write_triangle_mesh(str(run / "mesh.ply"), sphere.scale(size, center=(0, 0, 0)))
    out = evaluate(data, run, n_samples=5000)
    assert out["surface_alignment"] == "positions"
    assert out["trajectory_scale"] == pytest.approx(1 / size, rel=1e-6)
    if size == 1.0:
        assert "scale_warning" not in out
    else:
        assert (
            "0.28x the ground truth's size" in out["scale_warning"] and "depth_scale" in out["scale_warning"]
        )
