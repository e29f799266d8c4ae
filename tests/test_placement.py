"""Emulated links and CPUs, peer placement end to end, and the placement bench's JSON.

The peer test runs the real services as processes (``run_local``): a camera edge offloads its
frames to an idle peer edge, which fuses them with the edge pipeline and relays the fragments
to the cloud; the cloud's trajectory must hold every frame once.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.placement import (
    ROW_KEYS,
    EdgeSpec,
    PlacementBenchError,
    Scenario,
    run_scenario,
    settings_for,
    targets,
)
from proto import Keys
from proto.errors import BadKey
from proto.keys import (
    edge_id_from_key,
    parse_fragment_key,
    parse_peer_done_key,
    parse_relay_fragment_key,
    parse_relay_frames_key,
)
from services.config import Settings
from services.edge import CpuThrottle, LinkError, LinkShaper, TokenBucket
from services.orchestrator import edge_parts, edge_settings
from services.security import access_control


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def test_token_bucket_paces_back_to_back_payloads_at_the_rate() -> None:
    clock = FakeClock()
    tb = TokenBucket(8e6, burst_bytes=1000, clock=clock)  # 1 MB/s
    waits = [tb.take(100_000, sleep=clock.sleep) for _ in range(5)]
    # The first payload spends the 1000-byte credit; each later one waits its full 0.1 s.
    assert waits[0] == pytest.approx(0.099)
    assert waits[1:] == pytest.approx([0.1] * 4)
    assert clock.t - 100.0 == pytest.approx(0.499)
    # An idle link earns at most the burst back.
    clock.t += 10.0
    assert tb.reserve(1000) == 0.0
    assert tb.reserve(1000) == pytest.approx(1000 * 8 / 8e6)


def test_token_bucket_real_time_rate() -> None:
    tb = TokenBucket(4e6)
    t0 = time.perf_counter()
    for _ in range(10):
        tb.take(10_000)  # 100 kB at 4 Mbit/s: 0.2 s
    dt = time.perf_counter() - t0
    assert 0.18 < dt < 0.4, dt


def test_link_schedule_drops_the_rate_mid_run() -> None:
    clock = FakeClock()
    link = LinkShaper(100e6, [(5.0, 2e6)], burst_bytes=1, clock=clock)
    link.start()
    assert link.rate_at(0.0) == 100e6 and link.rate_at(4.99) == 100e6 and link.rate_at(5.0) == 2e6
    fast = link.take(25_000)
    clock.t += 6.0
    slow = link.take(25_000)
    assert fast == pytest.approx(25_000 * 8 / 100e6, rel=1e-3)
    assert slow == pytest.approx(25_000 * 8 / 2e6, rel=1e-3)
    assert slow / fast == pytest.approx(50, rel=1e-3)


def test_link_and_cpu_settings_refuse_bad_values() -> None:
    with pytest.raises(LinkError):
        TokenBucket(0)
    with pytest.raises(LinkError):
        LinkShaper(1e6, [(-1.0, 1e6)])
    with pytest.raises(LinkError):
        CpuThrottle(0.0)
    with pytest.raises(ValueError, match="link_rate_schedule"):
        Settings(edge={"link_rate_schedule": [(1.0, 0.0)]})
    with pytest.raises(ValueError):
        Settings(edge={"cpu_share": 1.5})


def test_cpu_throttle_stretches_compute_by_one_over_share() -> None:
    th = CpuThrottle(0.25)
    t0 = time.perf_counter()
    stall = th.after(0.02)
    assert stall == pytest.approx(0.06)
    assert time.perf_counter() - t0 >= 0.06
    assert CpuThrottle(1.0).after(0.5) == 0.0


def test_peer_keys_and_relay_key_round_trip() -> None:
    k = Keys("s1")
    assert k.peer_frames("e0", "e1") == "edgerecon/v1/s1/edge/e0/peer/e1/frames"
    assert k.peer_frames_for("e1") == "edgerecon/v1/s1/edge/*/peer/e1/frames"
    assert k.peer_done("e1", "e0") == "edgerecon/v1/s1/edge/e1/peer/e0/done"
    key = k.relay_fragment("e1", "e0", 12)
    assert key == "edgerecon/v1/s1/edge/e1/relay/e0/fragment/12"
    assert parse_relay_fragment_key(key) == ("s1", "e1", "e0", 12)
    with pytest.raises(BadKey):
        parse_fragment_key(key)  # not an edge's own fragment key
    for bad in (
        "edgerecon/v1/s1/edge/e1/relay/e0/fragment/01",
        "edgerecon/v1/s1/edge/e1/relay/*/fragment/1",
        "edgerecon/v1/s1/edge/e1/peer/e0/fragment/1",
        k.fragment("e0", 1),
    ):
        with pytest.raises(BadKey):
            parse_relay_fragment_key(bad)
    with pytest.raises(BadKey):
        k.peer_frames("e0", "e/1")
    assert parse_relay_frames_key(k.relay_frames("e1", "e0")) == ("s1", "e1", "e0")
    assert parse_peer_done_key(k.peer_done("e1", "e0")) == ("s1", "e1", "e0")
    with pytest.raises(BadKey):
        parse_peer_done_key(k.peer_frames("e0", "e1"))
    for bad in (
        k.frames("e0"),
        k.relay_fragment("e1", "e0", 3),
        "edgerecon/v1/s1/edge/e1/peer/e0/frames",
        "edgerecon/v1/s1/edge/e1/relay/e.0/frames",
        "edgerecon/v1/s1/node/e1/relay/e0/frames",
    ):
        with pytest.raises(BadKey):
            parse_relay_frames_key(bad)
    assert edge_id_from_key(k.frames("e0")) == "e0"
    # cloud-via:<peer>: the origin hands frames to the peer under its own keys, the peer puts
    # them on under its own; neither matches the cloud's edge/*/frames nor a peer's frames.
    assert k.peer_forward("e0", "e1") == "edgerecon/v1/s1/edge/e0/peer/e1/forward"
    assert k.peer_forward_for("e1") == "edgerecon/v1/s1/edge/*/peer/e1/forward"
    assert k.relay_frames("e1", "e0") == "edgerecon/v1/s1/edge/e1/relay/e0/frames"
    assert k.relay_frames_all() == "edgerecon/v1/s1/edge/*/relay/*/frames"
    for bad in (("e0", "e*"), ("e/0", "e1")):
        with pytest.raises(BadKey):
            k.peer_forward(*bad)
        with pytest.raises(BadKey):
            k.relay_frames(*bad)


def test_acl_lets_a_peer_read_frames_for_it_but_publish_only_its_own_keys() -> None:
    acl = access_control(["edge0", "edge1"], "s1")
    rules = {r["id"]: r for r in acl["rules"]}
    P = "edgerecon/v1/s1"
    assert rules["edge1-put-in"]["key_exprs"] == [f"{P}/edge/edge1/**", f"{P}/telemetry/edge1"]
    sub = rules["edge1-sub-in"]["key_exprs"]
    assert f"{P}/edge/*/peer/edge1/frames" in sub and f"{P}/edge/*/peer/edge1/done" in sub
    assert f"{P}/edge/*/peer/edge0/frames" not in sub  # not another peer's frames
    assert f"{P}/edge/*/peer/edge1/forward" in sub and f"{P}/edge/*/peer/edge0/forward" not in sub
    assert f"{P}/decision/edge1" in sub and f"{P}/decision/edge0" not in sub


def test_a_fixed_peer_or_via_placement_needs_peer_targets() -> None:
    from pydantic import ValidationError

    from services.config import SchedulerSection

    for fixed in ("peer:edge1", "cloud-via:edge1"):
        assert SchedulerSection(fixed_placement=fixed).fixed_placement == fixed
        with pytest.raises(ValidationError, match=r"needs scheduler\.peers"):
            SchedulerSection(fixed_placement=fixed, peers=False)
    assert SchedulerSection(fixed_placement="cloud", peers=False).fixed_placement == "cloud"
    with pytest.raises(ValidationError):
        SchedulerSection(fixed_placement="cloud-via:")


def test_edge_parts_and_overrides() -> None:
    assert edge_parts(10, 2, None) == [(0, 5), (5, 10)]
    assert edge_parts(10, 3, [6, 0, 4]) == [(0, 6), (6, 6), (6, 10)]
    for bad in ([5], [5, -1], [0, 0], [8, 8]):
        with pytest.raises(ValueError, match="edge_frames"):
            edge_parts(10, 2, bad)
    base = Settings()
    base.run.edge_overrides = {"edge1": {"cpu_share": 0.5, "profile": "raspberry-pi-5"}}
    es = edge_settings(base, "edge1", "synthetic", 6, 6)
    assert es.edge.serve_only and es.edge.cpu_share == 0.5 and es.edge.profile == "raspberry-pi-5"
    es0 = edge_settings(base, "edge0", "synthetic", 0, 6)
    assert not es0.edge.serve_only and (es0.edge.start, es0.edge.stop) == (0, 6) and es0.edge.cpu_share == 1
    # An override that leaves its fragments too little room under the payload limit is named.
    base.run.edge_overrides = {"edge1": {"params": {"fragment_frames": 2500}}}
    with pytest.raises(
        ValueError,
        match=r"edge1's settings \(with run.edge_overrides\['edge1'\]\): .* fewer than 512 voxel blocks",
    ):
        edge_settings(base, "edge1", "synthetic", 0, 6)
    assert edge_settings(base, "edge0", "synthetic", 0, 6).edge.params.fragment_frames == 20


def test_bench_settings_and_targets() -> None:
    from bench.placement import SCENARIOS

    sc = SCENARIOS["link-drops-mid-run"]
    s = settings_for(sc, "scheduled", 120)
    assert s.scheduler.fixed_placement is None and s.run.edge_frames == [120, 0]
    assert s.run.edge_overrides["edge0"]["link_rate_schedule"] == [(6.0, 2e6)]  # halfway of 12 s
    # The drop is on the camera's uplink only: the local network to the peer, and the peer's own
    # uplink (it relays the fragments), keep their rates.
    assert s.run.edge_overrides["edge0"]["lan_rate_limit_bps"] == 100e6
    assert "link_rate_schedule" not in s.run.edge_overrides["edge1"]
    assert s.run.edge_overrides["edge1"]["link_rate_limit_bps"] == 100e6
    assert settings_for(sc, "peer", 120).scheduler.fixed_placement == "peer:edge1"
    assert settings_for(sc, "cloud-via-peer", 120).scheduler.fixed_placement == "cloud-via:edge1"
    assert sc.references == ("cloud-via-peer",) and not SCENARIOS["weak-edge-fast-link"].references
    with pytest.raises(PlacementBenchError):
        settings_for(sc, "nowhere", 120)
    rows = [
        {"placement": p, "edp_js": e, "fscore": f}
        for p, e, f in (
            ("local", 10.0, 0.9),
            ("peer", 30.0, 0.9),
            ("cloud", 8.0, 0.91),
            ("scheduled", 8.2, 0.9),
        )
    ]
    t = targets(rows, static=True)
    assert t["best_fixed"] == "cloud" and t["edp_ratio_to_best"] == pytest.approx(8.2 / 8.0)
    assert t["edp_ratio_to_worst"] == pytest.approx(8.2 / 30.0) and t["met"]
    assert not targets(rows, static=False)["met"]  # 1.025 > 0.7


def test_repeats_interleave_the_placements_and_keep_the_median_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import bench.placement as bp

    calls: list[tuple[str, Path]] = []
    edps = {
        "local": [9.0, 3.0, 5.0],
        "peer": [6.0, 5.0],
        "cloud": [2.0, 2.5, 1.0],
        "scheduled": [2.2, 1.9, 2.1],
    }
    fails = {"peer": 1}  # failures still to come, by placement

    def fake_run_local(settings: Any, scene: str, run_dir: Path, n_edges: int) -> dict[str, Any]:
        placement = run_dir.name if run_dir.name in edps else run_dir.parent.name  # .../run<k>
        calls.append((placement, run_dir))
        if fails.get(placement):
            fails[placement] -= 1
            raise bp.RunError("an emulated node died")
        return {"placement": placement}

    def fake_row(report: dict[str, Any], placement: str, cameras: list[str]) -> Any:
        edp = edps[placement].pop(0)
        row = {k: None for k in ROW_KEYS} | {
            "placement": placement,
            "edp_js": edp,
            "energy_j": edp,
            "fscore": 0.9,
        }
        return bp._Run(row, {"placement": placement, "seconds": 1.0, "energy_by_node_j": {}})

    monkeypatch.setattr(bp, "run_local", fake_run_local)
    monkeypatch.setattr(bp, "row_from_report", fake_row)
    monkeypatch.setattr(bp, "scene_dir", lambda *a: tmp_path)
    entry, details = bp.run_scenario(TINY, tmp_path, repeats=3)
    # Interleaved: every placement once per round, each run in a folder of its own.
    assert [c[0] for c in calls] == list(bp.PLACEMENTS) * 3
    assert calls[4][1] == tmp_path / "tiny-peer" / "local" / "run2"
    by = {r["placement"]: r["edp_js"] for r in entry["rows"]}
    # Medians: local of 9, 3, 5 → 5; peer of a failure, 6 and 5 (a failure ranks last) → 6;
    # cloud 2; scheduled 2.1.
    assert by == {"local": 5.0, "peer": 6.0, "cloud": 2.0, "scheduled": 2.1}
    peer = next(d for d in details["runs"] if d["placement"] == "peer")
    assert peer["median_of"] == 3 and peer["failed_runs"] == 1 and "error" in peer["repeats"][0]
    assert [r["edp_js"] for r in peer["repeats"][1:]] == [6.0, 5.0]
    assert details["targets"]["edp_ratio_to_best"] == pytest.approx(2.1 / 2.0)
    with pytest.raises(PlacementBenchError, match="repeats"):
        bp.run_scenario(TINY, tmp_path, repeats=0)
    # Two failures of three: the median is a failure, so is the row (and the target is not judged).
    calls.clear()
    fails["cloud"] = 2
    edps.update({p: [3.0] * 3 for p in bp.PLACEMENTS})
    entry, details = bp.run_scenario(TINY, tmp_path / "two-failed", repeats=3)
    assert next(r for r in entry["rows"] if r["placement"] == "cloud")["edp_js"] is None
    cloud = next(d for d in details["runs"] if d["placement"] == "cloud")
    assert cloud["failed_runs"] == 2 and "error" in cloud
    # A scenario's reference run comes after the four, in the details and not in the rows.
    calls.clear()
    edps.update({p: [3.0] for p in bp.PLACEMENTS} | {"cloud-via-peer": [1.5]})
    with_ref = dataclasses.replace(TINY, references=("cloud-via-peer",))
    entry, details = bp.run_scenario(with_ref, tmp_path / "ref")
    assert [c[0] for c in calls] == [*bp.PLACEMENTS, "cloud-via-peer"]
    assert [r["placement"] for r in entry["rows"]] == list(bp.PLACEMENTS)
    assert [d["placement"] for d in details["references"]] == ["cloud-via-peer"]
    assert details["references"][0]["row"]["edp_js"] == 1.5 and details["targets"]["edp_ratio_to_best"] == 1.0


TINY = Scenario(
    "tiny-peer",
    "a throttled camera offloading to an idle peer over emulated links (test)",
    (EdgeSpec("raspberry-pi-5", cpu_share=0.5, link_bps=50e6), EdgeSpec("bench-host", camera=False)),
    peer="edge1",
    frames=30,
)


def test_peer_placement_end_to_end_and_bench_json(tmp_path: Path) -> None:
    entry, details = run_scenario(TINY, tmp_path, placements=("peer",))
    # The bench's JSON schema, exactly the keys.
    assert entry["scenario"] == "tiny-peer" and [r["placement"] for r in entry["rows"]] == ["peer"]
    row = entry["rows"][0]
    assert tuple(row) == ROW_KEYS
    assert row["energy_j"] > 0 and row["edp_js"] > 0 and row["bytes"] > 0
    assert row["frame_ms_p95"] >= row["frame_ms_p50"] > 0
    assert row["fscore"] > 0.6 and row["ate_rmse_m"] < 0.05, row
    json.dumps(entry, allow_nan=False)
    assert set(details["runs"][0]["energy_by_node_j"]) == {"edge0", "edge1", "cloud"}
    # T_exec is CPU time (over the share), never more than the wall time it replaced; the peer,
    # whose own (empty) run ended at once, is counted for the frames it served.
    cpu, wall = details["runs"][0]["t_exec_cpu_s"], details["runs"][0]["t_exec_wall_s"]
    assert 0 < cpu["edge1"] <= wall["edge1"] and 0 < cpu["edge0"] <= wall["edge0"]
    assert details["runs"][0]["energy_by_node_j"]["edge1"] > 0

    run = tmp_path / "tiny-peer" / "peer"
    report = json.loads((run / "report.json").read_text())
    e0, e1 = report["per_edge"]["edge0"], report["per_edge"]["edge1"]
    # The camera started local (until the first decision), then sent frames to the peer.
    assert e0["frames_to_peer"] > 15 and e0["placement_switches"] >= 1 and e0["offload_errors"] == 0
    assert e1["peer_frames_served"] == e0["frames_to_peer"] and e1["relayed_fragments"] > 0
    assert report["cloud"]["fragments_fused"] == report["cloud"]["fragments_stored"] == e0["fragments"]
    assert report["cloud"]["fragments_duplicate"] == 0 and report["cloud"]["relays_refused"] == 0
    # The emulated uplink is what the edge measured (from its real transfers): never above it
    # (an unlimited loopback measures Gbit/s), and below it only by the put's own time on a
    # loaded host (35.6 of 50 Mbit/s seen once in CI).
    assert 0.5 * 50e6 < e0["link_rate_bps"] < 1.3 * 50e6
    ts = np.loadtxt(run / "trajectory.txt")[:, 0]
    assert len(ts) == 30 and len(np.unique(ts)) == 30  # every frame once, across the switch
    edges = (run / "trajectory_edges.txt").read_text().split()
    assert set(edges) == {"edge0"}  # fused by the peer, but in the origin's stream


TINY_VIA = Scenario(
    "tiny-via",
    "a camera whose uplink is 1 Mbit/s sends its frames to the cloud over an idle peer's 50 Mbit/s "
    "uplink, reached over a 50 Mbit/s local network (test)",
    (
        EdgeSpec("raspberry-pi-5", link_bps=1e6, lan_bps=50e6),
        EdgeSpec("bench-host", link_bps=50e6, camera=False),
    ),
    peer="edge1",
    frames=30,
)


def test_cloud_via_peer_end_to_end_sealed(tmp_path: Path) -> None:
    """cloud-via:<peer>: frames cross the local network to the peer, which opens them, checks
    whose they are and seals them again for its own relay key, and forwards them over its own
    uplink to the cloud's offload worker; the stream is the origin's, every frame once."""
    from bench.placement import scene_dir
    from services.orchestrator import run_local

    s = settings_for(TINY_VIA, "cloud-via-peer", TINY_VIA.frames)
    s.run.seal = True
    scene = scene_dir(TINY_VIA, TINY_VIA.frames, tmp_path / "scenes")
    report = run_local(s, str(scene), tmp_path / "run", n_edges=2)
    e0, e1, cloud = report["per_edge"]["edge0"], report["per_edge"]["edge1"], report["cloud"]
    assert cloud["sealing"] is True and cloud["payloads_unauthenticated"] == 0
    assert cloud["relays_refused"] == 0  # edge0 named edge1 its relay (RelayGrant), sealed too
    assert e0["frames_via_peer"] == e0["frames_offloaded"] > 15 and e0["frames_to_peer"] == 0
    assert e0["offload_errors"] == 0 and e0["offload_fallbacks"] == 0
    assert e1["peer_frames_served"] == 0 and e1["relayed_fragments"] == 0  # forwarded, not fused
    # Every frame the camera sent via the peer reached the cloud through it (plus the session's
    # reference frame and its end, which take the same way).
    assert cloud["frames_offloaded_via_peer"] >= e0["frames_via_peer"]
    assert e1["frames_forwarded"] >= cloud["frames_offloaded_via_peer"]
    assert cloud["fragments_fused"] == cloud["fragments_stored"] == e0["fragments"]
    # A fragment the camera fused itself can outlast its ack timeout on the 1 Mbit/s uplink and be
    # re-sent: acknowledged as a duplicate, never fused twice.
    assert cloud["fragments_duplicate"] <= e0["resends"]
    # Only the reference frame and the fragments the camera fused itself used its own 1 Mbit/s
    # uplink: the frames went over the local network (its measured rate is the LAN's).
    assert e0["lan_rate_bps"] > 10e6
    ts = np.loadtxt(tmp_path / "run" / "trajectory.txt")[:, 0]
    assert len(ts) == 30 and len(np.unique(ts)) == 30
    assert report["accuracy"]["ate_rmse_m"] < 0.05


def test_realtime_edge_drops_frames_when_behind(tmp_path: Path) -> None:
    """An edge 0.2 s late for its frames with drop_behind_s=0.1 drops them and counts them."""
    from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
    from edge_node.sources.tum import write_tum_folder
    from services.edge import EdgeNode

    cfg = SyntheticConfig.from_preset("room", frames=6, laps=0.1, width=80, height=60, fps_hz=10.0)
    src = SyntheticSource(cfg)
    write_tum_folder(tmp_path / "scene", src, fps_hz=src.fps_hz)
    s = Settings()
    s.edge.dataset = str(tmp_path / "scene")
    s.edge.realtime = True
    s.edge.drop_behind_s = 0.1
    s.edge.spill_dir = tmp_path / "spill"
    node = EdgeNode(s)
    node.t_run_start = time.time() - 0.35  # frames 0..3 were due 0.35..0.05 s ago
    assert not node._pace(0.1)  # frame 0: 0.35 s late
    node.frames_seen = 3
    assert node._pace(0.1)  # frame 3: 0.05 s late, within 0.1 s
    node.frames_seen = 5
    t0 = time.time()
    assert node._pace(0.1)  # frame 5 is due in 0.15 s: wait for it
    assert time.time() - t0 >= 0.1
    s.edge.drop_behind_s = None
    node.frames_seen = 0
    assert node._pace(0.1)  # never drops
    assert node.stats()["frames_dropped"] == 0  # counted by the main loop, not by _pace


class _PutRecorder:
    """A Zenoh session stand-in that records the key and size of every put."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, int]] = []

    def put(self, key: str, payload: bytes, **_kw: object) -> None:
        self.puts.append((key, len(payload)))


