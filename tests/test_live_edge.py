"""Live sources in the edge service: a recording replayed like a camera (``replay:PATH@RATE``).

The edge reads the stream as it comes, does not pace it itself, and counts the frames the source
dropped while the edge was busy (``frames_dropped_source``); every frame is either processed or
dropped by the source, the stream's end reaches the cloud, and the run is scored against the
recording's ground truth. A device (``camera:N``) is refused by ``edgerecon run`` with a line
that says where it runs instead.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from edge_node.sources import SourceError
from edge_node.sources.live import is_live_spec, replay_recording
from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from services.config import Settings
from services.orchestrator import free_port, recording_of, run_local


def test_live_specs_and_the_recording_a_run_reads(tmp_path: Path) -> None:
    assert is_live_spec("camera:0") and is_live_spec("realsense") and is_live_spec("replay:/x@2")
    assert not is_live_spec("synthetic") and not is_live_spec(str(tmp_path))
    assert replay_recording("replay:/data/scene@2.5") == ("/data/scene", 2.5)
    assert replay_recording("replay:/data/scene") == ("/data/scene", 1.0)
    assert recording_of("replay:/data/scene@2") == "/data/scene"
    assert recording_of(str(tmp_path)) == str(tmp_path)
    with pytest.raises(SourceError, match="serve edge"):
        recording_of("camera:0")
    with pytest.raises(SourceError, match="rate must be a number"):
        replay_recording("replay:/data/scene@fast")
    with pytest.raises(SourceError, match="replay:PATH"):
        replay_recording("replay:")


@pytest.mark.integration
def test_edges_stream_a_replayed_recording_like_cameras(tmp_path: Path) -> None:
    # Half a lap in 80 frames (about 2 degrees a frame): tracking survives the frames dropped.
    cfg = SyntheticConfig.from_preset("room", frames=80, laps=0.5, width=160, height=120, fps_hz=10.0)
    src = SyntheticSource(cfg)
    scene = tmp_path / "scene"
    write_tum_folder(scene, src, fps_hz=src.fps_hz, gt_mesh=src.visible_mesh())
    settings = Settings()
    settings.run.quiet = True
    settings.run.port = free_port()
    settings.edge.params.fragment_frames = 10
    # Twice the recorded rate: 20 frames a second to each edge, for 2 s.
    report = run_local(settings, f"replay:{scene}@2", tmp_path / "run", n_edges=2)

    per_edge = report["per_edge"]
    for eid in ("edge0", "edge1"):
        e = per_edge[eid]
        # Every frame of the edge's half was processed or dropped by the source, none by policy.
        assert e["frames_done"] + e["frames_dropped_source"] == 40, e
        assert e["frames_dropped"] == 0 and e["frames_done"] >= 1, e
    cloud = report["cloud"]
    # Every fragment stored and taken in (into the world, or its edge's own map if the few
    # frames a loaded host let through did not join it).
    made = sum(per_edge[e]["fragments"] for e in ("edge0", "edge1"))
    assert cloud["fragments_stored"] == made and cloud["fragments_received"] == made
    assert cloud["fragments_rejected"] == 0
    assert (tmp_path / "run" / "mesh.ply").stat().st_size > 0
    # The trajectory holds every frame of the edges in the world frame: the anchor always, the
    # other edge once a loop closure joined it (in CI one edge got 14 frames through and did not join).
    joined = [e for e, v in cloud["edges"].items() if v["joined"]]
    assert joined, cloud["edges"]
    acc = report["accuracy"]
    assert acc is not None and acc["trajectory_frames"] == sum(per_edge[e]["frames_done"] for e in joined), (
        joined,
        {e: per_edge[e]["frames_done"] for e in per_edge},
    )
    # Accuracy depends on how many frames the source dropped (the host's load): shown, not bounded.
    print(
        "replay@2:",
        {e: (per_edge[e]["frames_done"], per_edge[e]["frames_dropped_source"]) for e in per_edge},
        f"joined {joined} ATE {acc['ate_rmse_m'] * 100:.1f} cm F {acc['fscore']:.3f}",
    )
