"""bench/cloud_offline.py: make fragments per edge, replay them in live order, measure."""

from __future__ import annotations

import pickle

import pytest

from bench.cloud_offline import (
    OfflineError,
    evaluate_fragments,
    load_fragments,
    main,
    make_fragments,
    time_fusion,
)
from edge_node.pipeline import EdgeParams
from edge_node.sources import write_tum_folder
from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    src = SyntheticSource(SyntheticConfig.from_preset("room", frames=40, laps=2.0, width=160, height=120))
    out = tmp_path_factory.mktemp("offline") / "room"
    write_tum_folder(out, src, fps_hz=src.fps_hz, gt_mesh=src.visible_mesh())
    return out


def test_fragments_replay_round_robin_and_are_measured(scene, tmp_path) -> None:
    data = make_fragments(str(scene), 2, EdgeParams(fragment_frames=5))
    assert data["parts"] == [(0, 20), (20, 40)]
    assert [len(f) for f in data["fragments"].values()] == [4, 4]
    path = tmp_path / "frags.pkl"
    path.write_bytes(pickle.dumps(data))
    frags = load_fragments(path)
    # A live run delivers the edges' fragments interleaved, not one edge after the other.
    assert [(f.edge_id, f.seq) for f in frags[:4]] == [("edge0", 0), ("edge1", 0), ("edge0", 1), ("edge1", 1)]
    res = evaluate_fragments(frags, scene, fscore=False)
    assert set(res["ate_raw_odometry_per_edge_m"]) == {"edge0", "edge1"}
    assert res["fragments"] == 8
    # Each edge circles the room once: they overlap, so the second joins the first.
    assert res["joined"] == {"edge0": True, "edge1": True}
    assert res["ate_m"] < 0.05
    assert res["loops"]["verified"] >= res["loops"]["accepted"] >= 1

    # The fusion step alone, timed: two passes over the eight fragments, figures per fragment.
    t = time_fusion(frags, repeats=2)
    assert t["fragments"] == 8 and t["blocks_mean"] > 0
    assert 0 < t["fuse_ms_best"] <= t["fuse_ms_median"]
    assert t["per_fragment_ms_best"] == pytest.approx(t["fuse_ms_best"] / 8)
    assert "mesh_builds" not in t
    with pytest.raises(OfflineError, match="repeats"):
        time_fusion(frags, repeats=0)
    # With mesh builds after every 3 fragments: two builds a pass (after 3 and 6 of the 8).
    m = time_fusion(frags, repeats=1, mesh_every=3)
    assert m["mesh_builds"] == 2 and 0 < m["mesh_ms_median"] <= m["mesh_ms_max"]
    assert 0 < m["mesh_regions_extracted_share_mean"] <= 1
    with pytest.raises(OfflineError, match="mesh_every"):
        time_fusion(frags, repeats=1, mesh_every=-1)
    assert main(["fuse", "--fragments", str(path), "--repeats", "1"]) == 0


def test_missing_fragment_file_is_an_error(tmp_path) -> None:
    with pytest.raises(OfflineError, match="does not exist"):
        load_fragments(tmp_path / "nothing.pkl")