def _offline_edge(tmp_path: Path, connect: list[str] | None = None, **edge: Any) -> Any:
    """An EdgeNode on a 2-frame scene with ``edge`` settings and a recording session
    (``connect``: the Zenoh endpoints it would have connected to)."""
    from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
    from edge_node.sources.tum import write_tum_folder
    from services.edge import EdgeNode

    cfg = SyntheticConfig.from_preset("room", frames=2, laps=0.05, width=80, height=60, fps_hz=10.0)
    write_tum_folder(tmp_path / "scene", SyntheticSource(cfg), fps_hz=10.0)
    s = Settings()
    s.edge.dataset = str(tmp_path / "scene")
    s.edge.spill_dir = tmp_path / "spill"
    for k, v in edge.items():
        setattr(s.edge, k, v)
    s.zenoh.connect = connect or []
    node = EdgeNode(s)
    node.session = _PutRecorder()
    return node


def test_edge_measures_both_links_before_its_first_telemetry(tmp_path: Path) -> None:
    """With the local network emulated apart, the start-up probes time the uplink as well: the
    scheduler's first decision must not rest on a default uplink rate."""
    from services.edge import PROBE_BYTES

    node = _offline_edge(tmp_path, link_rate_limit_bps=2e6, lan_rate_limit_bps=100e6)
    assert node.link_rate_bps is None and node.lan_rate_bps is None
    node._probe_links()
    assert node.session.puts == [(node.keys.peer_probe(node.node_id), PROBE_BYTES)] * 2
    assert node.link_rate_bps is not None and 0.8 * 2e6 < node.link_rate_bps < 1.3 * 2e6
    assert node.lan_rate_bps is not None and node.lan_rate_bps > 20e6
    assert node.bytes_sent == 2 * PROBE_BYTES


