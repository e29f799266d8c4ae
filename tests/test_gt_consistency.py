"""The ground-truth consistency check: silent on exact poses, loud on drifted ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.common import BenchError
from bench.gt_consistency import run_gt_consistency
from edge_node.sources import open_source
from evaluation.gt_consistency import ConsistencyError, check_pair, gap_pairs, revisit_pairs, summarise


@pytest.fixture(scope="module")
def room():
    src = open_source("synthetic:room-noisy")
    _, T = src.ground_truth()
    pairs = revisit_pairs(T, 2, seed=1)
    frames = {k: src.frame(k) for p in pairs for k in p}
    return src.intrinsics.matrix(), T, pairs, frames


def test_revisit_pairs_come_back_to_the_same_place():
    src = open_source("synthetic:room-noisy")
    _, T = src.ground_truth()
    pairs = revisit_pairs(T, 10, min_gap=150, max_distance_m=0.3, max_angle_deg=15.0, seed=3)
    assert len(pairs) == 10
    for i, j in pairs:
        assert j - i >= 150
        T_i_j = np.linalg.inv(T[i]) @ T[j]
        assert np.linalg.norm(T_i_j[:3, 3]) <= 0.3
    # A sequence shorter than the gap has no revisits; bad counts are refused.
    assert revisit_pairs(T[:100], 5, min_gap=150) == []
    with pytest.raises(ConsistencyError):
        revisit_pairs(T, 0)
    with pytest.raises(ConsistencyError):
        revisit_pairs(T[:, :3], 5)


def test_gap_pairs_spread_over_the_sequence():
    assert gap_pairs(100, 19, 3) == [(0, 19), (40, 59), (80, 99)]
    assert gap_pairs(10, 19, 3) == []
    with pytest.raises(ConsistencyError):
        gap_pairs(100, 0, 3)


def test_exact_ground_truth_is_consistent_and_a_drift_is_caught(room):
    K, T, pairs, frames = room
    drift = np.eye(4)
    drift[:3, 3] = [0.03, -0.02, 0.02]  # 4.1 cm
    exact, drifted = [], []
    for i, j in pairs:
        exact.append(check_pair(frames[i].depth_m, frames[j].depth_m, K, T[i], T[j], i=i, j=j))
        drifted.append(check_pair(frames[i].depth_m, frames[j].depth_m, K, T[i], drift @ T[j], i=i, j=j))
    for c in exact:
        assert c.shift_m < 0.01
        assert c.fitness_icp <= c.fitness_gt + 0.03
    for c in drifted:
        assert 0.03 < c.shift_m < 0.05  # ICP undoes the drift
        assert c.fitness_icp > c.fitness_gt + 0.2
    assert summarise(exact)["icp_fits_better"] == 0
    assert summarise(drifted)["icp_fits_better"] == len(drifted)


def test_check_pair_refuses_bad_input(room):
    K, T, pairs, frames = room
    i, j = pairs[0]
    with pytest.raises(ConsistencyError, match="points"):
        check_pair(np.zeros((48, 64), np.float32), frames[j].depth_m, K, T[i], T[j])
    with pytest.raises(ConsistencyError, match="K must"):
        check_pair(frames[i].depth_m, frames[j].depth_m, np.eye(2), T[i], T[j])
    with pytest.raises(ConsistencyError, match="finite"):
        check_pair(frames[i].depth_m, frames[j].depth_m, K, T[i], np.full((4, 4), np.nan))
    assert summarise([])["pairs"] == 0


def test_bench_writes_every_kind_of_pair(tmp_path):
    out = tmp_path / "gc.json"
    res = run_gt_consistency("synthetic:room-noisy", out, pairs=2, quiet=True)
    data = json.loads(out.read_text())
    assert data == json.loads(json.dumps(res))
    assert set(data["kinds"]) == {"adjacent", "fragment", "revisit"}
    for v in data["kinds"].values():
        assert v["summary"]["pairs"] == 2 == len(v["pairs"])
        assert v["summary"]["icp_fits_better"] == 0  # exact synthetic poses
    with pytest.raises(BenchError):
        run_gt_consistency("synthetic:room-noisy", None, pairs=0, quiet=True)


def test_7scenes_ground_truth_disagrees_with_its_depth_at_revisits():
    """The finding docs/ARCHITECTURE.md builds on: 7-Scenes' KinectFusion poses put revisited
    places centimetres away from where their depth images fit (30 pairs: median 4.1 cm, 27 of
    30 fit better after ICP), while adjacent frames agree (2 of 30)."""
    from tests.datadir import require_sequence

    src = open_source(str(require_sequence()))
    _, T = src.ground_truth()
    K = src.intrinsics.matrix()
    revisit = [
        check_pair(src.frame(i).depth_m, src.frame(j).depth_m, K, T[i], T[j], i=i, j=j)
        for i, j in revisit_pairs(T, 8, min_gap=150, seed=0)
    ]
    adjacent = [
        check_pair(src.frame(i).depth_m, src.frame(j).depth_m, K, T[i], T[j], i=i, j=j)
        for i, j in gap_pairs(len(src), 1, 8)
    ]
    r, a = summarise(revisit), summarise(adjacent)
    assert r["shift_m_median"] > 0.02 and r["icp_fits_better"] >= 6
    assert a["shift_m_median"] < 0.01 and a["icp_fits_better"] <= 1
