"""Overload: 8 edges stream in real time for 5 minutes against one cloud, on one 2-core machine.

The real services run as processes on loopback (router, scheduler, cloud, 8 edges, started with
``LocalCluster``). Every edge replays a tiny synthetic room (160x120, 10 Hz camera clock,
``edge.realtime``) lap after lap, each starting one frame after the previous edge: eight close
cameras in one room, whose maps the cloud registers at the first try (edges that start far apart
round the lap fail to register at first, and the cloud's retries of every unjoined edge after
every fragment, RANSAC each, swamp this machine). Eight edges at 10 Hz need more CPU than the
machine has, so this is a real overload (the edges run niced, standing in for the cloud's own
CPUs: see ``EDGE_NICE``): an edge that falls behind its camera drops frames by
policy (``edge.drop_behind_s``, counted in ``frames_dropped``), but no fragment may be lost or
fused twice, and no queue may grow without bound. Checked:

- every fragment each edge produced was acknowledged, stored once and added to the cloud's
  fusion once (edge ``fragments``/``fragments_acked`` against the cloud's per-edge counts,
  ``fragments_stored`` and ``fragments_received``), and every edge's stream is complete;
- the cloud's queues (telemetry ``queue_depth`` = fragment inbox + offloaded-frame inbox, and the
  status ``inbox``), sampled all through the run, stay within their bounds and drain at the end;
- every edge's outbox keeps at most ``outbox_memory_bytes`` in memory (the rest spills to disk)
  and is empty at the end;
- every camera frame is either processed (locally or offloaded) or dropped, and counted.

What this test does not check, measured on the run that first passed (2026-12-13): the map. The
edges, niced and overloaded, process about 860 of 3000 frames each, in bursts with gaps of up to
4 s between processed frames (a fragment's close stalls the edge, which then skips to the newest
frame); their raw odometry drifts 0.3-0.8 m over five laps, the cloud's loops bring the trajectory
to an ATE of 7.9 cm, but the mesh has an F-score at 5 cm of only 0.23 against the room.

The measured figures are printed (``pytest -s``) and written to ``overload.json`` in the test's
tmp folder before the assertions, so a failing run still shows them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from edge_node.sources import RGBDFrame
from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from proto import Keys, NodeStatus, ProtoError, Telemetry, decode
from services.config import Settings
from services.orchestrator import LocalCluster, free_port
from services.runtime import query_statuses, zenoh_config

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.overload]

N_EDGES = 8
WIDTH, HEIGHT = 160, 120
FPS_HZ = 10.0
STREAM_S = 300.0
LAP_FRAMES = 600  # one lap (60 s, 6 degrees a second) of the room, rendered once, replayed lap after lap
STREAM_FRAMES = int(STREAM_S * FPS_HZ)  # each edge's camera frames
EDGE_OFFSET_FRAMES = 1  # edge i starts i frames later: eight close views the cloud can register
DROP_BEHIND_S = 0.5
FRAGMENT_FRAMES = 30  # 8 edges x 10 Hz / 30 = 2.7 fragments a second at the cloud
OUTBOX_MEMORY_BYTES = 4 * 1024 * 1024  # about 5 fragments of this scene
# The cloud's bounded queues (services/cloud.py CloudNode.__init__): fragments and offloaded frames.
CLOUD_INBOX_BOUND = 64
CLOUD_FRAMES_INBOX_BOUND = 256
SAMPLE_INTERVAL_S = 2.0
# One machine plays both sides: at equal priority the cloud gets 1/9 of the CPU against eight
# busy edges and falls behind by design of the test bench, not of the system (a real cloud has
# its own CPUs). The edges run niced, so the cloud, router and scheduler take the CPU they need
# first and the edges share what is left, dropping the frames they cannot keep up with.
EDGE_NICE = 10
DRAIN_S = 75.0
FINALIZE_S = 300.0  # after the last camera frame: the edges and the cloud must have caught up by then


def _lapped(src: SyntheticSource, n_frames: int) -> Iterator[RGBDFrame]:
    """``n_frames`` frames at the source's rate: its lap replayed with running indices and times."""
    lap = list(src)
    period_s = 1.0 / src.fps_hz
    for i in range(n_frames):
        f = lap[i % len(lap)]
        yield dataclasses.replace(f, index=i, timestamp_s=i * period_s)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SyntheticConfig.from_preset(
        "room", frames=LAP_FRAMES, laps=1.0, width=WIDTH, height=HEIGHT, fps_hz=FPS_HZ
    )
    src = SyntheticSource(cfg)
    out = tmp_path_factory.mktemp("overloadscene")
    n = STREAM_FRAMES + (N_EDGES - 1) * EDGE_OFFSET_FRAMES
    write_tum_folder(out, _lapped(src, n), fps_hz=FPS_HZ)
    return out


