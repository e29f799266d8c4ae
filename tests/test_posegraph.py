"""Robust pose-graph optimisation on synthetic graphs with known ground truth.

The graphs are two laps of a circle: odometry between consecutive nodes with noise (so the chain
drifts), true loops between the same place on the two laps, and optionally wrong loops (random
pairs, random transforms, or plausible ones a few decimetres off).
"""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d
import pytest

from cloud_node.posegraph import (
    PoseGraph,
    PoseGraphError,
    PoseGraphParams,
    information_from_points,
    information_in_frame,
    isotropic_information,
    so3_exp,
    so3_log,
)

INFO = isotropic_information(1000, 1.0)


def _noisy(T: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    N = np.eye(4)
    N[:3, :3] = so3_exp(rng.normal(0.0, np.radians(sigma_deg), (1, 3)))[0]
    N[:3, 3] = rng.normal(0.0, sigma_m, 3)
    return T @ N


def make_circle(n: int, seed: int = 0, loop_every: int = 5, false_fraction: float = 0.1):
    """GT poses, drifting odometry chain, true loops and wrong loops of a two-lap circle."""
    rng = np.random.default_rng(seed)
    th = 2.0 * np.pi * 2.0 * np.arange(n) / n
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3], gt[:, 1, 3], gt[:, 2, 3] = 3.0 * np.cos(th), 3.0 * np.sin(th), 0.1 * np.sin(5 * th)
    gt[:, :3, :3] = so3_exp(np.stack([0.05 * np.sin(3 * th), 0.05 * np.cos(2 * th), th + 0.3], 1))
    odo = [_noisy(np.linalg.inv(gt[i]) @ gt[i + 1], rng, 0.005, 0.2) for i in range(n - 1)]
    init = [gt[0]]
    for Z in odo:
        init.append(init[-1] @ Z)
    lap = n // 2
    true_loops = [
        (i, i + lap, _noisy(np.linalg.inv(gt[i]) @ gt[i + lap], rng, 0.003, 0.1))
        for i in range(0, n - lap, loop_every)
    ]
    wrong = []
    for _ in range(max(1, round(false_fraction * len(true_loops)))):
        a, b = (int(x) for x in rng.choice(n, 2, replace=False))
        T = np.eye(4)
        T[:3, :3] = so3_exp(rng.normal(0.0, 1.0, (1, 3)))[0]
        T[:3, 3] = rng.uniform(-2.0, 2.0, 3)
        wrong.append((a, b, T))
    return gt, init, odo, true_loops, wrong


def build(init, odo, loops, offset: int = 0) -> tuple[PoseGraph, list[int]]:
    g = PoseGraph()
    for i, T in enumerate(init):
        g.add_node(i + offset, T, fixed=(i == 0))
    for i, Z in enumerate(odo):
        g.add_odometry(i + offset, i + 1 + offset, Z, INFO)
    ids = [g.add_loop(a + offset, b + offset, T, INFO) for a, b, T in loops]
    return g, ids


def rmse_m(poses: dict, gt: np.ndarray) -> float:
    P = np.stack([poses[i][:3, 3] for i in range(len(gt))])
    return float(np.sqrt(np.mean(np.sum((P - gt[:, :3, 3]) ** 2, axis=1))))


def max_diff_m(a: dict, b: dict) -> float:
    return max(float(np.linalg.norm(a[k][:3, 3] - b[k][:3, 3])) for k in a)


# ------------------------------------------------------------------------------ SE(3) helpers
def test_so3_log_inverts_exp_including_near_pi():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-2, 190), np.pi - rng.uniform(0, 1e-4, 9), [0.0]])
    w = axes * angles[:, None]
    w2 = so3_log(so3_exp(w))
    np.testing.assert_allclose(so3_exp(w2), so3_exp(w), atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(w2, axis=1), angles, atol=1e-6)


