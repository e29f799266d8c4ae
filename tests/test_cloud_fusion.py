"""The cloud's fusion core without the network: joining edges, loop closure, pose-graph repair."""

from __future__ import annotations

from itertools import zip_longest

import numpy as np
import pytest

from cloud_node.fusion import CloudFusion, CloudParams, EdgeMap
from edge_node.pipeline import EdgeParams, EdgePipeline
from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from evaluation import ate
from proto import Fragment


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


@pytest.fixture(scope="module")
def two_laps() -> tuple[list[Fragment], np.ndarray, np.ndarray]:
    """One edge circling the room twice (160x120, 120 frames, 10-frame fragments)."""
    src = SyntheticSource(SyntheticConfig.from_preset("room", frames=120, laps=2.0, width=160, height=120))
    pipe = EdgePipeline("edge0", src.intrinsics, EdgeParams(fragment_frames=10))
    frags: list[Fragment] = []
    for f in src:
        frags += pipe.process(f)
    frags.append(pipe.finish())
    ts, G = src.ground_truth()
    return frags, ts, G


def _drifted(frags: list[Fragment], deg_per_fragment: float) -> list[Fragment]:
    """Odometry drift: every fragment's pose turned a little further about the edge's origin."""
    out = []
    for f in frags:
        T = _rot_z(deg_per_fragment * f.seq) @ f.T_edge_frag
        out.append(f.model_copy(update={"T_edge_frag": T}))
    return out


def _run(frags: list[Fragment], loop_closure: bool) -> CloudFusion:
    cf = CloudFusion(CloudParams(loop_closure=loop_closure))
    for f in frags:
        cf.add_fragment(f)
        cf.try_join()
        cf.optimise()
    return cf


def test_loop_closure_repairs_drift(two_laps) -> None:
    frags, ts_gt, G = two_laps
    bad = _drifted(frags, 0.6)
    without = _run(bad, loop_closure=False)
    with_lc = _run(bad, loop_closure=True)
    ate_without = ate(*without.trajectory()[:2], ts_gt, G).ate_rmse_m
    ate_with = ate(*with_lc.trajectory()[:2], ts_gt, G).ate_rmse_m
    st = with_lc.stats()
    assert st["loop_closures"]["accepted"] >= 2, st["loop_closures"]
    assert st["optimisations"]["count"] >= 1
    assert st["optimisations"]["refused_fragments"] >= 1  # moved fragments were re-fused
    assert ate_with < 0.5 * ate_without, (ate_with, ate_without)
    assert ate_with < 0.05


def test_load_shedding_verifies_fewer_loop_candidates_and_counts_the_rest(two_laps) -> None:
    """With ``loop_candidates_now`` lowered (a deep inbox) fewer candidates are verified."""
    frags, _, _ = two_laps
    full, shed = CloudFusion(), CloudFusion()
    shed.loop_candidates_now = 0
    for f in frags:
        full.add_fragment(f)
        shed.add_fragment(f)
    fs, ss = full.stats()["loop_closures"], shed.stats()["loop_closures"]
    assert fs["shed"] == 0 and fs["candidates"] > 0, fs
    assert ss["candidates"] == 0 and ss["shed"] >= fs["candidates"], ss
    assert shed.fragments_fused_world == full.fragments_fused_world == len(frags)


def test_two_edges_join_with_no_prior(two_laps) -> None:
    """Each lap as its own edge, the second in a frame of its own: registration joins them."""
    frags, ts_gt, G = two_laps
    half = len(frags) // 2
    lap1 = [f.model_copy(update={"edge_id": "a"}) for f in frags[:half]]
    lap2 = []
    T0 = frags[half].T_edge_frag
    for f in frags[half:]:
        lap2.append(
            f.model_copy(
                update={"edge_id": "b", "seq": f.seq - half, "T_edge_frag": np.linalg.inv(T0) @ f.T_edge_frag}
            )
        )
    lap2[-1] = lap2[-1].model_copy(update={"final": True, "frames_total": 60})
    cf = CloudFusion()
    for pair in zip_longest(lap1, lap2):
        for f in pair:
            if f is not None:
                cf.add_fragment(f)
        cf.try_join()
        cf.optimise()
    assert cf.edges["a"].joined and cf.edges["b"].joined
    ts, T, ids = cf.trajectory()
    assert set(ids) == {"a", "b"} and len(ts) == 120
    assert ate(ts, T, ts_gt, G).ate_rmse_m < 0.05


def test_edge_joins_through_a_loop_closure_when_map_registration_fails(two_laps) -> None:
    """Map-to-map registration made impossible: a verified fragment pair still joins the edge."""
    frags, ts_gt, G = two_laps
    half = len(frags) // 2
    T0 = frags[half].T_edge_frag
    lap1 = [f.model_copy(update={"edge_id": "a"}) for f in frags[:half]]
    lap2 = [
        f.model_copy(
            update={"edge_id": "b", "seq": f.seq - half, "T_edge_frag": np.linalg.inv(T0) @ f.T_edge_frag}
        )
        for f in frags[half:]
    ]
    params = CloudParams()
    params.registration.min_fitness = 1.0  # no map registration can pass
    cf = CloudFusion(params)
    for pair in zip_longest(lap1, lap2):
        for f in pair:
            if f is not None:
                cf.add_fragment(f)
        cf.try_join()
        cf.optimise()
    assert cf.edges["b"].joined
    assert any(j.success and j.result.reason.startswith("loop closure") for j in cf.joins)
    assert any(lc.get("join") and lc["verified"] for lc in cf.loops)
    ts, T, ids = cf.trajectory()
    assert set(ids) == {"a", "b"} and len(ts) == 120
    assert ate(ts, T, ts_gt, G).ate_rmse_m < 0.05


def test_join_retries_back_off_geometrically() -> None:
    cf = CloudFusion(CloudParams(join_retry_growth=0.5))
    em = EdgeMap("b")
    assert cf._should_try(em, (1, 1), complete=False)  # never tried
    em.last_attempt = (2, 2)
    assert not cf._should_try(em, (2, 2), complete=False)  # nothing new
    assert not cf._should_try(em, (3, 2), complete=False)  # 25% growth < 50%
    assert cf._should_try(em, (3, 3), complete=False)  # 50%
    assert cf._should_try(em, (2, 3), complete=True)  # every edge complete: one more try
    em.final_attempted = True
    assert not cf._should_try(em, (2, 3), complete=True)