_EDGE_KEYS = (
    "frames_total",
    "frames_done",
    "frames_dropped",
    "frames_integrated",
    "frames_lost",
    "frames_offloaded",
    "fragments",
    "fragments_local",
    "fragments_remote",
    "fragments_acked",
    "fragments_unacked",
    "resends",
    "outbox_spilled_total",
    "outbox_peak_memory_bytes",
    "placement_switches",
    "mode",
    "fps",
    "frame_ms_p50",
)
_CLOUD_KEYS = (
    "fragments_received",
    "fragments_fused",
    "fragments_stored",
    "fragments_duplicate",
    "fragments_rejected",
    "frames_offloaded_received",
    "offload_sessions_open",
    "fuse_ms_mean",
    "registration_attempts",
    "fragment_to_mesh_ms_p95",
    "inbox",
    "backlog",
    "backlog_peak",
    "fragments_backlogged",
)


class _Sampler:
    """Peaks of every node's telemetry ``queue_depth`` and of the cloud's status ``inbox``."""

    def __init__(self) -> None:
        self.peak_queue_depth: dict[str, int] = {}
        self.telemetry_count = 0
        self.bad_telemetry = 0
        self.peak_cloud_inbox = 0
        self.peak_edge_unacked: dict[str, int] = {}
        self.peak_edge_memory_bytes: dict[str, int] = {}
        self.status_samples = 0
        self.last_cloud_queue_depth: int | None = None
        self._lock = threading.Lock()

    def on_telemetry(self, sample: zenoh.Sample) -> None:
        try:
            tel = decode(sample.payload.to_bytes(), Telemetry)
        except ProtoError:
            self.bad_telemetry += 1
            return
        with self._lock:
            self.telemetry_count += 1
            prev = self.peak_queue_depth.get(tel.node_id, 0)
            self.peak_queue_depth[tel.node_id] = max(prev, tel.queue_depth)
            if tel.role == "cloud":
                self.last_cloud_queue_depth = tel.queue_depth

    def on_statuses(self, st: dict[str, NodeStatus], edges: list[str]) -> None:
        self.status_samples += 1
        cloud = st.get("cloud")
        if cloud is not None:
            self.peak_cloud_inbox = max(self.peak_cloud_inbox, int(cloud.stats.get("inbox", 0)))
        for e in edges:
            if e in st:
                s = st[e].stats
                self.peak_edge_unacked[e] = max(
                    self.peak_edge_unacked.get(e, 0), int(s.get("fragments_unacked", 0))
                )
                self.peak_edge_memory_bytes[e] = max(
                    self.peak_edge_memory_bytes.get(e, 0), int(s.get("outbox_peak_memory_bytes", 0))
                )


