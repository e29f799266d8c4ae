"""The cloud's fusion core without the network: joining edges, loop closure, pose-graph repair."""

from __future__ import annotations

import threading
from itertools import zip_longest

import numpy as np
import pytest

from cloud_node.fusion import CloudFusion, CloudParams, EdgeMap, TrainJob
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
    # Whole fragments, no edge-cache references: these tests cut the sequence into edges and
    # renumber it, and a reference names the sending edge's own earlier fragment by number (the
    # second lap renders the first exactly, so it would reference it).
    pipe = EdgePipeline("edge0", src.intrinsics, EdgeParams(fragment_frames=10, cache_send_references=False))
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


def _add_as_the_service_does(cf: CloudFusion, f: Fragment) -> None:
    """add_fragment with ``defer_verification``, then the place vocabulary's training once it is
    due (the service learns it on its worker thread, between fragments)."""
    cf.add_fragment(f)
    if (job := cf.plan_train()) is not None:
        cf.apply_train(cf.compute_train(job))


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


def test_deferred_verification_keeps_the_fast_path_free_and_catches_up(two_laps) -> None:
    """With ``defer_verification`` (the service's mode) adding a fragment verifies nothing: its
    candidates queue; verifying them behind (compute_job, then apply_job) repairs the drift as
    inline verification does."""
    frags, ts_gt, G = two_laps
    bad = _drifted(frags, 0.6)
    inline = _run(bad, loop_closure=True)
    cf = CloudFusion(CloudParams(loop_closure=True))
    cf.defer_verification = True
    for f in bad:
        _add_as_the_service_does(cf, f)
    queued = cf.verify_backlog
    assert queued > 0 and cf.verify_seconds == 0.0 and not cf.loops
    assert cf.fragments_fused_world == len(bad)  # in the world model before any verification
    assert len(cf.take_newly_fused()) == len(bad) and cf.take_newly_fused() == []
    while (job := cf.pop_job()) is not None:
        cf.apply_job(cf.compute_job(job))  # (the service computes on a worker thread)
    assert len(cf.loops) == queued and cf.verify_seconds > 0
    cf.optimise()
    st = cf.stats()["loop_closures"]
    assert st["accepted"] >= 2 and st["queued"] == 0, st
    ate_deferred = ate(*cf.trajectory()[:2], ts_gt, G).ate_rmse_m
    ate_inline = ate(*inline.trajectory()[:2], ts_gt, G).ate_rmse_m
    assert ate_deferred < 0.05 and ate_deferred < ate_inline + 0.01, (ate_deferred, ate_inline)


def test_shedding_queued_candidates_drops_the_oldest_and_repeats_are_skipped(two_laps) -> None:
    frags, _, _ = two_laps
    cf = CloudFusion()
    cf.defer_verification = True
    for f in frags:
        _add_as_the_service_does(cf, f)
    queued = cf.verify_backlog
    newest = list(cf._jobs)[-3:]
    assert cf.shed_jobs(3) == queued - 3 and cf.verify_backlog == 3
    assert list(cf._jobs) == newest and cf.stats()["loop_closures"]["shed"] == queued - 3
    # A pair queued (or verified) once is not queued again when it comes up a second time.
    job = newest[0]
    before = cf.loops_skipped_repeat
    cf._submit(type(job)(job.kind, job.b, job.a, job.score))
    assert cf.verify_backlog == 3 and cf.loops_skipped_repeat == before + 1
    with pytest.raises(ValueError, match="not computed"):
        cf.apply_job(type(job)(job.kind, job.a, job.b, job.score))
    assert cf.drain_jobs() == 3 and cf.verify_backlog == 0 and len(cf.loops) == 3


