"""Offloading frames to the cloud, and switching placement live without losing or duplicating
frames: the real services as processes on loopback (see test_faults for the bench)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evaluation import ate, read_tum_trajectory
from tests.test_faults import FRAMES, Bench, _check_complete, scene  # noqa: F401  (fixture)

pytestmark = pytest.mark.integration


def _ate(bench: Bench, scene_dir: Path) -> float:
    ts, T = read_tum_trajectory(bench.settings.cloud.output_dir / "trajectory.txt")
    tg, G = read_tum_trajectory(scene_dir / "groundtruth.txt")
    return ate(ts, T, tg, G).ate_rmse_m


def test_everything_offloaded_to_the_cloud(scene: Path, tmp_path: Path) -> None:  # noqa: F811
    bench = Bench(scene, tmp_path)
    bench.settings.scheduler.fixed_placement = "cloud"
    try:
        bench.start()
        final = bench.wait_finished()
        st = bench.statuses()
        # Until the first decision arrives (about a second) an edge fuses locally.
        offloaded = sum(st[e].stats["frames_offloaded"] for e in bench.edges)
        assert offloaded >= FRAMES // 2
        assert final.stats["frames_offloaded_received"] == offloaded
        _check_complete(bench, final)
        assert _ate(bench, scene) < 0.05
    finally:
        bench.close()


def test_live_switch_cloud_then_local(scene: Path, tmp_path: Path) -> None:  # noqa: F811
    """Start offloaded; the scheduler dies, the edges fall back to local fusion mid-sequence."""
    bench = Bench(scene, tmp_path)
    bench.settings.scheduler.fixed_placement = "cloud"
    bench.settings.edge.decision_timeout_s = 1.5
    try:
        bench.start()
        bench.wait(
            lambda st: all(e in st and st[e].stats.get("frames_offloaded", 0) >= 5 for e in bench.edges),
            60,
            "edges offloading",
        )
        bench.cluster.kill("scheduler")
        final = bench.wait_finished()
        st = bench.statuses()
        for e in bench.edges:
            s = st[e].stats
            assert s["placement_switches"] >= 2, s  # local -> cloud -> local
            assert 0 < s["frames_offloaded"] < FRAMES // 2
            assert s["fragments_local"] > 0 and s["fragments_remote"] > 0
            assert s["offload_errors"] == 0
        _check_complete(bench, final)  # every frame once, every fragment fused once
        assert _ate(bench, scene) < 0.05  # the pose chain carried across both switches
        T = read_tum_trajectory(bench.settings.cloud.output_dir / "trajectory.txt")[1]
        assert np.all(np.isfinite(T))
    finally:
        bench.close()


def test_live_switch_peer_then_local(scene: Path, tmp_path: Path) -> None:  # noqa: F811
    """edge0 offloads to edge1 (which fuses its own frames too and relays edge0's fragments);
    the scheduler dies, edge0 falls back to local mid-sequence: every frame once, in order."""
    bench = Bench(scene, tmp_path)
    bench.settings.scheduler.fixed_placement = "peer:edge1"
    bench.settings.edge.decision_timeout_s = 1.5
    try:
        bench.start()
        bench.wait(
            lambda st: "edge0" in st and st["edge0"].stats.get("frames_to_peer", 0) >= 5,
            60,
            "edge0 offloading to edge1",
        )
        bench.cluster.kill("scheduler")
        final = bench.wait_finished()
        st = bench.statuses()
        s0, s1 = st["edge0"].stats, st["edge1"].stats
        assert s0["placement_switches"] >= 2, s0  # local -> peer:edge1 -> local
        assert 0 < s0["frames_to_peer"] < FRAMES // 2 and s0["offload_errors"] == 0
        assert s0["fragments_local"] > 0 and s0["fragments_remote"] > 0
        assert s1["frames_to_peer"] == 0 and s1["peer_frames_served"] == s0["frames_to_peer"]
        assert s1["relayed_fragments"] > 0 and s1["relay_unacked"] == 0
        assert final.stats["frames_offloaded_received"] == 0  # nothing went to the cloud
        _check_complete(bench, final)  # every frame once, every fragment fused once
        assert _ate(bench, scene) < 0.05
    finally:
        bench.close()
