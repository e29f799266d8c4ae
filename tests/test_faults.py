"""Faults survived, with the real services as processes on loopback.

- the cloud killed (SIGKILL) mid-run and restarted: nothing acknowledged is lost, nothing is
  fused twice; also while the edges offload their frames to it (no frame lost or fused twice);
- the scheduler killed mid-run: the edges carry on (fusing locally) and finish;
- the router killed and restarted on the same port: every node reconnects by itself.

Each edge replays its part of a short synthetic sequence at the recorded 10 Hz, so the fault
lands while frames are still flowing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from proto import Keys, NodeStatus, decode
from services.config import Settings
from services.orchestrator import LocalCluster, free_port, split_frames
from services.runtime import query_statuses, zenoh_config

pytestmark = pytest.mark.integration
FRAMES = 100


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SyntheticConfig.from_preset("room", frames=FRAMES, laps=2.0, width=160, height=120, fps_hz=10.0)
    out = tmp_path_factory.mktemp("faultscene")
    src = SyntheticSource(cfg)
    write_tum_folder(out, src, fps_hz=src.fps_hz, gt_mesh=src.visible_mesh())
    return out


class Bench:
    """A LocalCluster with a client session, for driving faults."""

    def __init__(self, scene: Path, work: Path) -> None:
        self.port = free_port()
        s = Settings()
        s.zenoh.connect = [f"tcp/127.0.0.1:{self.port}"]
        s.cloud.output_dir = work / "out"
        s.cloud.store_path = work / "store" / "fragments.sqlite"
        s.cloud.mesh_interval_s = 4.0
        s.edge.params.fragment_frames = 10
        s.edge.realtime = True
        s.edge.ack_timeout_s = 1.0
        s.edge.spill_dir = work / "spill"
        # The scheduler is free: the faults hit whatever placement it chose (offloaded frames are
        # kept at the edge until a stored fragment holds them, and re-processed there if the
        # cloud goes away); test_cloud_killed_while_edges_offload_to_it pins it to the cloud.
        self.settings = s
        self.keys = Keys(s.site)
        self.cluster = LocalCluster(s, work)
        self.scene = scene
        self.edges = ["edge0", "edge1"]
        self.session: zenoh.Session | None = None

    def start_router(self) -> None:
        r = self.settings.model_copy(deep=True)
        r.zenoh.mode, r.zenoh.connect, r.zenoh.listen = "router", [], [f"tcp/127.0.0.1:{self.port}"]
        self.cluster.start("router", "router", r)

    def start(self, router_late_s: float = 0.0) -> None:
        """The router, then the scheduler and the cloud, then the edges; ``router_late_s`` > 0
        starts the scheduler and the cloud that long before the router instead (they must wait
        for it, not exit)."""
        if router_late_s > 0:
            self.cluster.start("scheduler", "scheduler", self.settings)
            self.cluster.start("cloud", "cloud", self.settings)
            time.sleep(router_late_s)
            self.cluster.check_alive()
        self.start_router()
        deadline = time.time() + 30
        while self.session is None:
            try:
                self.session = zenoh.open(zenoh_config(self.settings.zenoh))
            except zenoh.ZError:
                assert time.time() < deadline, "router did not come up"
                time.sleep(0.2)
        if router_late_s <= 0:
            self.cluster.start("scheduler", "scheduler", self.settings)
            self.cluster.start("cloud", "cloud", self.settings)
        self.wait(lambda st: "cloud" in st and "scheduler" in st, 60, "cloud and scheduler up")
        for eid, (a, b) in zip(self.edges, split_frames(FRAMES, 2), strict=True):
            es = self.settings.model_copy(deep=True)
            es.edge.id, es.edge.dataset, es.edge.start, es.edge.stop = eid, str(self.scene), a, b
            self.cluster.start("edge", eid, es)

    def statuses(self) -> dict[str, NodeStatus]:
        assert self.session is not None
        return query_statuses(self.session, self.keys, timeout_s=1.0)

    def wait(self, cond: Callable[[dict[str, NodeStatus]], bool], timeout_s: float, what: str) -> dict:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            self.cluster.check_alive()
            st = self.statuses()
            if cond(st):
                return st
            time.sleep(0.3)
        raise AssertionError(f"timed out waiting for: {what}; last statuses: {list(st)}")

    def wait_finished(self) -> NodeStatus:
        self.wait(
            lambda st: (
                all(e in st and st[e].state == "done" for e in self.edges)
                and "cloud" in st
                and st["cloud"].stats.get("all_complete")
            ),
            240,
            "edges done and the cloud complete",
        )
        assert self.session is not None
        for rep in self.session.get(self.keys.control("cloud", "finalize"), timeout=120):
            if rep.ok is not None:
                return decode(rep.ok.payload.to_bytes(), NodeStatus)
        raise AssertionError("no finalize reply")

    def close(self) -> None:
        self.cluster.stop_all()
        if self.session is not None:
            self.session.close()


@pytest.fixture
def bench(scene: Path, tmp_path: Path):
    b = Bench(scene, tmp_path)
    try:
        yield b
    finally:
        b.close()


def _edge_fragments(st: dict[str, NodeStatus], edges: list[str]) -> int:
    return sum(int(st[e].stats["fragments"]) for e in edges)


def _check_complete(bench: Bench, final: NodeStatus) -> None:
    st = bench.statuses()
    produced = _edge_fragments(st, bench.edges)
    assert produced >= FRAMES // 10  # more when a placement switch closed one early
    assert final.stats["fragments_stored"] == produced
    assert final.stats["fragments_fused"] == produced  # every fragment, once
    ts = np.loadtxt(bench.settings.cloud.output_dir / "trajectory.txt")[:, 0]
    assert len(ts) == FRAMES and len(np.unique(ts)) == FRAMES  # every frame, none twice


def test_cloud_killed_and_restarted(bench: Bench) -> None:
    bench.start()
    bench.wait(
        lambda st: "cloud" in st and st["cloud"].stats.get("fragments_stored", 0) >= 2, 120, "2 fragments"
    )
    bench.cluster.kill("cloud")
    time.sleep(2.0)  # the edges keep tracking and re-sending meanwhile
    bench.cluster.restart("cloud")
    final = bench.wait_finished()
    assert final.stats["fragments_reloaded"] >= 2
    _check_complete(bench, final)
    log = (bench.cluster.work_dir / "logs" / "cloud.log").read_text()
    assert "reloaded" in log


def test_cloud_killed_while_edges_offload_to_it(bench: Bench) -> None:
    """Frames offloaded to a cloud that is then killed: each edge keeps every packet since its
    session's last stored fragment, falls back to local when the cloud's liveliness goes, and
    re-processes exactly those; the cloud's open fragments died with it and are rebuilt at the
    edges. After the restart the edges offload again; every frame reaches the map once."""
    bench.settings.scheduler.fixed_placement = "cloud"
    bench.start()
    bench.wait(
        lambda st: "cloud" in st and st["cloud"].stats.get("frames_offloaded_received", 0) >= 25,
        120,
        "25 frames offloaded",
    )
    bench.cluster.kill("cloud")
    time.sleep(2.0)
    bench.cluster.restart("cloud")
    final = bench.wait_finished()
    _check_complete(bench, final)
    st = bench.statuses()
    assert sum(st[e].stats["offload_fallbacks"] for e in bench.edges) >= 1
    assert sum(st[e].stats["frames_replayed"] for e in bench.edges) >= 1
    assert all(st[e].stats["replay_kept"] == 0 for e in bench.edges)


def test_scheduler_down_edges_carry_on(bench: Bench) -> None:
    bench.start()
    bench.wait(
        lambda st: all(e in st and st[e].stats.get("decisions_received", 0) >= 1 for e in bench.edges),
        60,
        "edges heard the scheduler",
    )
    bench.cluster.kill("scheduler")
    final = bench.wait_finished()
    # Whatever the scheduler last said, a silent scheduler means local fusion.
    bench.wait(
        lambda st: all(st[e].stats["placement"] == "local" for e in bench.edges),
        3 * bench.settings.edge.decision_timeout_s,
        "edges back on local placement",
    )
    _check_complete(bench, final)


@pytest.mark.parametrize("placement", ["scheduled", "cloud"])
def test_router_down_30s_edges_buffer_then_everyone_reconnects(bench: Bench, placement: str) -> None:
    """The edges are cut off for 30 s (router stopped): they keep tracking, buffer their
    fragments, spilling past a small memory bound to disk, and deliver them all afterwards.
    Offloading to the cloud, the frames they sent into the outage never arrive (the cloud's
    liveliness may not even be seen to go): the cloud says how far each session got, and the
    edges re-process the rest themselves."""
    bench.settings.edge.outbox_memory_bytes = 200_000
    if placement == "cloud":
        bench.settings.scheduler.fixed_placement = "cloud"
    bench.start()
    # Every node up first: an edge still starting when the router goes cannot open its session
    # (a start-up race, seen once in CI: edge1 exited with "Unable to connect"), which is not
    # what this test is about.
    bench.wait(
        lambda st: (
            {"cloud", "scheduler", *bench.edges} <= set(st)
            and st["cloud"].stats.get("fragments_stored", 0) >= 1
        ),
        120,
        "every node up and 1 fragment",
    )
    bench.cluster.kill("router")
    time.sleep(30.0)
    bench.start_router()
    # Every node is visible again (liveliness and status) without being restarted.
    bench.wait(lambda st: {"cloud", "scheduler", *bench.edges} <= set(st), 60, "all nodes back")
    final = bench.wait_finished()
    _check_complete(bench, final)
    st = bench.statuses()
    if placement == "scheduled":  # (offloading, an edge keeps frames rather than fragments)
        assert sum(st[e].stats["outbox_spilled_total"] for e in bench.edges) > 0  # the bound was hit
    assert all(st[e].stats["frames_done"] == FRAMES // 2 for e in bench.edges)  # kept tracking
    assert all(st[e].stats["fragments_unacked"] == 0 for e in bench.edges)
    assert all(st[e].stats["replay_kept"] == 0 for e in bench.edges)


def test_nodes_started_before_the_router_wait_for_it(bench: Bench) -> None:
    """Containers start in any order (compose's depends_on waits for a container, not for its
    router to listen): a scheduler and a cloud started 4 s before the router retry until it
    answers, instead of exiting with Zenoh's "Unable to connect", and the run completes."""
    bench.start(router_late_s=4.0)
    final = bench.wait_finished()
    _check_complete(bench, final)
    for name in ("scheduler", "cloud"):
        log = (bench.cluster.work_dir / "logs" / f"{name}.log").read_text()
        assert "not reachable" in log and "router reachable after" in log, log[-2000:]