def test_refusing_within_a_budget_defers_the_rest_and_catches_up(two_laps) -> None:
    """A tiny re-fuse budget leaves moved fragments waiting; draining them gives the same map."""
    frags, _, _ = two_laps
    bad = _drifted(frags, 0.6)
    now = _run(bad, loop_closure=True)
    later = CloudFusion(CloudParams(loop_closure=True))
    deferred = 0
    for f in bad:
        later.add_fragment(f)
        later.try_join()
        info = later.optimise(refuse_budget_s=1e-9)
        if info is not None:
            assert info["refused_fragments"] <= 1, info
            deferred = max(deferred, info["refuse_deferred"])
    assert deferred > 0 and later.refuse_backlog > 0
    rebuilt = later.refuse_backlog > 0.5 * later.world_fragment_count()
    later.refuse_pending(None)
    assert later.refuse_backlog == 0
    assert later.rebuilds == int(rebuilt)
    np.testing.assert_allclose(later.trajectory()[1], now.trajectory()[1], atol=1e-9)
    n_now, n_later = len(now.mesh().vertices), len(later.mesh().vertices)
    assert abs(n_later - n_now) <= 0.02 * n_now, (n_later, n_now)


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


def _laps_as_two_edges(frags: list) -> tuple[list, list]:
    """The first lap as edge ``a``, the second as edge ``b`` in its own frame (no prior)."""
    half = len(frags) // 2
    T0 = frags[half].T_edge_frag
    lap1 = [f.model_copy(update={"edge_id": "a"}) for f in frags[:half]]
    lap2 = [
        f.model_copy(
            update={"edge_id": "b", "seq": f.seq - half, "T_edge_frag": np.linalg.inv(T0) @ f.T_edge_frag}
        )
        for f in frags[half:]
    ]
    return lap1, lap2


def _deferred_joining_by_loop_only() -> CloudFusion:
    """A cloud in the service's mode whose edges can join through a loop closure only."""
    params = CloudParams()
    params.registration.min_fitness = 1.0  # no map registration can pass
    cf = CloudFusion(params)
    cf.defer_verification = True
    return cf


def test_edge_joins_through_a_loop_closure_when_map_registration_fails(two_laps) -> None:
    """Map-to-map registration made impossible: a verified fragment pair still joins the edge."""
    frags, ts_gt, G = two_laps
    lap1, lap2 = _laps_as_two_edges(frags)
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


def test_deferred_join_fuses_the_edge_map_a_fragment_at_a_time(two_laps) -> None:
    """In the service's mode a join verified behind the fast path queues the joined edge's
    fragments for the world one at a time (the fast path never fuses a whole map at once)."""
    frags, ts_gt, G = two_laps
    lap1, lap2 = _laps_as_two_edges(frags)
    cf = _deferred_joining_by_loop_only()
    for f in lap1 + lap2:
        _add_as_the_service_does(cf, f)
    assert not cf.edges["b"].joined and cf.fragments_fused_world == len(lap1)
    while not cf.edges["b"].joined and (job := cf.pop_job("join")) is not None:
        cf.apply_job(cf.compute_job(job))
    assert cf.edges["b"].joined
    # The anchor fragment is in the world at once, the rest wait; the trajectory has them all.
    assert cf.fragments_fused_world == len(lap1) + 1 and cf.join_backlog == len(lap2) - 1
    assert len(cf.trajectory()[0]) == 120
    # Join candidates verified while their fragment still waits for the world are kept (their
    # pair is marked tried, so a dropped verdict would be lost) and become loops once it is in.
    while (job := cf.pop_job("join")) is not None:
        cf.apply_job(cf.compute_job(job))
    parked = [(j.a, j.b) for j in cf._parked]
    assert parked, "some verdicts must have waited for their fragment"
    assert cf.fuse_joined_pending(1) == 1 and cf.join_backlog == len(lap2) - 2
    cf.drain_jobs()
    assert cf.join_backlog == 0 and cf.verify_backlog == 0 and not cf._parked
    logged = {(tuple(lc["a"]), tuple(lc["b"])) for lc in cf.loops}
    assert set(parked) <= logged
    assert cf.fragments_fused_world == len(frags)
    cf.optimise()
    cf.refuse_pending(None)
    ts, T, ids = cf.trajectory()
    assert set(ids) == {"a", "b"} and len(ts) == 120
    assert ate(ts, T, ts_gt, G).ate_rmse_m < 0.05