def test_a_stepped_link_rate_is_reported_before_the_next_frame(tmp_path: Path) -> None:
    """A measured rate 3x or more off the one last reported flags a step (the frame loop then
    sends telemetry at once); the telemetry clears it; a smaller change is left to the
    periodic one."""
    from services.edge import PROBE_BYTES

    node = _offline_edge(tmp_path, link_rate_limit_bps=2e6)
    node._probe_links()  # nothing reported yet: no step to speak of
    assert not node._link_stepped
    node._telemetry()
    assert node.session.puts[-1][0] == node.keys.telemetry(node.node_id)
    assert node._told_rates[0] == node.link_rate_bps
    told = node.link_rate_bps
    assert told is not None
    node._told_rates = (told * 2.0, None)  # as if the last report had been 2x the rate measured now
    node._put(node.keys.peer_probe(node.node_id), bytes(PROBE_BYTES))
    assert not node._link_stepped
    node._told_rates = (told * 50.0, None)  # a 100 -> 2 Mbit/s drop
    node._put(node.keys.peer_probe(node.node_id), bytes(PROBE_BYTES))
    assert node._link_stepped
    node._telemetry()
    assert not node._link_stepped and node._told_rates[0] == node.link_rate_bps


def test_a_link_drop_is_reported_at_the_second_slow_transfer(tmp_path: Path) -> None:
    """After a 100 -> 2 Mbit/s drop the median of the last five timed puts would still be fast
    after two slow ones: two in a row 3x or more off the reported rate replace the window, so
    the edge reports the new rate after its second slow transfer, and not after its first."""
    from services.edge import PROBE_BYTES

    node = _offline_edge(tmp_path, link_rate_limit_bps=100e6)
    key = node.keys.peer_probe(node.node_id)
    for _ in range(5):
        node._put(key, bytes(PROBE_BYTES))
    node._telemetry()
    fast = node._told_rates[0]
    assert fast is not None and fast > 30e6
    node.shaper.schedule = [(0.0, 2e6)]  # the link drops now
    node._put(key, bytes(PROBE_BYTES))
    assert not node._link_stepped and node.link_rate_bps == pytest.approx(fast, rel=0.5)
    node._put(key, bytes(PROBE_BYTES))
    assert node._link_stepped
    assert node.link_rate_bps is not None and 0.7 * 2e6 < node.link_rate_bps < 1.3 * 2e6


