"""Tests of edge_node.sources: the synthetic renderer, TUM folders, the registry and slicing."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from edge_node.sources import (
    FrameSource,
    Intrinsics,
    RGBDFrame,
    SourceError,
    SyntheticConfig,
    SyntheticSource,
    TumFolderSource,
    available_sources,
    contiguous_parts,
    kinect_depth_sigma_m,
    open_source,
    read_tum_trajectory,
    register_source,
    trajectory,
    write_tum_folder,
    write_tum_trajectory,
)
from edge_node.sources import base as sources_base
from edge_node.sources.synthetic import _look
from edge_node.sources.tum import TUM_FR1_INTRINSICS

REPO = Path(__file__).resolve().parents[1]
SMALL = {"width": 160, "height": 120}


def _data_dir() -> Path | None:
    candidates = [
        os.environ.get("EDGERECON_DATA_DIR"),
        REPO.parent / "shared" / "data",
        REPO / "shared" / "data",
    ]
    for c in candidates:
        if c and (Path(c) / "7scenes-redkitchen").is_dir():
            return Path(c)
    return None


@pytest.fixture(scope="module")
def data_dir() -> Path:
    found = _data_dir()
    if found is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("shared/data (7scenes-redkitchen) is missing, and CI=true requires it")
        pytest.skip("real RGB-D data not found (looked for ../shared/data and $EDGERECON_DATA_DIR)")
    return found


@pytest.fixture(scope="module")
def small() -> SyntheticSource:
    return SyntheticSource(SyntheticConfig(**SMALL))


def _pose(position: tuple[float, float, float], yaw_deg: float, pitch_deg: float) -> np.ndarray:
    return _look(
        np.array([position], float), np.array([math.radians(yaw_deg)]), np.array([math.radians(pitch_deg)])
    )[0]


def _rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


# ------------------------------------------------------------------------------------ base types


def test_intrinsics_matrix_scaling_and_validation() -> None:
    K = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
    np.testing.assert_array_equal(K.matrix(), [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    half = K.scaled(0.5)
    assert (half.width, half.height, half.fx, half.cx, half.cy) == (320, 240, 262.5, 159.5, 119.5)
    assert half.scaled(2.0) == K
    for bad in (
        {"fx": 0.0},
        {"fy": -1.0},
        {"cx": 640.0},
        {"cy": -0.5},
        {"width": 0},
        {"fx": float("nan")},
    ):
        with pytest.raises(ValueError):
            Intrinsics(**{**K.to_dict(), **bad})
    with pytest.raises(ValueError, match="whole number"):
        Intrinsics(641, 480, 525.0, 525.0, 319.5, 239.5).scaled(0.5)


def test_frame_validates_shapes() -> None:
    K = Intrinsics(4, 3, 2.0, 2.0, 1.5, 1.0)
    RGBDFrame(0, 0.0, np.zeros((3, 4, 3), np.uint8), np.zeros((3, 4), np.float32), K, np.eye(4))
    with pytest.raises(ValueError, match="colour"):
        RGBDFrame(0, 0.0, np.zeros((4, 3, 3), np.uint8), np.zeros((3, 4), np.float32), K)
    with pytest.raises(ValueError, match="depth"):
        RGBDFrame(0, 0.0, np.zeros((3, 4, 3), np.uint8), np.zeros((3, 4), np.float64), K)
    with pytest.raises(ValueError, match="4x4"):
        RGBDFrame(0, 0.0, np.zeros((3, 4, 3), np.uint8), np.zeros((3, 4), np.float32), K, np.eye(3))


def test_contiguous_parts_cover_exactly() -> None:
    parts = contiguous_parts(100, 3)
    assert parts == [(0, 33), (33, 67), (67, 100)]
    assert contiguous_parts(100, 3, overlap_frames=5) == [(0, 38), (33, 72), (67, 100)]
    with pytest.raises(ValueError):
        contiguous_parts(2, 3)


# ------------------------------------------------------------------------------------ synthetic


def test_depth_matches_plane_and_open3d_backprojection(small: SyntheticSource) -> None:
    """A camera yawed 25° towards the +x wall (plane x = 3): z-depth is analytic, and Open3D's own
    back-projection of the depth lands on the plane (catches a half-pixel ray convention error)."""
    T = _pose((0.4, -0.3, 1.4), 25.0, -5.0)
    frame = small.render(T)
    mask = small.object_ids(T) == small.scene.object_id("wall+x")
    assert mask.sum() > 3000
    K = small.intrinsics
    v, u = np.nonzero(mask)
    dirs_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], axis=1)
    dirs_world = dirs_cam @ T[:3, :3].T
    z_plane = (3.0 - T[0, 3]) / dirs_world[:, 0]
    assert np.abs(frame.depth_m[v, u] - z_plane).max() < 1e-3

    depth_wall = np.where(mask, frame.depth_m, 0.0).astype(np.float32)
    pcd = o3d.t.geometry.PointCloud.create_from_depth_image(
        o3d.t.geometry.Image(depth_wall),
        o3d.core.Tensor(K.matrix()),
        o3d.core.Tensor(np.linalg.inv(T)),
        depth_scale=1.0,
        depth_max=10.0,
    )
    x = pcd.point.positions.numpy()[:, 0]
    assert len(x) == mask.sum()
    assert np.abs(x - 3.0).max() < 1e-3


def test_colour_is_textured_everywhere(small: SyntheticSource) -> None:
    for name, T in (
        ("floor", _pose((0.0, 0.0, 1.4), 30.0, -80.0)),
        ("ceiling", _pose((0.0, 0.0, 1.4), 30.0, 80.0)),
        ("wall-y", _pose((0.0, 0.0, 1.4), -90.0, 0.0)),
    ):
        frame = small.render(T)
        mask = small.object_ids(T) == small.scene.object_id(name)
        assert mask.mean() > 0.5, name
        grey = frame.color.astype(np.float64).mean(axis=2)
        assert grey[mask].std() > 12.0, name
        # Local gradients in every 40×40 tile, so photometric odometry has something to hold on to.
        gx = np.abs(np.diff(grey, axis=1))[:-1, :] + np.abs(np.diff(grey, axis=0))[:, :-1]
        tiles = gx[:80, :120].reshape(2, 40, 3, 40).mean(axis=(1, 3))
        assert tiles.min() > 1.0, (name, tiles)
    f0 = small.frame(0)
    assert f0.color.reshape(-1, 3).std(axis=0).min() > 15.0


def test_colour_is_view_independent(small: SyntheticSource) -> None:
    """The same wall point seen from two poses gets the same colour (photometric constancy)."""
    Ta = _pose((0.0, 0.0, 1.4), 0.0, 0.0)
    Tb = _pose((0.3, 0.4, 1.3), 12.0, 6.0)
    fa, fb = small.render(Ta), small.render(Tb)
    K = small.intrinsics
    wall = small.scene.object_id("wall+x")
    mask = small.object_ids(Ta) == wall
    mask = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    v, u = np.nonzero(mask)
    z = fa.depth_m[v, u].astype(np.float64)
    pts_cam = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1)
    pts_b = (np.linalg.inv(Tb) @ Ta @ np.c_[pts_cam, np.ones(len(z))].T).T[:, :3]
    ub = pts_b[:, 0] / pts_b[:, 2] * K.fx + K.cx
    vb = pts_b[:, 1] / pts_b[:, 2] * K.fy + K.cy
    inside = (ub >= 1) & (ub < K.width - 2) & (vb >= 1) & (vb < K.height - 2)
    ids_b = small.object_ids(Tb)
    ui, vi = np.round(ub).astype(int), np.round(vb).astype(int)
    inside[inside] &= ids_b[vi[inside], ui[inside]] == wall
    assert inside.sum() > 2000
    sampled = cv2.remap(
        fb.color, ub[inside].astype(np.float32)[None], vb[inside].astype(np.float32)[None], cv2.INTER_LINEAR
    )[0]
    diff = np.abs(fa.color[v[inside], u[inside]].astype(int) - sampled.astype(int))
    assert np.median(diff) <= 3
    assert np.percentile(diff, 95) < 15


def test_trajectory_is_rigid_smooth_and_closed() -> None:
    cfg = SyntheticConfig()
    ts, T = trajectory(cfg)
    assert T.shape == (240, 4, 4) and ts.shape == (240,)
    np.testing.assert_allclose(np.diff(ts), 1.0 / 30.0)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (240, 4)))
    closed = np.concatenate([T, T[:1]])  # laps = 1: the last frame leads back to the first
    rel = np.linalg.inv(closed[:-1]) @ closed[1:]
    angles = np.array([_rotation_angle_deg(r[:3, :3]) for r in rel])
    steps = np.linalg.norm(rel[:, :3, 3], axis=1)
    assert 1.0 < np.median(angles) < 2.0 and angles.max() < 2.5
    assert steps.max() < 0.04
    # Smooth: consecutive steps differ little (no jumps).
    assert np.abs(np.diff(angles)).max() < 0.1 and np.abs(np.diff(steps)).max() < 0.002
    # Camera looks down: optical axis (third column) has negative world z.
    assert np.all(T[:, 2, 2] < -0.1)
    yaw = np.unwrap(np.arctan2(T[:, 1, 2], T[:, 0, 2]))
    assert abs(yaw[-1] - yaw[0] + (yaw[1] - yaw[0]) - 2 * math.pi) < 0.05


def test_camera_keeps_its_distance() -> None:
    tiny = SyntheticSource(SyntheticConfig(width=64, height=48))
    for i in range(0, len(tiny), 3):
        depth = tiny.frame(i).depth_m
        assert depth.min() > 0.5, i
        assert depth[20:28, 28:36].min() > 0.8, i


def test_all_surfaces_face_the_camera(small: SyntheticSource) -> None:
    """Stored normals point to the side from which surfaces are seen (shading relies on it)."""
    from edge_node.sources.synthetic import _rotate

    for T in small.poses[::40]:
        dirs = _rotate(small._dirs_cam.reshape(-1, 3), T[:3, :3])
        res = small.scene.cast(T[:3, 3].astype(np.float32), dirs)
        assert res.hit.all()
        assert (np.einsum("ij,ij->i", res.normals, dirs) < 0).all()


def test_visible_mesh_is_a_proper_subset() -> None:
    src = SyntheticSource(SyntheticConfig(**SMALL), stop=60)
    full = src.scene_mesh()
    assert len(full.triangles) == len(src.scene.triangles)
    assert full.has_vertex_colors() and np.asarray(full.vertex_colors).std() > 0.05
    seen = src.visible_triangles()
    visible = src.visible_mesh()
    assert 1000 < len(visible.triangles) < len(full.triangles)
    assert len(visible.triangles) == len(seen)
    assert visible.has_vertex_colors()
    # The shelf top (1.9 m, above the camera) is never seen.
    tri = src.scene.triangles[seen]
    top = (src.scene.triangle_object[seen] == src.scene.object_id("shelf")) & np.all(
        np.isclose(src.scene.vertices[tri][:, :, 2], 1.9), axis=1
    )
    assert not top.any()
    # Frames seen by the trajectory are mostly covered by the crop.
    frame = src.frame(10)
    ids = src.object_ids(src.poses[10])
    assert (ids >= 0).all() and frame.depth_m.min() > 0
    lo, hi = np.asarray(visible.get_min_bound()), np.asarray(visible.get_max_bound())
    assert np.all(lo >= [-3.001, -2.501, -0.001]) and np.all(hi <= [3.001, 2.501, 2.801])


def test_depth_noise_follows_the_model(small: SyntheticSource) -> None:
    noisy = SyntheticSource(SyntheticConfig(**SMALL, depth_noise=True, seed=3))
    T = _pose((0.0, -0.3, 1.4), 0.0, 0.0)  # fronto-parallel to the +x wall, 3 m away
    clean, rough = small.render(T).depth_m, noisy.render(T).depth_m
    mask = small.object_ids(T) == small.scene.object_id("wall+x")
    mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert (rough[mask] > 0).mean() > 0.99
    diff = (rough - clean)[mask & (rough > 0)]
    sigma = float(kinect_depth_sigma_m(3.0))
    assert 0.8 * sigma < diff.std() < 1.2 * sigma
    assert abs(diff.mean()) < 0.2 * sigma
    valid = rough[rough > 0]
    assert np.abs(valid * 1000.0 - np.round(valid * 1000.0)).max() < 1e-3  # 1 mm quantisation
    # Reproducible per frame, different per seed, and range-limited.
    np.testing.assert_array_equal(noisy.frame(5).depth_m, noisy.frame(5).depth_m)
    other = SyntheticSource(SyntheticConfig(**SMALL, depth_noise=True, seed=4))
    assert not np.array_equal(noisy.frame(5).depth_m, other.frame(5).depth_m)
    short = SyntheticSource(SyntheticConfig(**SMALL, depth_noise=True, max_depth_m=2.0))
    d = short.render(T).depth_m
    assert d.max() <= 2.0 and (d == 0).mean() > 0.5


def test_grazing_angles_drop_out() -> None:
    noisy = SyntheticSource(SyntheticConfig(**SMALL, depth_noise=True))
    T = _pose((0.0, 0.0, 0.25), 0.0, -1.0)  # low over the floor: its far part is seen at > 80°
    depth = noisy.render(T).depth_m
    floor = noisy.object_ids(T) == noisy.scene.object_id("floor")
    K = noisy.intrinsics
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], axis=-1) @ T[:3, :3].T
    incidence_deg = np.degrees(np.arccos(np.abs(rays[..., 2]) / np.linalg.norm(rays, axis=-1)))
    grazing, steep = floor & (incidence_deg > 81.0), floor & (incidence_deg < 79.0)
    assert grazing.sum() > 500 and steep.sum() > 500
    assert (depth[grazing] == 0).mean() > 0.99
    assert (depth[steep] > 0).mean() > 0.99


def test_presets_and_config_errors() -> None:
    cfg = SyntheticConfig.from_preset("room-noisy")
    assert cfg.depth_noise and cfg.laps == 2.0 and cfg.frames == 480
    K = SyntheticConfig().intrinsics()
    assert (K.width, K.height, K.fx, K.cx, K.cy) == (320, 240, 262.5, 159.5, 119.5)
    with pytest.raises(ValueError):
        SyntheticConfig(width=0)
    with pytest.raises(SourceError, match="unknown synthetic preset"):
        open_source("synthetic:nope")
    with pytest.raises(SourceError, match="invalid settings") as info:
        open_source("synthetic", bogus=1)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------------------ TUM


@pytest.fixture(scope="module")
def tum_folder(
    tmp_path_factory: pytest.TempPathFactory, small: SyntheticSource
) -> tuple[Path, list[RGBDFrame]]:
    src = SyntheticSource(SyntheticConfig(**SMALL, depth_noise=True), stop=6)
    frames = list(src)
    out = tmp_path_factory.mktemp("tum") / "seq"
    write_tum_folder(
        out, frames, depth_scale=5000.0, gt_mesh=src.visible_mesh(), gt_mesh_full=src.scene_mesh()
    )
    return out, frames


def _copy(folder: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(folder, dst)
    return dst


def test_write_then_read_round_trip(tum_folder: tuple[Path, list[RGBDFrame]]) -> None:
    folder, frames = tum_folder
    for name in (
        "rgb.txt",
        "depth.txt",
        "associations.txt",
        "groundtruth.txt",
        "intrinsics.json",
        "intrinsics.txt",
    ):
        assert (folder / name).is_file(), name
    src = open_source(folder)
    assert isinstance(src, TumFolderSource)
    assert len(src) == len(frames) and src.has_ground_truth and src.fps_hz == 30.0
    assert src.intrinsics == frames[0].intrinsics
    for a, b in zip(frames, src, strict=True):
        assert b.index == a.index and abs(b.timestamp_s - a.timestamp_s) < 1e-6
        np.testing.assert_array_equal(b.color, a.color)
        assert np.abs(b.depth_m - a.depth_m).max() <= 1.0 / 5000.0
        np.testing.assert_array_equal(b.depth_m == 0, a.depth_m == 0)
        np.testing.assert_allclose(b.T_world_cam_gt, a.T_world_cam_gt, atol=1e-6)
    gt = o3d.io.read_triangle_mesh(str(folder / "gt_mesh.ply"))
    full = o3d.io.read_triangle_mesh(str(folder / "gt_mesh_full.ply"))
    assert 0 < len(gt.triangles) < len(full.triangles) and gt.has_vertex_colors()
    _, poses = src.ground_truth()
    assert poses.shape == (len(frames), 4, 4)


def test_intrinsics_txt_is_used_without_json(
    tum_folder: tuple[Path, list[RGBDFrame]], tmp_path: Path
) -> None:
    folder = _copy(tum_folder[0], tmp_path)
    (folder / "intrinsics.json").unlink()
    src = TumFolderSource(folder)
    assert src.intrinsics == tum_folder[1][0].intrinsics and src.depth_scale == 5000.0


def test_association_by_timestamp(tum_folder: tuple[Path, list[RGBDFrame]], tmp_path: Path) -> None:
    folder = _copy(tum_folder[0], tmp_path)
    (folder / "associations.txt").unlink()
    lines = [ln for ln in (folder / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    shifted = [f"{float(ln.split()[0]) + 0.007:.6f} {ln.split()[1]}" for ln in lines]
    del shifted[2]  # frame 2 loses its depth image: it must be left out, not paired with frame 1's
    (folder / "depth.txt").write_text("\n".join(shifted) + "\n")
    src = open_source(str(folder))
    assert [f.index for f in src] == [0, 1, 2, 3, 4]
    assert src.frame(2).timestamp_s == pytest.approx(3 / 30.0, abs=1e-6)
    np.testing.assert_array_equal(src.frame(2).color, tum_folder[1][3].color)


def test_groundtruth_interpolation_and_gaps(tum_folder: tuple[Path, list[RGBDFrame]], tmp_path: Path) -> None:
    folder = _copy(tum_folder[0], tmp_path)
    frames = tum_folder[1]
    cfg = SyntheticConfig(**SMALL, frames=240 * 6)  # a 6x denser version of the same path
    _, dense = trajectory(cfg)
    # GT samples at ±1/180 s around each frame except frame 3 (gap), like mocap off the frame clock.
    ts, poses = [], []
    for k in range(6):
        if k == 3:
            continue
        for d in (-1, 1):
            ts.append(k / 30.0 + d / 180.0)
            poses.append(dense[6 * k + d] if 6 * k + d >= 0 else dense[-1])
    write_tum_trajectory(folder / "groundtruth.txt", np.array(ts), np.stack(poses))
    src = TumFolderSource(folder)
    for i in (1, 2, 4, 5):
        T = src.frame(i).T_world_cam_gt
        assert T is not None
        assert np.linalg.norm(T[:3, 3] - frames[i].T_world_cam_gt[:3, 3]) < 2e-4
        assert _rotation_angle_deg(T[:3, :3].T @ frames[i].T_world_cam_gt[:3, :3]) < 0.02
    assert src.frame(3).T_world_cam_gt is None
    assert len(src.ground_truth()[0]) == 5


def test_groundtruth_that_matches_no_frame_is_said(
    tum_folder: tuple[Path, list[RGBDFrame]], tmp_path: Path
) -> None:
    # A groundtruth.txt of another recording (its clock 1000 s later): the folder still opens,
    # with a warning that names the file and both time spans, not silently without ground truth.
    folder = _copy(tum_folder[0], tmp_path)
    write_tum_trajectory(folder / "groundtruth.txt", np.array([1000.0, 1000.1]), np.stack([np.eye(4)] * 2))
    with pytest.warns(
        UserWarning, match=r"groundtruth\.txt: no frame has a ground-truth pose .*1000\.000\.\.1000\.100 s"
    ):
        src = TumFolderSource(folder)
    assert src.frame(0).T_world_cam_gt is None


def test_trajectory_round_trip_and_errors(tmp_path: Path) -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    rots = Rotation.random(50, random_state=rng).as_matrix()
    rots[0] = Rotation.from_rotvec([0.0, math.pi, 0.0]).as_matrix()  # w = 0: sign ambiguity
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, :3] = rots
    poses[:, :3, 3] = rng.normal(size=(50, 3))
    ts = np.arange(50) / 30.0
    path = write_tum_trajectory(tmp_path / "traj.txt", ts, poses)
    ts2, poses2 = read_tum_trajectory(path)
    np.testing.assert_allclose(ts2, ts, atol=1e-6)
    np.testing.assert_allclose(poses2, poses, atol=1e-8)
    bad = poses.copy()
    bad[3, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="not a rotation"):
        write_tum_trajectory(tmp_path / "bad.txt", ts, bad)
    (tmp_path / "zero.txt").write_text("0.0 1 2 3 0 0 0 0\n")
    with pytest.raises(SourceError, match="zero quaternion") as info:
        read_tum_trajectory(tmp_path / "zero.txt")
    assert "zero.txt" in str(info.value)


def test_depth_codes_scale_and_max_depth(tmp_path: Path) -> None:
    """0 and 65535 mean no depth; raw / depth_scale is metres; max_depth_m and depth_scale apply."""
    K = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    raw = np.full((6, 8), 2500, np.uint16)
    raw[0, 0], raw[0, 1], raw[1, 1] = 0, 65535, 4000
    folder = tmp_path / "codes"
    storable = np.where(raw == 65535, 0, raw).astype(np.float32) / 1000
    frame = RGBDFrame(0, 0.0, np.full((6, 8, 3), 90, np.uint8), storable, K)
    write_tum_folder(folder, [frame], depth_scale=1000.0)
    cv2.imwrite(str(folder / "depth" / "000000.png"), raw)  # put the invalid code back
    depth = TumFolderSource(folder).frame(0).depth_m
    assert depth[0, 0] == 0 and depth[0, 1] == 0 and depth[1, 1] == pytest.approx(4.0) and depth[3, 3] == 2.5
    assert TumFolderSource(folder, max_depth_m=3.0).frame(0).depth_m[1, 1] == 0
    assert TumFolderSource(folder, depth_scale=5000.0).frame(0).depth_m[3, 3] == pytest.approx(0.5)


def test_downsample(tum_folder: tuple[Path, list[RGBDFrame]]) -> None:
    folder, frames = tum_folder
    src = TumFolderSource(folder, downsample=2)
    f = src.frame(0)
    assert src.intrinsics == frames[0].intrinsics.scaled(0.5)
    assert f.color.shape == (60, 80, 3) and f.depth_m.shape == (60, 80)
    full = TumFolderSource(folder).frame(0).depth_m
    blocks = full.reshape(60, 2, 80, 2).transpose(0, 2, 1, 3).reshape(60, 80, 4)
    valid = (blocks > 0).all(axis=2)
    flat = valid & (np.ptp(blocks, axis=2) < 0.02 * blocks.min(axis=2))
    edge = valid & (np.ptp(blocks, axis=2) > 0.1 * blocks.min(axis=2))
    assert flat.mean() > 0.8 and edge.sum() > 5
    np.testing.assert_allclose(f.depth_m[flat], blocks[flat].mean(axis=1), atol=1e-5)
    assert np.all(f.depth_m[edge] == 0)  # a block across a depth edge is no surface: dropped
    with pytest.raises(SourceError, match="divisible"):
        TumFolderSource(folder, downsample=7)


def test_default_intrinsics_warn(tmp_path: Path) -> None:
    K = TUM_FR1_INTRINSICS
    frame = RGBDFrame(0, 0.0, np.zeros((480, 640, 3), np.uint8), np.ones((480, 640), np.float32), K)
    folder = write_tum_folder(tmp_path / "fr1", [frame])
    (folder / "intrinsics.json").unlink()
    (folder / "intrinsics.txt").unlink()
    with pytest.warns(UserWarning, match="freiburg1"):
        src = TumFolderSource(folder)
    assert src.intrinsics == K and src.depth_scale == 5000.0 and not src.has_ground_truth


def _assert_names(info: pytest.ExceptionInfo[SourceError], name: str) -> None:
    msg = str(info.value)
    assert "\n" not in msg
    assert name in msg, msg


def test_source_errors_name_the_file(tum_folder: tuple[Path, list[RGBDFrame]], tmp_path: Path) -> None:
    src_folder = tum_folder[0]

    with pytest.raises(SourceError, match="no such folder") as info:
        TumFolderSource(tmp_path / "absent")
    _assert_names(info, "absent")

    def fresh(name: str) -> Path:
        dst = tmp_path / name
        shutil.copytree(src_folder, dst)
        return dst

    f = fresh("missing_image")
    (f / "color" / "000004.png").unlink()
    with pytest.raises(SourceError, match="not found") as info:
        TumFolderSource(f)
    _assert_names(info, "color/000004.png")

    f = fresh("corrupt_later")
    (f / "depth" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    src = TumFolderSource(f)  # only frame 0 is decoded at open
    with pytest.raises(SourceError, match="corrupt") as info:
        src.frame(2)
    _assert_names(info, "depth/000002.png")

    f = fresh("corrupt_first")
    (f / "color" / "000000.png").write_bytes(b"not an image at all")
    with pytest.raises(SourceError, match="corrupt") as info:
        TumFolderSource(f)
    _assert_names(info, "color/000000.png")

    f = fresh("mismatch")
    small_depth = np.zeros((60, 80), np.uint16)
    cv2.imwrite(str(f / "depth" / "000000.png"), small_depth)
    with pytest.raises(SourceError, match="80x60") as info:
        TumFolderSource(f)
    _assert_names(info, "depth/000000.png")

    f = fresh("eight_bit")
    cv2.imwrite(str(f / "depth" / "000000.png"), np.zeros((120, 160), np.uint8))
    with pytest.raises(SourceError, match="16-bit") as info:
        TumFolderSource(f)
    _assert_names(info, "depth/000000.png")

    f = fresh("size_vs_intrinsics")
    data = json.loads((f / "intrinsics.json").read_text())
    (f / "intrinsics.json").write_text(json.dumps({**data, "width": 320, "cx": 159.5}))
    with pytest.raises(SourceError, match=r"intrinsics\.json says 320x120") as info:
        TumFolderSource(f)
    _assert_names(info, "color/000000.png")

    for field, value in (("fx", -1.0), ("cx", 500.0), ("depth_scale", 0.0)):
        f = fresh(f"impossible_{field}")
        (f / "intrinsics.json").write_text(json.dumps({**data, field: value}))
        with pytest.raises(SourceError, match="impossible") as info:
            TumFolderSource(f)
        _assert_names(info, "intrinsics.json")

    f = fresh("bad_json")
    (f / "intrinsics.json").write_text("{width: 3")
    with pytest.raises(SourceError, match="invalid JSON") as info:
        TumFolderSource(f)
    _assert_names(info, "intrinsics.json")

    f = fresh("empty")
    (f / "associations.txt").write_text("# nothing here\n")
    with pytest.raises(SourceError, match="empty sequence") as info:
        TumFolderSource(f)
    _assert_names(info, "associations.txt")

    f = fresh("bad_line")
    (f / "associations.txt").write_text("0.0 color/000000.png 0.0\n")
    with pytest.raises(SourceError, match="line 1") as info:
        TumFolderSource(f)
    _assert_names(info, "associations.txt")

    f = fresh("bad_gt")
    (f / "groundtruth.txt").write_text("0.0 1 2 3 0 0 x 1\n")
    with pytest.raises(SourceError, match="line 1") as info:
        TumFolderSource(f)
    _assert_names(info, "groundtruth.txt")

    f = fresh("no_depth_list")
    (f / "associations.txt").unlink()
    (f / "depth.txt").unlink()
    with pytest.raises(SourceError, match="not found") as info:
        TumFolderSource(f)
    _assert_names(info, "depth.txt")

    with pytest.raises(SourceError, match="empty sequence") as info:
        TumFolderSource(src_folder, start=50)
    _assert_names(info, str(src_folder))


# ------------------------------------------------------------------------------------ real data


def test_reads_7scenes(data_dir: Path) -> None:
    folder = data_dir / "7scenes-redkitchen"
    src = open_source(folder, stop=3)
    assert isinstance(src, TumFolderSource) and len(src) == 3 and src.has_ground_truth
    assert src.intrinsics == Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0) and src.depth_scale == 1000.0
    assert src.fps_hz == 30.0
    # Reference poses: the original 4×4 camera-to-world matrices, independent of our TUM parsing.
    blocks = [
        ln for ln in (folder / "poses_original_4x4.txt").read_text().splitlines() if not ln.startswith("#")
    ]
    ref = np.array([[float(v) for v in ln.split()] for ln in blocks[:12]]).reshape(3, 4, 4)
    for i, frame in enumerate(src):
        assert frame.index == i and frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
        valid = frame.depth_m[frame.depth_m > 0]
        assert valid.size > 0.8 * frame.depth_m.size and valid.min() > 0.5 and valid.max() < 4.5
        # The original rotations are orthonormal only to ~1e-4 (|R·Rᵀ−I| up to 3.8e-4); the TUM
        # quaternions give the nearest true rotation, so compare at that level.
        np.testing.assert_allclose(frame.T_world_cam_gt[:3, :3], ref[i][:3, :3], atol=2e-4)
        np.testing.assert_allclose(frame.T_world_cam_gt[:3, 3], ref[i][:3, 3], atol=1e-6)
    bgr = cv2.imread(str(folder / "color" / "000000.jpg"))
    np.testing.assert_array_equal(src.frame(0).color, bgr[:, :, ::-1])
    raw = cv2.imread(str(folder / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(src.frame(0).depth_m, np.where(raw == 65535, 0, raw) / 1000.0, atol=1e-6)
    part = open_source(str(folder), start=100, stop=400, stride=100)
    assert [f.index for f in part] == [100, 200, 300]


def test_reads_icl_livingroom(data_dir: Path) -> None:
    folder = data_dir / "icl-livingroom-5"
    if not folder.is_dir():
        pytest.skip("icl-livingroom-5 not present")
    src = TumFolderSource(folder)
    assert len(src) == 5 and src.intrinsics.fx == 525.0
    _, poses = src.ground_truth()
    assert poses.shape == (5, 4, 4)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all(steps < 0.05)  # consecutive frames of a smooth sequence
    d = src.frame(4).depth_m
    assert d[d > 0].min() > 0.9 and d.max() < 2.8


# ------------------------------------------------------------------------------------ registry


def test_registry_dispatch(tum_folder: tuple[Path, list[RGBDFrame]], tmp_path: Path, monkeypatch) -> None:
    assert {"synthetic", "tum"} <= set(available_sources())
    s = open_source("synthetic", **SMALL, frames=10)
    assert isinstance(s, SyntheticSource) and s.config.preset == "room" and len(s) == 10
    noisy = open_source("synthetic:room-noisy", **SMALL)
    assert noisy.config.depth_noise and len(noisy) == 480
    folder = tum_folder[0]
    assert isinstance(open_source(folder), TumFolderSource)
    assert isinstance(open_source(f"tum:{folder}", stop=2), TumFolderSource)
    with pytest.raises(SourceError, match=r"available sources: .*synthetic"):
        open_source("kinect-live-typo")
    with pytest.raises(SourceError, match="no such file") as info:
        open_source(str(tmp_path / "nowhere" / "seq"))
    _assert_names(info, "nowhere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(SourceError, match=r"associations\.txt"):
        open_source(tmp_path / "plain")
    with pytest.raises(SourceError, match="needs a folder"):
        open_source("tum")

    monkeypatch.setattr(sources_base, "_REGISTRY", dict(sources_base._REGISTRY))

    @register_source("constant")
    class Constant(SyntheticSource):
        @classmethod
        def from_spec(cls, argument: str | None, **kwargs: object) -> FrameSource:
            return SyntheticSource(SyntheticConfig(**SMALL, frames=int(argument or 1)))

    assert len(open_source("constant:7")) == 7
    with pytest.raises(ValueError, match="already registered"):
        register_source("synthetic")(Constant)
    with pytest.raises(ValueError, match="invalid source name"):
        register_source("a:b")


def test_start_stop_stride(small: SyntheticSource, tum_folder: tuple[Path, list[RGBDFrame]]) -> None:
    part = SyntheticSource(SyntheticConfig(**SMALL, frames=20), start=5, stop=15, stride=2)
    whole = SyntheticSource(SyntheticConfig(**SMALL, frames=20))
    assert len(part) == 5
    got = list(part)
    assert [f.index for f in got] == [5, 7, 9, 11, 13]
    np.testing.assert_allclose([f.timestamp_s for f in got], np.array([5, 7, 9, 11, 13]) / 30.0)
    np.testing.assert_array_equal(got[2].depth_m, whole.frame(9).depth_m)
    np.testing.assert_array_equal(part.ground_truth()[1], whole.ground_truth()[1][5:15:2])
    assert len(SyntheticSource(SyntheticConfig(**SMALL, frames=20), start=18, stop=100)) == 2
    with pytest.raises(SourceError, match="empty sequence"):
        SyntheticSource(SyntheticConfig(**SMALL, frames=20), start=20)
    with pytest.raises(SourceError, match="stride"):
        SyntheticSource(SyntheticConfig(**SMALL, frames=20), stride=0)
    with pytest.raises(IndexError):
        part.frame(5)
    folder, frames = tum_folder
    tum = TumFolderSource(folder, start=1, stride=2)
    assert [f.index for f in tum] == [1, 3, 5]
    np.testing.assert_array_equal(tum.frame(1).color, frames[3].color)
    # Edges given contiguous parts cover every frame exactly once.
    parts = [open_source(folder, start=a, stop=b) for a, b in contiguous_parts(len(frames), 3)]
    assert [f.index for p in parts for f in p] == list(range(len(frames)))
    assert tum.describe()["stride"] == 2 and part.describe()["config"]["frames"] == 20