def run_overload(scene: Path, work: Path, edges: list[str], stream_frames: int) -> dict[str, Any]:
    """Start the cluster, stream, sample, finalize; returns the figures (also in overload.json)."""
    port = free_port()
    s = Settings()
    s.zenoh.connect = [f"tcp/127.0.0.1:{port}"]
    s.cloud.output_dir = work / "out"
    s.cloud.store_path = work / "store" / "fragments.sqlite"
    s.cloud.mesh_interval_s = 10.0
    s.edge.realtime = True
    # The policy under test: a frame more than half a second late is dropped (and counted).
    s.edge.drop_behind_s = DROP_BEHIND_S
    # Eight edges fuse locally and stream fragments at one cloud (what this test loads); the
    # scheduler runs and its decisions are followed, but placement is fixed: with the scheduler
    # free, an overloaded host makes every option look too slow and the edges hand their
    # streams around (a finding for the scheduler, tested in tests/test_placement.py).
    s.scheduler.fixed_placement = "local"
    s.edge.params.fragment_frames = FRAGMENT_FRAMES
    s.edge.outbox_memory_bytes = OUTBOX_MEMORY_BYTES
    s.edge.spill_dir = work / "spill"
    s.edge.drain_timeout_s = DRAIN_S + 60.0
    s.run.edges = len(edges)
    keys = Keys(s.site)
    cluster = LocalCluster(s, work)
    sampler = _Sampler()
    session: zenoh.Session | None = None
    figures: dict[str, Any] = {}
    try:
        r = s.model_copy(deep=True)
        r.zenoh.mode, r.zenoh.connect, r.zenoh.listen = "router", [], [f"tcp/127.0.0.1:{port}"]
        cluster.start("router", "router", r)
        deadline = time.time() + 30
        while session is None:
            try:
                session = zenoh.open(zenoh_config(s.zenoh))
            except zenoh.ZError:
                assert time.time() < deadline, "router did not come up in 30 s"
                time.sleep(0.2)
        sub = session.declare_subscriber(keys.telemetry_all(), sampler.on_telemetry)
        cluster.start("scheduler", s.scheduler.id, s)
        cluster.start("cloud", s.cloud.id, s)
        _wait(session, keys, cluster, lambda st: {"cloud", "scheduler"} <= set(st), 60, "cloud+scheduler")
        for i, eid in enumerate(edges):
            es = s.model_copy(deep=True)
            es.edge.id, es.edge.dataset = eid, str(scene)
            es.edge.start = i * EDGE_OFFSET_FRAMES
            es.edge.stop = es.edge.start + stream_frames
            _renice(cluster.start("edge", eid, es).popen.pid)
        t_stream = time.time()
        _wait(session, keys, cluster, lambda st: set(edges) <= set(st), 60, "every edge up")
        for eid in edges:  # threads started before the first renice (nice is per thread on Linux)
            _renice(cluster.proc(eid).popen.pid)
        t_up = time.time()
        deadline = t_up + stream_frames / FPS_HZ + DRAIN_S
        st: dict[str, NodeStatus] = {}
        t_streamed: float | None = None
        while True:
            cluster.check_alive()
            # The cloud may answer late while Open3D holds the GIL (registration): 2 s.
            st = query_statuses(session, keys, timeout_s=2.0)
            sampler.on_statuses(st, edges)
            states = {e: st[e].state if e in st else "?" for e in edges}
            assert "error" not in states.values(), f"an edge failed: {states} (see {work}/logs)"
            if t_streamed is None and all(v in ("draining", "done") for v in states.values()):
                t_streamed = time.time()  # every edge has read its last camera frame
            if (
                all(v == "done" for v in states.values())
                and "cloud" in st
                and st["cloud"].stats.get("all_complete")
                and int(st["cloud"].stats.get("inbox", 1)) == 0
                and int(st["cloud"].stats.get("backlog", 1)) == 0
            ):
                break
            if time.time() > deadline:
                cloud_now = st["cloud"].stats if "cloud" in st else {}
                _dump(
                    work,
                    {
                        "timed_out": states,
                        "peak_queue_depth": sampler.peak_queue_depth,
                        "cloud": {k: cloud_now.get(k) for k in _CLOUD_KEYS},
                        "edges": {e: {k: st[e].stats.get(k) for k in _EDGE_KEYS} for e in edges if e in st},
                    },
                )
                raise AssertionError(
                    f"not finished {stream_frames / FPS_HZ + DRAIN_S:.0f} s after the edges came up: "
                    f"edge states {states}, cloud all_complete="
                    f"{st['cloud'].stats.get('all_complete') if 'cloud' in st else '?'}"
                )
            time.sleep(SAMPLE_INTERVAL_S)
        t_done = time.time()
        final: NodeStatus | None = None
        # Finalize re-fuses every fragment whose optimised pose moved (after an overload, most).
        for rep in session.get(keys.control("cloud", "finalize"), timeout=FINALIZE_S):
            if rep.ok is not None:
                final = decode(rep.ok.payload.to_bytes(), NodeStatus)
        assert final is not None, "the cloud did not answer finalize"
        st = query_statuses(session, keys, timeout_s=2.0)
        sub.undeclare()
        es = {e: st[e].stats for e in edges}
        cs = final.stats
        figures = {
            "edges": len(edges),
            "width": WIDTH,
            "height": HEIGHT,
            "camera_hz": FPS_HZ,
            "frames_per_edge": stream_frames,
            "startup_s": t_up - t_stream,
            "stream_and_drain_s": t_done - t_up,
            "streamed_s": (t_streamed - t_up) if t_streamed else None,
            "per_edge": {
                e: {k: es[e].get(k) for k in _EDGE_KEYS} | {"peak_unacked": sampler.peak_edge_unacked.get(e)}
                for e in edges
            },
            "cloud": {k: cs.get(k) for k in _CLOUD_KEYS}
            | {
                "loops": {k: v for k, v in cs.get("loop_closures", {}).items() if k != "pairs"},
                "optimisations": {k: v for k, v in cs.get("optimisations", {}).items() if k != "last"},
                "edges": {
                    e: {k: v.get(k) for k in ("fragments", "joined", "complete")}
                    for e, v in cs["edges"].items()
                },
            },
            "peak_queue_depth": dict(sampler.peak_queue_depth),
            "peak_cloud_inbox": sampler.peak_cloud_inbox,
            "last_cloud_queue_depth": sampler.last_cloud_queue_depth,
            "telemetry_samples": sampler.telemetry_count,
            "status_samples": sampler.status_samples,
            "edge_states": {e: st[e].state for e in edges},
        }
        _dump(work, figures)
        return figures
    finally:
        cluster.stop_all()
        if session is not None:
            session.close()