class _KernelRate:
    """The kernel's delivery-rate monitor (services/tcpinfo.DeliveryRate) with set readings."""

    def __init__(self, rate_bps: float | None, rtt_ms: float | None = 3.0) -> None:
        self.rate, self.rtt, self.samples = rate_bps, rtt_ms, 0
        self.told: float | None = None

    def sample(self) -> None:
        self.samples += 1

    def rate_bps(self, told_bps: float | None = None, step_ratio: float = 3.0, run: int = 2) -> float | None:
        self.told = told_bps
        return self.rate

    def rtt_ms(self) -> float | None:
        return self.rtt


def test_an_edge_without_an_emulated_uplink_reports_the_kernels_rate(tmp_path: Path) -> None:
    """Behind a real (or tc-shaped) uplink, timed puts measure Zenoh's queues: the edge reports
    the kernel's delivery rate of its connection to the router once there is one (from the
    start-up probe on), keeps it while the link is idle, flags a step, and sends the round trip
    to the router in its telemetry. With the emulated token bucket the puts are timed as before."""
    from services.edge import PROBE_BYTES
    from services.tcpinfo import DeliveryRate

    node = _offline_edge(tmp_path, connect=["tcp/router-edge:7447"])
    assert isinstance(node.link_monitor, DeliveryRate) and node.link_monitor.remote_ports == {7447}
    assert _offline_edge(tmp_path / "a", connect=["tcp/r:7447"], link_rate_limit_bps=2e6).link_monitor is None
    assert _offline_edge(tmp_path / "b").link_monitor is None  # nothing to connect to
    assert _offline_edge(tmp_path / "c", connect=["tcp/127.0.0.1:7447"]).link_monitor is None

    node.link_monitor = mon = _KernelRate(None)
    node._probe_links()  # no busy sample within the wait: the timed probe stands
    assert mon.samples > 1 and node.link_rate_source == "puts" and node.link_rate_bps > 100e6
    mon.rate = 4e6
    node._probe_links()
    assert node.link_rate_source == "kernel" and node.link_rate_bps == 4e6
    node._put(node.keys.peer_probe(node.node_id), bytes(PROBE_BYTES))  # timed: not taken
    assert node.link_rate_bps == 4e6
    mon.rate = None  # idle link: the last measurement is kept
    assert not node._sample_link() and node.link_rate_bps == 4e6
    node._telemetry()
    assert node._told_rates[0] == 4e6
    mon.rate = 4e6 / 50  # a drop: reported before the next frame
    assert node._sample_link() and node._link_stepped
    assert mon.told == 4e6  # the monitor is told the reported rate, to see a step in its window
    st = node.stats()
    assert (st["link_rate_bps"], st["link_rate_source"], st["router_rtt_ms"]) == (8e4, "kernel", 3.0)