def test_deferred_training_leaves_the_fusion_thread_and_candidates_follow_it(two_laps) -> None:
    """In the service's mode the fragment that brings enough descriptors does not learn the
    place vocabulary itself: a job does, one at a time, on another thread; once it is installed
    the fragments that waited are indexed and queue their loop and join candidates, and the
    second edge still joins through one."""
    frags, ts_gt, G = two_laps
    lap1, lap2 = _laps_as_two_edges(frags)
    cf = _deferred_joining_by_loop_only()
    for f in lap1 + lap2:
        cf.add_fragment(f)
    assert cf.place.training_due and not cf.place.trained and cf.verify_backlog == 0
    job = cf.plan_train()
    assert job is not None and cf.plan_train() is None  # one out at a time
    worker = threading.Thread(target=cf.compute_train, args=(job,))
    worker.start()
    worker.join()
    assert job.vocabulary is not None and job.seconds > 0
    n = cf.apply_train(job)
    assert cf.place.trained and n == len(cf.place) > len(frags) // 2
    assert {j.kind for j in cf._jobs} == {"loop", "join"}
    cf.drain_jobs()
    assert cf.edges["b"].joined and cf.fragments_fused_world == len(frags)
    cf.optimise()
    cf.refuse_pending(None)
    ts, T, ids = cf.trajectory()
    assert set(ids) == {"a", "b"} and ate(ts, T, ts_gt, G).ate_rmse_m < 0.05


def test_a_failed_deferred_training_is_tried_again_with_more_descriptors(two_laps) -> None:
    """A training that fails (too few distinct descriptors) leaves the index untrained and
    fusion going; it is planned again once twice as many descriptors wait."""
    frags, _, _ = two_laps
    cf = CloudFusion()
    cf.defer_verification = True
    job = cf.compute_train(TrainJob(np.zeros((50, 32), np.uint8), 5))  # one distinct descriptor
    assert job.vocabulary is None and "distinct" in (job.error or "")
    assert cf.apply_train(job) == 0 and not cf.place.trained and cf.place.defer_training
    cf._train_retry_at = 10**9  # as if the failed set had been huge: no retry yet
    for f in frags:
        cf.add_fragment(f)
    assert cf.fragments_fused_world == len(frags) and cf.place.training_due and cf.plan_train() is None
    cf._train_retry_at = cf.place.pending_descriptors
    assert (again := cf.plan_train()) is not None
    assert cf.apply_train(cf.compute_train(again)) > 0 and cf.place.trained


def test_grids_made_ahead_are_taken_by_new_maps_and_only_when_their_voxels_match(two_laps) -> None:
    """prepare_grid makes the next new map's grid ahead, roomy (``initial_blocks``): the world
    takes it, then a new edge's own map takes the next; one made for other voxels is not used."""
    frags, _, _ = two_laps
    lap1, lap2 = _laps_as_two_edges(frags)
    f0 = lap1[0]
    grid = (f0.voxel_size_m, f0.block_resolution, f0.sdf_trunc_m)
    cf = CloudFusion()
    assert cf.prepare_grid(grid, initial_blocks=2048) and not cf.prepare_grid(grid, 2048)  # one ahead
    spare = cf._spare
    cf.add_fragment(lap1[0])
    assert cf.world is spare and cf.world.block_capacity() >= 2048 and cf._spare is None
    assert cf.prepare_grid(initial_blocks=3000)  # the world's voxels from now on
    spare = cf._spare
    cf.add_fragment(lap2[0])
    assert not cf.edges["b"].joined and cf.edges["b"].local is spare
    assert spare.block_capacity() >= 3000 and spare.block_count() > 0

    other = CloudFusion()
    assert other.prepare_grid((f0.voxel_size_m * 2, f0.block_resolution, f0.sdf_trunc_m * 2), 2048)
    other.add_fragment(lap1[0])
    assert other.world is not None and other.world.voxel_size_m == pytest.approx(f0.voxel_size_m)
    assert other.world.block_capacity() < 2048 and other._spare is None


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