def _renice(pid: int) -> None:
    """Lower ``pid`` to ``EDGE_NICE``: its autogroup, and each of its threads.

    With autogroup scheduling (Linux's default) a process that started its own session, as every
    ``LocalCluster`` process does, is weighed by its autogroup's nice value, not its own; the
    threads' nice values still order the threads within it (and count where autogroup is off).
    """
    with contextlib.suppress(OSError):
        Path(f"/proc/{pid}/autogroup").write_text(f"{EDGE_NICE}\n")
    tasks = Path(f"/proc/{pid}/task")
    for tid in [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [pid]:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.setpriority(os.PRIO_PROCESS, tid, max(EDGE_NICE, os.getpriority(os.PRIO_PROCESS, tid)))


def _wait(
    session: zenoh.Session, keys: Keys, cluster: LocalCluster, cond: Any, timeout_s: float, what: str
) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        cluster.check_alive()
        if cond(query_statuses(session, keys, timeout_s=1.0)):
            return
        time.sleep(0.3)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for: {what}")


def _dump(work: Path, figures: dict[str, Any]) -> None:
    text = json.dumps(figures, indent=1, default=str)
    (work / "overload.json").write_text(text + "\n")
    print(f"\noverload figures ({work / 'overload.json'}):\n{text}")


def check_overload(figures: dict[str, Any]) -> None:
    """The overload contract, on the figures ``run_overload`` returned."""
    per_edge, cloud = figures["per_edge"], figures["cloud"]
    edges = list(per_edge)
    # Bounded queues, drained at the end.
    depth = figures["peak_queue_depth"]
    assert "cloud" in depth and figures["telemetry_samples"] > 0, "no cloud telemetry sampled"
    assert depth["cloud"] <= CLOUD_INBOX_BOUND + CLOUD_FRAMES_INBOX_BOUND, depth
    assert figures["peak_cloud_inbox"] <= CLOUD_INBOX_BOUND, figures["peak_cloud_inbox"]
    assert cloud["inbox"] == 0 and cloud["backlog"] == 0
    for e, pe in per_edge.items():
        assert pe["outbox_peak_memory_bytes"] <= OUTBOX_MEMORY_BYTES, (e, pe["outbox_peak_memory_bytes"])
        assert pe["fragments_unacked"] == 0, (e, pe)
    # Every fragment acknowledged, stored once and fused once.
    produced = {e: int(pe["fragments"]) for e, pe in per_edge.items()}
    assert all(n > 0 for n in produced.values()), produced
    for e in edges:
        # Fragments the cloud made from this edge's offloaded frames are not acked to it.
        assert per_edge[e]["fragments_acked"] >= per_edge[e]["fragments_local"], (e, per_edge[e])
        ce = cloud["edges"].get(e)
        assert ce is not None and ce["fragments"] == produced[e] and ce["complete"], (e, ce, produced[e])
    total = sum(produced.values())
    assert cloud["fragments_stored"] == total, (cloud["fragments_stored"], total)
    assert cloud["fragments_received"] == total, (cloud["fragments_received"], total)  # added once each
    joined = [e for e in edges if cloud["edges"][e]["joined"]]
    world = sum(produced[e] for e in joined)
    assert cloud["fragments_fused"] == world, (cloud["fragments_fused"], world, joined)
    assert cloud["fragments_rejected"] == 0
    # Frames: each camera frame processed (here or offloaded) or dropped by policy, and counted.
    missing = [e for e in edges if per_edge[e]["frames_dropped"] is None]
    assert not missing, (
        f"EdgeNode.stats() has no 'frames_dropped' (edges {missing}): the real-time frame-dropping "
        "policy (drop frames when an edge falls behind its camera, counted) has not landed in "
        "services/edge.py"
    )
    for e, pe in per_edge.items():
        assert pe["frames_total"] == figures["frames_per_edge"], (e, pe)
        # frames_done counts the frames handled (fused here or offloaded), frames_dropped the rest.
        assert int(pe["frames_done"]) + int(pe["frames_dropped"]) == pe["frames_total"], (
            f"{e}: {pe['frames_done']} frames handled + {pe['frames_dropped']} dropped != "
            f"{pe['frames_total']} camera frames"
        )
        assert int(pe["frames_done"]) > 0, (e, pe)


def test_eight_edges_five_minutes(scene: Path, tmp_path: Path) -> None:
    edges = [f"edge{i}" for i in range(N_EDGES)]
    figures = run_overload(scene, tmp_path, edges, STREAM_FRAMES)
    check_overload(figures)