def test_the_telemetry_carries_the_round_trip_to_the_router(tmp_path: Path) -> None:
    from proto import Telemetry, decode, encode

    node = _offline_edge(tmp_path, connect=["tcp/router-edge:7447"])
    node.link_monitor = _KernelRate(4e6, rtt_ms=120.0)
    sent: list[Telemetry] = []
    node.publish_telemetry = sent.append
    node._sample_link()
    node._telemetry()
    assert sent[-1].router_rtt_ms == 120.0 and sent[-1].link_rate_bps == 4e6
    assert decode(encode(sent[-1]), Telemetry).router_rtt_ms == 120.0


def test_silent_scheduler_warns_only_while_frames_are_left(tmp_path: Path, caplog: Any) -> None:
    """A scheduler that stops deciding means local fusion, with a warning while frames are left;
    once every frame has been read the scheduler forgets the camera (no frames left), so the
    same fall-back is expected and logged at debug level, not as a warning."""
    import logging
    import time

    node = _offline_edge(tmp_path, decision_timeout_s=0.5)
    for seen, warned in ((1, True), (2, False)):  # the scene has 2 frames
        node.placement = "cloud"
        node.last_decision_unix_s = time.time() - 1.0
        node.frames_total, node.frames_seen = 2, seen
        caplog.clear()
        with caplog.at_level(logging.DEBUG, logger=node.log.name):
            node._check_scheduler()
        assert node.placement == "local"
        silent = [r for r in caplog.records if "scheduler silent" in r.getMessage()]
        assert [r.levelno for r in silent] == [logging.WARNING if warned else logging.DEBUG]