def test_edge_killed_and_restarted_resumes_where_the_store_ends(bench: Bench) -> None:
    """SIGKILL an edge mid-stream and start it again: it asks the cloud how far its stream is
    stored and goes on after that fragment's last frame, instead of making the stream again from
    frame 0 (cut differently, under the same numbers). Every frame once, nothing superseded."""
    bench.settings.scheduler.fixed_placement = "local"  # fragments of the edge's own
    bench.start()
    bench.wait(
        lambda st: "edge0" in st and st["edge0"].stats.get("fragments_acked", 0) >= 2,
        120,
        "2 fragments acked",
    )
    bench.cluster.kill("edge0")
    bench.cluster.restart("edge0")
    final = bench.wait_finished()
    st = bench.statuses()
    e0 = st["edge0"].stats
    assert e0["frames_resumed"] >= 10 and e0["frames_resumed"] + e0["frames_done"] == FRAMES // 2, e0
    log = (bench.cluster.work_dir / "logs" / "edge0.log").read_text()
    assert "resuming after frame" in log
    # The restarted edge's fragments carry on the stored numbering: nothing stored twice.
    assert final.stats["fragments_stored"] == final.stats["fragments_fused"], final.stats
    ts = np.loadtxt(bench.settings.cloud.output_dir / "trajectory.txt")[:, 0]
    assert len(ts) == FRAMES and len(np.unique(ts)) == FRAMES  # every frame, none twice
