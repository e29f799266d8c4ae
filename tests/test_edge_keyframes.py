"""Keyframe selection for fusion, tracking at reduced resolution, and recovery from a lost track."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge_node.odometry import (
    FrameToFrameTracker,
    TrackingParams,
    downscale_factor,
    downscale_rgbd,
    rotation_angle_deg,
    scale_intrinsics,
)
from edge_node.pipeline import EdgeParams, EdgePipeline, select_for_integration, view_overlap
from edge_node.sources import SyntheticConfig, SyntheticSource


@pytest.fixture(scope="module")
def room() -> SyntheticSource:
    # 160x120, 90 frames over a third of a lap: about 2 cm and 1.3 degrees a frame.
    return SyntheticSource(SyntheticConfig.from_preset("room", width=160, height=120, frames=90, laps=0.33))


def _rel(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T_a) @ T_b


def test_downscale_helpers() -> None:
    assert downscale_factor(640, 320) == 2
    assert downscale_factor(640, 160) == 4
    assert downscale_factor(320, 320) == 1
    assert downscale_factor(160, 320) == 1
    assert downscale_factor(640, 0) == 1
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    Ks = scale_intrinsics(K, 2)
    assert Ks[0, 0] == 262.5 and Ks[0, 2] == pytest.approx(159.5) and Ks[1, 2] == pytest.approx(119.5)
    c = np.zeros((480, 640, 3), np.uint8)
    d = np.arange(480 * 640, dtype=np.float32).reshape(480, 640)
    c2, d2 = downscale_rgbd(c, d, 2)
    assert c2.shape == (240, 320, 3) and d2.shape == (240, 320)
    assert d2[0, 0] == d[1, 1]  # a sample, never a mean across an edge


def test_select_for_integration_rules() -> None:
    p = EdgeParams(integrate_translation_m=0.03, integrate_rotation_deg=3.0, integrate_max_gap_frames=3)
    I4 = np.eye(4)
    assert select_for_integration(p, I4, None, 0, None)  # the first frame of a fragment
    small = np.eye(4)
    small[0, 3] = 0.01
    assert not select_for_integration(p, small, I4, 0, 0.99)
    far = np.eye(4)
    far[2, 3] = 0.05
    assert select_for_integration(p, far, I4, 0, 0.99)
    turn = np.eye(4)
    a = np.radians(4.0)
    turn[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    assert select_for_integration(p, turn, I4, 0, 0.99)
    assert select_for_integration(p, small, I4, 3, 0.99)  # too many skipped in a row
    assert select_for_integration(p, small, I4, 0, 0.5)  # half the view is new


def test_view_overlap_follows_the_motion(room: SyntheticSource) -> None:
    f0, f5, f60 = room.frame(0), room.frame(5), room.frame(60)
    K = room.intrinsics.matrix()
    same = view_overlap(f0.depth_m, K, np.eye(4), f0.depth_m, step_px=4)
    near = view_overlap(f5.depth_m, K, _rel(f0.T_world_cam_gt, f5.T_world_cam_gt), f0.depth_m, step_px=4)
    far = view_overlap(f60.depth_m, K, _rel(f0.T_world_cam_gt, f60.T_world_cam_gt), f0.depth_m, step_px=4)
    assert same > 0.98
    assert far < near < same
    away = np.eye(4)
    away[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned round: nothing in front is seen
    assert view_overlap(f0.depth_m, K, away, f0.depth_m) == 0.0


def test_pipeline_integrates_only_what_adds_information(room: SyntheticSource) -> None:
    frames = [room.frame(i) for i in range(30)]
    sel = EdgePipeline("e0", room.intrinsics, EdgeParams(fragment_frames=10, orb_features=0))
    for f in frames:
        sel.process(f)
    sel.finish()
    s = sel.stats
    assert s.frames == 30 and s.frames_lost == 0
    assert s.frames_integrated + s.frames_skipped == 30
    assert s.frames_skipped > 0 and s.frames_integrated >= 30 // (EdgeParams().integrate_max_gap_frames + 1)
    every = EdgeParams(fragment_frames=10, orb_features=0, integrate_max_gap_frames=0)
    allp = EdgePipeline("e1", room.intrinsics, every)
    for f in frames:
        allp.process(f)
    assert allp.stats.frames_integrated == 30 and allp.stats.frames_skipped == 0


def test_tracking_at_reduced_resolution_matches_full() -> None:
    src = SyntheticSource(SyntheticConfig.from_preset("room", width=320, height=240, frames=90, laps=0.33))
    frames = [src.frame(i) for i in range(0, 20)]
    K = src.intrinsics.matrix()
    half = FrameToFrameTracker(K, TrackingParams(track_width_px=160))
    for f in frames:
        r = half.track(f.color, f.depth_m)
        assert r.ok
    assert half.scale == 2
    T_gt = _rel(frames[0].T_world_cam_gt, frames[-1].T_world_cam_gt)
    err = _rel(T_gt, r.T_world_cam)
    # 40 cm of travel tracked at 160x120: measured 4.5 cm / 1.4 deg (1.4 cm / 0.4 deg at 320x240);
    # unscaled intrinsics or misaligned depth samples would be far off.
    assert np.linalg.norm(err[:3, 3]) < 0.07 and rotation_angle_deg(err) < 2.5


def test_recovers_after_lost_frames_and_a_jump(room: SyntheticSource) -> None:
    """Blank frames are lost (never fused); after them the camera has jumped 8 frames on."""
    K = room.intrinsics.matrix()
    pipe = EdgePipeline("e0", room.intrinsics, EdgeParams(fragment_frames=50, orb_features=0))
    T0 = room.frame(0).T_world_cam_gt
    for i in range(12):
        pipe.process(room.frame(i))
    integrated = pipe.stats.frames_integrated
    blank = room.frame(12)
    for j in range(3):  # depth and colour gone (a covered lens): cannot track
        pipe.process(
            dataclasses.replace(
                blank,
                index=12 + j,
                color=np.zeros_like(blank.color),
                depth_m=np.zeros_like(blank.depth_m),
            )
        )
    assert pipe.stats.frames_lost == 3 and pipe.stats.frames_integrated == integrated
    errs = []
    for i in range(30, 42):  # the camera moved on meanwhile (~35 cm): frames 15..29 never arrive
        f = room.frame(i)
        pipe.process(f)
        T_est = pipe.T_edge_cam_last
        err = _rel(_rel(T0, f.T_world_cam_gt), T_est)
        errs.append(np.linalg.norm(err[:3, 3]))
    st = pipe.stats
    assert st.frames_recovered >= 1
    assert st.frames_lost <= 4  # the blank frames, at most one more while relocalising
    # Relocalised onto the right pose (a wrong one would be off by the 35 cm jump), then the
    # usual frame-to-frame drift at 160x120 (measured 2.8 cm growing to 5.9 cm over 12 frames).
    assert errs[0] < 0.05 and max(errs) < 0.09, errs
    assert pipe.tracker.scale == 1  # 160 px wide input is tracked as it is
    del K


def test_fragments_close_by_motion_and_by_block_budget(room: SyntheticSource) -> None:
    frames = [room.frame(i) for i in range(16)]
    moving = EdgeParams(fragment_frames=1000, orb_features=0, fragment_max_translation_m=0.1)
    pipe = EdgePipeline("e0", room.intrinsics, moving)
    out = [frag for f in frames for frag in pipe.process(f)]
    assert pipe.stats.fragments_motion_closed >= 2 and len(out) == pipe.stats.fragments_motion_closed
    for frag in out:  # each closed once its camera had gone 10 cm (about 2 cm a frame here)
        assert np.linalg.norm(frag.T_frag_cam[-1][:3, 3]) < 0.1 + 0.05

    probe = EdgePipeline("p", room.intrinsics, EdgeParams(orb_features=0))
    probe.process(frames[0])
    one = probe.volume.block_count()
    fusion = EdgeParams().fusion.model_copy(update={"block_count": int(one * 1.3)})
    small = EdgeParams(fragment_frames=1000, orb_features=0, fusion=fusion, integrate_max_gap_frames=0)
    pipe = EdgePipeline("e1", room.intrinsics, small)
    out = [frag for f in frames for frag in pipe.process(f)]
    last = pipe.finish()
    assert pipe.stats.fragments_budget_closed >= 1 and len(out) >= 1 and last is not None
    idx = np.concatenate([f.frame_indices for f in [*out, last]])
    assert idx.tolist() == list(range(16))  # every frame in exactly one fragment
    assert all(len(f.block_keys) <= fusion.block_count for f in out)


def test_fragments_close_to_fit_the_payload_limit(room: SyntheticSource) -> None:
    """With a payload limit a fragment's block budget is cut to what fits in it at worst, so a
    long fragment closes early (every frame kept, in one fragment each) and each one encodes
    under the limit; a limit that fits no block is refused when the pipeline is made."""
    from edge_node.pipeline import block_wire_bytes, fragment_block_budget
    from proto import Limits, encode

    frames = [room.frame(i) for i in range(16)]
    params = EdgeParams(fragment_frames=1000, orb_features=0, integrate_max_gap_frames=0)
    probe = EdgePipeline("p", room.intrinsics, params)
    probe.process(frames[0])
    one = probe.volume.block_count()
    limit = int((64 * 1024 + 1000 * 144 + int(one * 1.3) * block_wire_bytes(16)) / 0.99) + 1000
    budget = fragment_block_budget(params, limit)
    assert one < budget < 1.4 * one
    assert probe.fusion_params.block_count == params.fusion.block_count  # no limit given: as configured
    pipe = EdgePipeline("e1", room.intrinsics, params, max_fragment_bytes=limit)
    assert pipe.fusion_params.block_count == budget
    out = [frag for f in frames for frag in pipe.process(f)]
    last = pipe.finish()
    assert pipe.stats.fragments_budget_closed >= 1 and last is not None
    idx = np.concatenate([f.frame_indices for f in [*out, last]])
    assert idx.tolist() == list(range(16))
    for frag in [*out, last]:
        assert len(frag.block_keys) <= budget
        assert len(encode(frag, limits=Limits(max_payload_bytes=limit))) <= limit
    with pytest.raises(ValueError, match="no room for a voxel block"):
        EdgePipeline("e2", room.intrinsics, params, max_fragment_bytes=200_000)


def test_tsdf_step_error_is_bounded() -> None:
    from edge_node.pipeline import step_tsdf

    q = np.arange(-127, 128, dtype=np.int16).astype(np.int8)
    for step in (1, 2, 3, 4, 8):
        s = step_tsdf(q, step)
        assert s.dtype == np.int8
        err = np.abs(s.astype(np.int16) - q.astype(np.int16))
        assert err.max() <= step / 2 + 1e-9, step  # in units of sdf_trunc_m / 127
        assert s[0] == -127 and s[-1] == 127  # the free-space and far-side plateaus stay exact
        assert np.all(
            np.sign(s[np.abs(q.astype(np.int16)) > step]) == np.sign(q[np.abs(q.astype(np.int16)) > step])
        )
    assert len(np.unique(step_tsdf(q, 4))) <= 65


def test_fragments_closed_in_the_background_come_out_in_order_and_are_timed(room: SyntheticSource) -> None:
    """A fragment closed on the worker thread comes out of the same ``process`` call, in
    sequence, covering every frame once; its CPU time is counted apart (the caller's thread
    time does not include it, and the energy model adds it)."""
    pipe = EdgePipeline("e0", room.intrinsics, EdgeParams(fragment_frames=8, orb_features=0))
    out = []
    for i in range(8):
        out += pipe.process(room.frame(i))
    assert out == [] and pipe.stats.background_cpu_s == 0.0
    for i in range(8, 24):
        out += pipe.process(room.frame(i))
    assert [f.seq for f in out] == [0, 1] and pipe.stats.background_cpu_s > 0.0
    last = pipe.finish()
    assert last is not None and last.seq == 2
    frames = np.concatenate([f.frame_indices for f in [*out, last]])
    np.testing.assert_array_equal(frames, np.arange(24))
    assert all(f.block_keys.shape[0] > 0 for f in [*out, last])


@pytest.mark.parametrize("timed", [True, False])
def test_motion_model_counts_the_frames_dropped_between_tracked_ones(
    room: SyntheticSource, timed: bool
) -> None:
    """A real-time edge that falls behind drops frames at irregular gaps: the constant-velocity
    prediction must span the camera frames between two tracked ones, not one call. Run without
    the indices (``timed`` False: one step per call, as before) the same frames end far off."""
    K = room.intrinsics.matrix()
    tracker = FrameToFrameTracker(K, TrackingParams())
    gaps = [1, 1, 1, 9, 1, 1, 12, 1, 2, 10, 1, 1, 14, 1, 1, 8, 1]  # 2 cm, 1.3 degrees a frame
    kept = np.cumsum([0, *gaps])
    T0 = room.frame(0).T_world_cam_gt
    errs = []
    for i in kept:
        f = room.frame(int(i))
        r = tracker.track(f.color, f.depth_m, f.index if timed else None)
        errs.append(np.linalg.norm(_rel(_rel(T0, f.T_world_cam_gt), r.T_world_cam)[:3, 3]))
    # Measured over these 18 frames (1.3 m of travel): 2.0 cm at most, none lost; without the
    # indices 32 cm and one lost (a guess 10 frames short converges to a wrong minimum).
    if timed:
        assert max(errs) < 0.05 and tracker.lost == 0
    else:
        assert max(errs) > 0.10


def test_a_track_starts_at_the_first_frame_with_depth(room: SyntheticSource) -> None:
    """Frames 0-2 without depth (a sensor warming up, a lens cap): the first became the tracker's
    only reference and keyframe, and every later frame was lost against it, good depth or not
    (the edge review: 29 of 30 frames lost, an empty mesh, exit 0). Now those frames are lost
    (and counted as having no depth), and the track starts at frame 3. The same after a
    hand-over (``reset``) on a frame with no depth."""
    pipe = EdgePipeline("e0", room.intrinsics, EdgeParams(fragment_frames=50, orb_features=0))
    for i in range(3):
        f = room.frame(i)
        pipe.process(dataclasses.replace(f, depth_m=np.zeros_like(f.depth_m)))
    for i in range(3, 20):
        pipe.process(room.frame(i))
    st = pipe.stats
    assert st.frames_lost == 3 and st.frames_no_depth == 3 and st.frames_integrated >= 3
    T3 = room.frame(3).T_world_cam_gt
    err = _rel(_rel(T3, room.frame(19).T_world_cam_gt), pipe.T_edge_cam_last)
    assert np.linalg.norm(err[:3, 3]) < 0.07, err  # tracked from frame 3 on (lost: stays at I)

    tr = FrameToFrameTracker(room.intrinsics.matrix(), TrackingParams())
    f5 = room.frame(5)
    T5 = f5.T_world_cam_gt
    tr.reset(f5.color, np.zeros_like(f5.depth_m), T5, index=5)
    results = [tr.track(room.frame(i).color, room.frame(i).depth_m, index=i) for i in range(6, 12)]
    assert all(r.ok for r in results)
    err = _rel(_rel(T5, room.frame(11).T_world_cam_gt), np.linalg.inv(T5) @ results[-1].T_world_cam)
    assert np.linalg.norm(err[:3, 3]) < 0.07, err