def _chain_fragments(n_frag: int, n: int, drift_scale: float, drift_yaw_deg: float, yaw_deg: float = 1.0):
    """GT poses along x (1 cm a frame, turning ``yaw_deg`` a frame) and an edge chain that over-steps
    by ``drift_scale`` and over-turns by ``drift_yaw_deg`` a frame, cut into ``n``-frame fragments."""
    gt, chain = [np.eye(4)], [np.eye(4)]
    for _ in range(n_frag * n - 1):
        step = _rot_z(yaw_deg)
        step[0, 3] = 0.01
        bad = _rot_z(yaw_deg + drift_yaw_deg)
        bad[0, 3] = 0.01 * (1.0 + drift_scale)
        gt.append(gt[-1] @ step)
        chain.append(chain[-1] @ bad)
    frags = []
    for k in range(n_frag):
        T_edge_frag = chain[k * n]
        T_frag_cam = np.stack([np.linalg.inv(T_edge_frag) @ chain[i] for i in range(k * n, (k + 1) * n)])
        frags.append((T_edge_frag, T_frag_cam, gt[k * n]))  # the last: a perfect pose graph's answer
    return np.stack(gt), frags


def test_interpolated_trajectory_removes_drift_inside_fragments() -> None:
    """Fragments placed at their true anchors still carry the edge's drift between anchors;
    blending the corrections towards the next fragment's removes it (exactly for scale drift on
    a straight path), and the last fragment of a stream, with no successor, stays rigid."""
    from cloud_node.fusion import FragmentRecord, interpolate_corrections

    n = 10
    gt, frags = _chain_fragments(3, n, drift_scale=0.1, drift_yaw_deg=0.0, yaw_deg=0.0)
    (Ta, Fa, Wa), (Tb, _, Wb) = frags[0], frags[1]
    rigid = Wa @ Fa
    blended = interpolate_corrections(Wa, Ta, Fa, Wb, Tb)
    assert np.abs(rigid[:, :3, 3] - gt[:n, :3, 3]).max() > 0.005  # 9 frames × 1 mm of drift
    np.testing.assert_allclose(blended[:, :3, 3], gt[:n, :3, 3], atol=1e-9)
    np.testing.assert_allclose(blended[0], rigid[0], atol=1e-12)  # the anchor is not moved

    gt, frags = _chain_fragments(3, n, drift_scale=0.05, drift_yaw_deg=0.2)
    cf = CloudFusion(CloudParams(loop_closure=False, trajectory_interpolation=True))
    em = cf.edges["e"] = EdgeMap("e", T_world_edge=np.eye(4))
    for k, (T_edge_frag, T_frag_cam, T_world_frag) in enumerate(frags):
        em.fragments[k] = FragmentRecord(
            edge_id="e",
            seq=k,
            quantised=None,  # trajectory() reads poses only
            grid=(0.02, 16, 0.08),
            T_edge_frag=T_edge_frag,
            frame_indices=np.arange(k * n, (k + 1) * n),
            timestamps_s=np.arange(k * n, (k + 1) * n) / 30.0,
            T_frag_cam=T_frag_cam,
            received_unix_s=0.0,
            T_world_frag=T_world_frag,
        )
    _, T_interp, _ = cf.trajectory()
    cf.params.trajectory_interpolation = False
    _, T_rigid, _ = cf.trajectory()
    err_i = np.linalg.norm(T_interp[:, :3, 3] - gt[:, :3, 3], axis=1)
    err_r = np.linalg.norm(T_rigid[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err_i[: 2 * n].max() < 0.25 * err_r[: 2 * n].max(), (err_i.max(), err_r.max())
    np.testing.assert_allclose(T_interp[2 * n :], T_rigid[2 * n :])  # no successor: rigid