def test_information_matches_open3d_convention():
    """Our Open3D-convention helper equals Open3D's own matrix for the same correspondences."""
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (300, 3)) + np.array([0.3, -0.2, 2.0])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    ours = information_from_points(pts)
    theirs = np.asarray(
        o3d.pipelines.registration.get_information_matrix_from_point_clouds(pcd, pcd, 0.01, np.eye(4))
    )
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-6)


def test_information_about_the_world_is_re_expressed_about_a_node():
    """A map-to-world registration measures its information about the world origin (Open3D's
    matrix of the points as the world has them); the cloud's join constraint starts at a
    fragment whose pose is not the identity, so it needs the matrix of the same points in that
    fragment's frame. Taken as it was, it weighed rotation against translation about the wrong
    point: here the two differ by far more than rounding."""
    rng = np.random.default_rng(5)
    pts_a = rng.uniform(-1, 1, (400, 3)) + np.array([0.2, 0.1, 1.5])
    T_w_a = np.eye(4)
    T_w_a[:3, :3] = so3_exp(np.array([[0.3, -0.8, 0.5]]))[0]
    T_w_a[:3, 3] = [2.0, -1.0, 0.7]
    pts_w = pts_a @ T_w_a[:3, :3].T + T_w_a[:3, 3]
    pcd_w = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_w))
    info_w = np.asarray(
        o3d.pipelines.registration.get_information_matrix_from_point_clouds(pcd_w, pcd_w, 0.01, np.eye(4))
    )
    want = information_from_points(pts_a)
    np.testing.assert_allclose(information_in_frame(info_w, T_w_a), want, rtol=1e-9, atol=1e-6)
    assert np.abs(info_w - want).max() > 0.1 * np.abs(want).max()  # (the frame matters)
    np.testing.assert_allclose(information_in_frame(want, np.eye(4)), want)
    with pytest.raises(PoseGraphError):
        information_in_frame(np.full((6, 6), np.nan), T_w_a)


# ------------------------------------------------------------------------------ solving
def test_consistent_graph_is_solved_exactly():
    """Noise-free measurements from a perturbed start: the optimum is the ground truth."""
    gt, _, _, _, _ = make_circle(40, seed=3)
    rng = np.random.default_rng(3)
    g = PoseGraph()
    for i in range(40):
        start = gt[i] if i == 0 else _noisy(gt[i], rng, 0.05, 3.0)
        g.add_node(i, start, fixed=(i == 0))
    for i in range(39):
        g.add_odometry(i, i + 1, np.linalg.inv(gt[i]) @ gt[i + 1], INFO)
    for i in range(0, 20, 4):
        g.add_loop(i, i + 20, np.linalg.inv(gt[i]) @ gt[i + 20], INFO)
    res = g.optimise()
    for i in range(40):
        np.testing.assert_allclose(res.poses[i], gt[i], atol=1e-6)
    assert res.rejected_loops == [] and len(res.accepted_loops) == 5
    assert res.final_cost < 1e-8 < res.initial_cost
    # apply=True made the result the next initial guess; fixed node untouched.
    np.testing.assert_allclose(g.pose(5), gt[5], atol=1e-6)
    np.testing.assert_allclose(res.poses[0], gt[0], atol=1e-12)


@pytest.mark.parametrize("n", [50, 200])
def test_loops_reduce_drift(n: int):
    gt, init, odo, true_loops, _ = make_circle(n, seed=4)
    g, _ = build(init, odo, true_loops)
    res = g.optimise()
    before = rmse_m(dict(enumerate(init)), gt)
    after = rmse_m(res.poses, gt)
    assert after < 0.5 * before, (before, after)
    assert res.rejected_loops == []