class _PayloadRecorder:
    """A Zenoh session stand-in that keeps every put's key and bytes."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, **_kw: object) -> None:
        self.puts.append((key, bytes(payload)))


@dataclasses.dataclass
class _Sample:
    key_expr: str
    data: bytes

    @property
    def payload(self) -> Any:
        return self

    def to_bytes(self) -> bytes:
        return self.data


def test_an_edge_follows_a_restarted_scheduler(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An edge takes only decisions numbered above the last it took (a late one is ignored). A
    scheduler restarted after three hours of sending to eight edges numbers on above the old
    one's decisions, so the edge follows it at once (it used to count from 0 again, and the
    edges ignored it for as long as the old one had run)."""
    import services.scheduler_service as sched_mod
    from services.scheduler_service import SchedulerNode
    from tests.test_scheduler import make_edge

    edge = _offline_edge(tmp_path)

    def scheduler(placement: str) -> tuple[SchedulerNode, _PayloadRecorder]:
        node = SchedulerNode(Settings())
        node.session = rec = _PayloadRecorder()
        node.policy.update_edge(make_edge(edge.node_id, unix_s=time.time()))
        node._publish_fixed(placement, time.time())
        return node, rec

    old, rec = scheduler("cloud")
    old._seq += 3 * 3600 * 8 // 2  # three hours of one decision per edge every 2 s, 8 edges
    old._publish_fixed("local", time.time() + 10.0)  # a change: sent at once
    for key, data in rec.puts:
        edge._on_decision(_Sample(key, data))
    assert edge.placement == "local" and edge.decisions_received == 2
    edge._on_decision(_Sample(*rec.puts[0]))  # a late copy of an older decision: ignored
    assert edge.placement == "local" and edge.decisions_received == 2
    t_restart_ns = time.time_ns() + 3 * 3600 * 10**9
    monkeypatch.setattr(sched_mod.time, "time_ns", lambda: t_restart_ns)
    _new, rec = scheduler("cloud")
    edge._on_decision(_Sample(*rec.puts[0]))
    assert edge.placement == "cloud" and edge.decisions_received == 3


def test_the_schedulers_status_names_each_local_edges_dvfs_level() -> None:
    from services.scheduler_service import SchedulerNode
    from tests.test_scheduler import make_edge

    node = SchedulerNode(Settings())
    node.session = _PayloadRecorder()
    node.policy.update_edge(make_edge("edge0", t_exec_local_s=0.04, unix_s=time.time()))
    node._decide()
    d = node.stats()["dvfs"]["edge0"]
    assert node.stats()["placements"] == {"edge0": "local"}
    assert d is not None and d["meets_deadline"] and d["saved_j_per_frame"] > 0
    assert d["energy_j_per_frame"] == pytest.approx(d["energy_top_j_per_frame"] - d["saved_j_per_frame"])