@pytest.mark.parametrize("n", [200, 1000])
def test_false_loops_are_rejected_and_change_nothing(n: int):
    gt, init, odo, true_loops, wrong = make_circle(n, seed=5, loop_every=5)
    # Add plausible wrong loops too: a quarter lap apart, a few decimetres off identity.
    rng = np.random.default_rng(50)
    for _ in range(max(1, len(true_loops) // 20)):
        a = int(rng.integers(0, n))
        T = np.eye(4)
        T[:3, 3] = rng.normal(0.0, 0.3, 3)
        wrong.append((a, (a + n // 4) % n, T))
    clean, _ = build(init, odo, true_loops)
    r_clean = clean.optimise()
    dirty, ids = build(init, odo, true_loops + wrong)
    t0 = time.process_time()
    r_dirty = dirty.optimise()
    cpu_s = time.process_time() - t0
    wrong_ids = set(ids[len(true_loops) :])
    print(
        f"\nGNC n={n}: {len(true_loops)} true + {len(wrong)} wrong loops, {r_dirty.seconds:.3f} s wall, "
        f"{cpu_s:.3f} s CPU, {r_dirty.iterations} LM iterations; clean graph {r_clean.seconds:.3f} s"
    )
    assert set(r_dirty.rejected_loops) == wrong_ids
    assert set(r_dirty.accepted_loops) == set(ids[: len(true_loops)])
    assert all(r_dirty.loop_residual_m[i] > PoseGraphParams().robust_scale_m for i in wrong_ids)
    assert max_diff_m(r_clean.poses, r_dirty.poses) < 0.01
    assert rmse_m(r_dirty.poses, gt) < rmse_m(dict(enumerate(init)), gt)
    assert r_dirty.seconds < 10.0


def test_open3d_backend_agrees_and_prunes():
    _, init, odo, true_loops, wrong = make_circle(200, seed=6)
    g1, _ = build(init, odo, true_loops + wrong)
    ours = g1.optimise(PoseGraphParams(backend="gnc"))
    g2, ids = build(init, odo, true_loops + wrong)
    theirs = g2.optimise(PoseGraphParams(backend="open3d"))
    print(f"\nn=200 with wrong loops: gnc {ours.seconds:.3f} s, open3d {theirs.seconds:.3f} s")
    assert set(theirs.rejected_loops) == set(ids[len(true_loops) :])
    # Same convention for T_a_b and information: both land on (nearly) the same optimum.
    assert max_diff_m(ours.poses, theirs.poses) < 0.01


def test_without_loops_the_odometry_chain_is_kept():
    _, init, odo, _, _ = make_circle(30, seed=7)
    g, _ = build(init, odo, [])
    res = g.optimise()
    for i in range(30):
        np.testing.assert_allclose(res.poses[i], init[i], atol=1e-9)
    assert res.iterations <= 2


# ------------------------------------------------------------------------------ components
def _two_chains(offset_T: np.ndarray, n: int = 60, seed: int = 8):
    """Chain A (nodes 0..n-1) and chain B (1000..), B starting in its own frame (offset_T)."""
    gt, init, odo, true_loops, _ = make_circle(n, seed=seed)
    lap = n // 2
    # Chain A: lap 1; chain B: lap 2 with its own odometry, expressed in B's frame.
    init_a, odo_a = init[:lap], odo[: lap - 1]
    init_b = [offset_T @ np.linalg.inv(init[lap]) @ T for T in init[lap:]]
    odo_b = odo[lap:]
    g = PoseGraph()
    for i, T in enumerate(init_a):
        g.add_node(i, T, fixed=(i == 0))
    for i, Z in enumerate(odo_a):
        g.add_odometry(i, i + 1, Z, INFO)
    for i, T in enumerate(init_b):
        g.add_node(1000 + i, T)
    for i, Z in enumerate(odo_b):
        g.add_odometry(1000 + i, 1000 + i + 1, Z, INFO)
    loops = [(a, 1000 + (b - lap), T) for a, b, T in true_loops]
    return gt, g, loops, lap


def test_disconnected_components_get_one_reference_each():
    _, g, _, _ = _two_chains(np.eye(4))
    before_b = g.pose(1000)
    res = g.optimise()
    assert len(res.components) == 2
    assert res.reference_nodes == [0, 1000]
    np.testing.assert_allclose(res.poses[1000], before_b, atol=1e-12)


def test_chains_in_different_frames_are_bridged_by_agreeing_loops():
    offset = np.eye(4)
    offset[:3, :3] = so3_exp(np.array([[0.1, -0.2, 2.0]]))[0]
    offset[:3, 3] = [5.0, -3.0, 1.0]
    gt, g, loops, lap = _two_chains(offset)
    ids = [g.add_loop(a, b, T, INFO) for a, b, T in loops]
    bad = g.add_loop(3, 1000 + 20, np.eye(4), INFO)  # wrong, and far from the agreed alignment
    res = g.optimise()
    assert len(res.components) == 1 and res.reference_nodes == [0]
    assert set(res.accepted_loops) == set(ids)
    assert bad in res.rejected_loops
    est = np.stack(
        [res.poses[i][:3, 3] for i in range(lap)] + [res.poses[1000 + i][:3, 3] for i in range(lap)]
    )
    err = np.sqrt(np.mean(np.sum((est - gt[:, :3, 3]) ** 2, axis=1)))
    assert err < 0.1, err


def test_three_chains_joined_in_sequence():
    """Lap 1, 2, 3 as chains in unrelated frames; lap 2 joins lap 1 first, then lap 3 joins lap 2."""
    rng = np.random.default_rng(9)
    n_lap = 30
    th = 2.0 * np.pi * np.arange(3 * n_lap) / n_lap
    gt = np.tile(np.eye(4), (3 * n_lap, 1, 1))
    gt[:, 0, 3], gt[:, 1, 3] = 2.0 * np.cos(th), 2.0 * np.sin(th)
    gt[:, :3, :3] = so3_exp(np.stack([np.zeros_like(th), np.zeros_like(th), th], 1))
    g = PoseGraph()
    for lap in range(3):
        frame = np.eye(4)
        if lap:
            axis = rng.normal(size=3)
            frame[:3, :3] = so3_exp((2.5 * axis / np.linalg.norm(axis))[None])[0]
            frame[:3, 3] = rng.uniform(-5, 5, 3)
        base = lap * n_lap
        g.add_node(base, gt[0] if lap == 0 else frame, fixed=(lap == 0))
        T = g.pose(base)
        for k in range(base + 1, base + n_lap):
            Z = _noisy(np.linalg.inv(gt[k - 1]) @ gt[k], rng, 0.003, 0.1)
            T = T @ Z
            g.add_node(k, T)
            g.add_odometry(k - 1, k, Z, INFO)
    ids = []
    for lap_a, lap_b, count in ((0, 1, 5), (1, 2, 3)):
        for i in range(0, n_lap, n_lap // count)[:count]:
            a, b = lap_a * n_lap + i, lap_b * n_lap + i
            ids.append(g.add_loop(a, b, _noisy(np.linalg.inv(gt[a]) @ gt[b], rng, 0.002, 0.05), INFO))

    def rmse(res) -> float:
        est = np.stack([res.poses[k][:3, 3] for k in range(3 * n_lap)])
        return float(np.sqrt(np.mean(np.sum((est - gt[:, :3, 3]) ** 2, axis=1))))

    # With a single iteration the result is about the rigid pre-alignment of the chains: it
    # must already be right (lap 3 is placed relative to lap 2 after lap 2 was moved).
    one = PoseGraphParams(max_iterations=1, warmup_iterations=1, inner_iterations=1, gnc_max_steps=1)
    assert rmse(g.optimise(one, apply=False)) < 0.3
    res = g.optimise()
    assert len(res.components) == 1 and res.reference_nodes == [0]
    assert set(res.accepted_loops) == set(ids)
    assert rmse(res) < 0.1


def test_single_bridging_loop_is_not_trusted():
    _, g, loops, _ = _two_chains(np.eye(4))
    a, b, T = loops[0]
    lid = g.add_loop(a, b, T, INFO)
    res = g.optimise(PoseGraphParams(min_bridge_loops=2))
    assert res.rejected_loops == [lid]
    assert "min_bridge_loops" in res.rejected_reasons[lid]
    assert len(res.components) == 2
    res1 = g.optimise(PoseGraphParams(min_bridge_loops=1))
    assert res1.accepted_loops == [lid] and len(res1.components) == 1


def test_the_same_bridging_loop_twice_is_one_vote():
    """Two copies of one loop (or two measurements between the same two fragments) are not two
    independent loops agreeing: they counted as two, and a single wrong bridge passed
    ``min_bridge_loops=2`` (the cloud-algorithms review: a 5-node chain moved by 5 m)."""
    _, g, loops, _ = _two_chains(np.eye(4))
    a, b, T = loops[0]
    ids = [g.add_loop(a, b, T, INFO), g.add_loop(b, a, np.linalg.inv(T), INFO)]
    res = g.optimise(PoseGraphParams(min_bridge_loops=2))
    assert sorted(res.rejected_loops) == sorted(ids) and len(res.components) == 2
    a2, b2, T2 = loops[1]
    ids.append(g.add_loop(a2, b2, T2, INFO))  # a second, distinct pair that agrees
    res2 = g.optimise(PoseGraphParams(min_bridge_loops=2))
    assert sorted(res2.accepted_loops) == sorted(ids) and len(res2.components) == 1


def test_copies_of_a_wrong_bridge_do_not_outrank_distinct_agreeing_loops():
    """Three copies of one wrong loop (three loops, one vote) against two good loops between
    distinct pairs (two votes): the set was picked by its loop count, then fell short of
    min_bridge_loops=2 on votes, and every loop of the pair was dropped, the good ones too (the
    session's diff review)."""
    _, g, loops, _ = _two_chains(np.eye(4))
    good = [g.add_loop(a, b, T, INFO) for a, b, T in loops[:2]]
    wrong_T = np.eye(4)
    wrong_T[:3, 3] = [1.0, -1.0, 0.5]
    a, b, _ = loops[0]
    wrong = [g.add_loop(a + 3, b + 3, wrong_T, INFO) for _ in range(3)]
    res = g.optimise(PoseGraphParams(min_bridge_loops=2))
    assert len(res.components) == 1  # bridged (by the good pair's alignment)
    assert not any("min_bridge_loops" in why for why in res.rejected_reasons.values()), res.rejected_reasons
    assert len(good + wrong) == len(res.accepted_loops) + len(res.rejected_loops)


# ------------------------------------------------------------------------------ bad input
def test_bad_input_raises_clear_errors():
    g = PoseGraph()
    g.add_node("a", np.eye(4), fixed=True)
    g.add_node("b", np.eye(4))
    with pytest.raises(PoseGraphError, match="already exists"):
        g.add_node("a", np.eye(4))
    with pytest.raises(PoseGraphError, match="unknown node"):
        g.add_odometry("a", "zz")
    shear = np.eye(4)
    shear[0, 1] = 0.3
    with pytest.raises(PoseGraphError, match="rigid"):
        g.add_node("c", shear)
    with pytest.raises(PoseGraphError, match="4x4"):
        g.add_loop("a", "b", np.eye(3), INFO)
    asym = INFO.copy()
    asym[0, 3] = 5.0
    with pytest.raises(PoseGraphError, match="symmetric"):
        g.add_loop("a", "b", np.eye(4), asym)
    with pytest.raises(PoseGraphError, match="semi-definite"):
        g.add_loop("a", "b", np.eye(4), -INFO)
    with pytest.raises(PoseGraphError, match="itself"):
        g.add_loop("a", "a", np.eye(4), INFO)
    with pytest.raises(PoseGraphError, match="no loop"):
        g.remove_loop(42)
    with pytest.raises(PoseGraphError):
        information_from_points(np.zeros((0, 3)))
    with pytest.raises(ValueError):
        PoseGraphParams(robust_scale_m=-1.0)
