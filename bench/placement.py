"""Issue 5: placement under emulated conditions — every fixed placement against the scheduler.

Each scenario is a small cluster (``services.orchestrator.run_local``: router, scheduler, cloud
and edges as processes over Zenoh) replaying the same synthetic frames in real time (the camera's
frame rate, no frame dropped, so every run fuses every frame and falling behind shows as a longer
run). It is run four times: ``local`` (every edge fuses its own frames), ``peer`` (the camera
edges offload their frames to the scenario's peer edge, which fuses them and relays the
fragments), ``cloud`` (frames go to the cloud's fusion worker) and ``scheduled`` (the scheduler
decides, live, from telemetry). Where the scenario has a peer with an uplink of its own on the
camera's local network, a reference run ``cloud-via-peer`` follows: fixed placement
``cloud-via:<peer>`` (the cloud's work, the frames carried over the peer's uplink). It is not one
of the issue's three fixed placements, so it is not in the JSON's rows nor in the targets; it is
printed (marked as a reference) and kept in the details file, so that what the scheduler gains
from that route is seen beside the route held for the whole run.

Emulated conditions, per edge (``EdgeSection``): the uplink is a token bucket on every payload
the edge puts (``link_rate_limit_bps``, ``link_rate_schedule`` for a mid-run drop), frames to a
peer cross a separate local-network bucket (``lan_rate_limit_bps``), and a weak CPU is a
duty-cycle throttle (``cpu_share``: after each stretch of compute the edge stalls
``busy·(1 − share)/share``). This machine has no RAPL or cpufreq: energy is modelled from the
device profiles and measured times, never measured.

Figures of one run:

- ``seconds`` (makespan): the slowest camera edge's time from its first frame until its last
  frame was processed (for offloaded frames, until the peer or cloud closed the session);
- energy: a camera edge spends ``P_idle·(makespan − T_exec) + P_active·T_exec + radio·bytes``.
  ``T_exec`` is measured as the CPU time of the node's compute thread (``time.thread_time``
  around each frame's tracking and fusion, encoding, serving a peer's frame), divided by the
  node's ``cpu_share`` (a throttled device is busy ``1/share`` times as long), not as wall
  time: all the emulated nodes share this host's two cores, and a frame's wall time grows with
  whatever else holds the cores at that moment (40 frames of the 160×120 room: 1.2 s of thread
  CPU alone and beside two busy loops, while the wall time went from 1.7 s to 4.0 s), which
  made the cloud worker's energy differ by a third between two runs that offloaded the same
  frames (22.7 J and 30.4 J, weak-edge-fast-link, fixed cloud and scheduled).
  Open3D's TBB helper threads are not in the figure (about 0.3 of this pipeline's CPU here),
  alike for every node and placement; the wall time is kept in the details file; a node that
  only serves others (the peer, the cloud) is counted for its work, ``P_active·T_busy +
  radio·bytes`` — its idle power is paid in every placement alike and is not this run's cost,
  as in the scheduler's cost model (the cloud: its offload worker's time; its fusion of fragments
  into the map is the same work in every placement and is reported beside, in the details file);
  ``energy_j`` is the sum, ``edp_js = energy_j · makespan`` (the makespan is wall time);
- ``frame_ms_p50/p95``: the worst camera edge's per-frame time on the edge: track + fuse when
  local, encode + uplink transfer when offloaded (the remote fusion is not in it);
- ``bytes``: every byte the edges put on the wire (frames, fragments, relays, resends, and the
  32 KiB probe per emulated link each camera edge sends at start to measure it);
- ``ate_rmse_m``, ``rmse_m`` and ``fscore`` (5 cm): ``services.evaluate`` against the synthetic
  scene's ground truth.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

import bench.common as common
from scheduler.profiles import load_profile
from services.config import Settings
from services.orchestrator import RunError, run_local

__all__ = [
    "PLACEMENTS",
    "REFERENCES",
    "ROW_KEYS",
    "SCENARIOS",
    "EdgeSpec",
    "PlacementBenchError",
    "Scenario",
    "row_from_report",
    "run_placement_bench",
    "run_scenario",
]

PLACEMENTS = ("local", "peer", "cloud", "scheduled")
#: Fixed placements run beside, for reference, where a scenario names them (``Scenario.references``).
REFERENCES = ("cloud-via-peer",)
ROW_KEYS = (
    "placement",
    "ate_rmse_m",
    "rmse_m",
    "fscore",
    "frame_ms_p50",
    "frame_ms_p95",
    "energy_j",
    "edp_js",
    "bytes",
)


class PlacementBenchError(ValueError):
    """An unknown scenario or a bad frame count."""


@dataclass(frozen=True)
class EdgeSpec:
    """One edge of a scenario: its device profile and emulated conditions.

    ``link_drop`` is ``(fraction, bps)``: the uplink falls to ``bps`` at that fraction of the
    camera's duration. ``camera`` False: an idle edge that only serves peers.
    """

    profile: str
    cpu_share: float = 1.0
    link_bps: float = 100e6
    lan_bps: float | None = None
    link_drop: tuple[float, float] | None = None
    battery_pct: float | None = None
    camera: bool = True


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    edges: tuple[EdgeSpec, ...]
    peer: str  # the edge id the fixed "peer" placement offloads to
    frames: int = 80
    fps_hz: float = 10.0
    width: int = 160
    height: int = 120
    static: bool = True
    references: tuple[str, ...] = ()

    @property
    def edge_ids(self) -> list[str]:
        return [f"edge{i}" for i in range(len(self.edges))]

    @property
    def cameras(self) -> list[str]:
        return [e for e, spec in zip(self.edge_ids, self.edges, strict=True) if spec.camera]


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "weak-edge-fast-link",
            "a Jetson-class camera at half the host's speed on 100 Mbit/s, 320x240 frames at 15 Hz "
            "(its own tracking and fusion, about 85 ms a frame, take longer than the camera's 67 ms); "
            "an idle laptop peer",
            (EdgeSpec("jetson-orin-nano", cpu_share=0.5), EdgeSpec("laptop-cpu", camera=False)),
            peer="edge1",
            width=320,
            height=240,
            # 15 Hz, not 10 (until 2026-12-24): since the compiled kernels the half-speed edge
            # tracks and fuses a 320x240 frame in 81-88 ms (p50), so at 10 Hz it nearly kept up
            # (8.9 s for 8 s of frames) and was no longer weak for the work.
            fps_hz=15.0,
        ),
        Scenario(
            "strong-edge-slow-link",
            "a laptop camera at full speed behind a 2 Mbit/s link; an idle Jetson peer behind it too",
            (
                EdgeSpec("laptop-cpu", link_bps=2e6),
                EdgeSpec("jetson-orin-nano", cpu_share=0.5, link_bps=2e6, camera=False),
            ),
            peer="edge1",
        ),
        Scenario(
            "low-battery",
            "a Jetson-class camera at 15 % battery, 0.6 of the host's speed, 50 Mbit/s, 320x240 "
            "frames; an idle laptop peer",
            (
                EdgeSpec("jetson-orin-nano", cpu_share=0.6, link_bps=50e6, battery_pct=15.0),
                EdgeSpec("laptop-cpu", camera=False),
            ),
            peer="edge1",
            width=320,
            height=240,
        ),
        Scenario(
            "two-edges-one-idle-peer",
            "two Raspberry-Pi-class cameras at half speed behind 2 Mbit/s uplinks, with a 100 Mbit/s "
            "local network to an idle bench-host-class peer",
            (
                EdgeSpec("raspberry-pi-5", cpu_share=0.5, link_bps=2e6, lan_bps=100e6),
                EdgeSpec("raspberry-pi-5", cpu_share=0.5, link_bps=2e6, lan_bps=100e6),
                EdgeSpec("bench-host", link_bps=100e6, camera=False),
            ),
            peer="edge2",
        ),
        Scenario(
            "link-drops-mid-run",
            "a Jetson-class camera at half the host's speed, 320x240 frames; its 100 Mbit/s uplink "
            "falls to 2 Mbit/s halfway (a frame packet is about 76 kB: 2 Mbit/s carries about 3 of "
            "the camera's 10 a second); a laptop peer on the camera's 100 Mbit/s local network, "
            "with its own 100 Mbit/s uplink, which does not drop",
            (
                EdgeSpec("jetson-orin-nano", cpu_share=0.5, link_drop=(0.5, 2e6), lan_bps=100e6),
                EdgeSpec("laptop-cpu", camera=False),
            ),
            peer="edge1",
            width=320,
            height=240,
            static=False,
            references=("cloud-via-peer",),
        ),
    )
}


@dataclass
class _Run:
    row: dict[str, Any]
    details: dict[str, Any] = field(default_factory=dict)


def scene_dir(scenario: Scenario, frames: int, cache: Path) -> Path:
    """The synthetic room for ``scenario`` as a TUM folder (rendered once, then reused)."""
    from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
    from edge_node.sources.tum import write_tum_folder

    out = cache / f"room-{frames}f-{scenario.width}x{scenario.height}-{scenario.fps_hz:g}hz"
    if not (out / "groundtruth.txt").is_file():
        cfg = SyntheticConfig.from_preset(
            "room",
            frames=frames,
            laps=1.0,
            width=scenario.width,
            height=scenario.height,
            fps_hz=scenario.fps_hz,
        )
        src = SyntheticSource(cfg)
        write_tum_folder(out, src, fps_hz=src.fps_hz, gt_mesh=src.visible_mesh())
    return out


def settings_for(scenario: Scenario, placement: str, frames: int) -> Settings:
    """The run's settings: the scenario's edges, and a fixed placement unless ``scheduled``."""
    if placement not in PLACEMENTS + REFERENCES:
        raise PlacementBenchError(f"placement must be one of {PLACEMENTS + REFERENCES}, got {placement!r}")
    s = Settings()
    s.run.quiet = True
    s.run.timeout_s = 300
    s.telemetry_interval_s = 0.5
    s.edge.realtime = True
    s.edge.drop_behind_s = None  # every frame is fused: quality compares like for like
    s.edge.params.fragment_frames = 10
    s.cloud.mesh_interval_s = 1e6  # one mesh, at the end: meshing is not what is compared
    s.scheduler.decide_interval_s = 0.25
    # Measured times on this shared 2-core host wander by tens of per cent between seconds, and
    # a switch costs a session hand-over: a wider margin and a longer dwell than the defaults.
    s.scheduler.hysteresis = 0.25
    s.scheduler.min_dwell_s = 4.0
    s.scheduler.fixed_placement = {
        "local": "local",
        "cloud": "cloud",
        "peer": f"peer:{scenario.peer}",
        "cloud-via-peer": f"cloud-via:{scenario.peer}",
        "scheduled": None,
    }[placement]
    cams = scenario.cameras
    per_cam = [frames // len(cams) + (1 if i < frames % len(cams) else 0) for i in range(len(cams))]
    counts = iter(per_cam)
    s.run.edge_frames = [next(counts) if spec.camera else 0 for spec in scenario.edges]
    camera_s = max(per_cam) / scenario.fps_hz
    overrides: dict[str, dict[str, Any]] = {}
    for eid, spec in zip(scenario.edge_ids, scenario.edges, strict=True):
        o: dict[str, Any] = {
            "profile": spec.profile,
            "cpu_share": spec.cpu_share,
            "link_rate_limit_bps": spec.link_bps,
            "lan_rate_limit_bps": spec.lan_bps,
            "battery_pct": spec.battery_pct,
        }
        if spec.link_drop is not None:
            frac, bps = spec.link_drop
            o["link_rate_schedule"] = [(frac * camera_s, bps)]
        overrides[eid] = o
    s.run.edge_overrides = overrides
    return s


def row_from_report(report: dict[str, Any], placement: str, cameras: list[str]) -> _Run:
    """The bench's row (and its details) from a run's report.json (see the module docstring)."""
    per_edge = report["per_edge"]
    makespan_s = max(float(per_edge[e]["seconds"] or 0.0) for e in cameras)
    energy: dict[str, float] = {}
    for eid, st in per_edge.items():
        prof = load_profile(st["profile"])
        t_exec = float(st["energy_model"]["t_exec_s"])
        radio = prof.radio_j_per_byte * float(st["bytes_sent"] or 0)
        if eid in cameras:
            energy[eid] = prof.p_idle_w * max(0.0, makespan_s - t_exec) + prof.p_active_w * t_exec + radio
        else:
            energy[eid] = prof.p_active_w * t_exec + radio
    cloud = report["cloud"]
    cloud_prof = load_profile(cloud.get("profile") or "bench-host")
    # The cloud's offload worker (tracking + fusing offloaded frames) is this placement's cost;
    # storing, registering and fusing the fragments into the map is the same work whoever made
    # them, so it is reported beside, not compared (its time varies with the pose-graph's
    # re-fusions, not with the placement).
    energy["cloud"] = cloud_prof.p_active_w * float(cloud.get("offload_busy_s") or 0.0)
    # (cloud busy_s is wall time and includes the offload worker's wall time, given apart as
    # offload_wall_busy_s; wall time on a shared host, so for scale only.)
    offload_wall_s = cloud.get("offload_wall_busy_s")
    if offload_wall_s is None:  # a report from before offload_wall_busy_s
        offload_wall_s = cloud.get("offload_busy_s")
    map_j = cloud_prof.p_active_w * max(0.0, float(cloud.get("busy_s") or 0.0) - float(offload_wall_s or 0.0))
    total_j = sum(energy.values())
    acc = report.get("accuracy") or {}
    row = {
        "placement": placement,
        "ate_rmse_m": acc.get("ate_rmse_m"),
        "rmse_m": acc.get("rmse_m"),
        "fscore": acc.get("fscore"),
        "frame_ms_p50": max(float(per_edge[e]["frame_ms_p50"]) for e in cameras),
        "frame_ms_p95": max(float(per_edge[e]["frame_ms_p95"]) for e in cameras),
        "energy_j": total_j,
        "edp_js": total_j * makespan_s,
        "bytes": int(report["network"]["bytes_total"]),
    }
    sched = report.get("scheduler") or {}
    details = {
        "placement": placement,
        "seconds": makespan_s,
        "energy_by_node_j": energy,
        "frames_offloaded": {e: per_edge[e].get("frames_offloaded") for e in cameras},
        "frames_to_peer": {e: per_edge[e].get("frames_to_peer") for e in cameras},
        "frames_via_peer": {e: per_edge[e].get("frames_via_peer") for e in cameras},
        "placement_switches": {e: per_edge[e].get("placement_switches") for e in cameras},
        "final_placement": {e: per_edge[e].get("placement") for e in cameras},
        "link_rate_bps_measured": {e: per_edge[e].get("link_rate_bps") for e in per_edge},
        "scheduler_changes": sched.get("placement_changes"),
        "fragments_fused": cloud.get("fragments_fused"),
        "cloud_map_fusion_j_not_compared": map_j,
        "t_exec_wall_s": {e: per_edge[e]["energy_model"].get("t_exec_wall_s") for e in per_edge},
        "t_exec_cpu_s": {e: per_edge[e]["energy_model"]["t_exec_s"] for e in per_edge},
        "cloud_offload_cpu_s": cloud.get("offload_busy_s"),
        "energy_source": "modelled (no RAPL on this machine); T_exec = thread CPU time",
    }
    return _Run(row, details)


def run_scenario(
    scenario: Scenario,
    out_dir: Path,
    *,
    frames: int | None = None,
    placements: tuple[str, ...] = PLACEMENTS,
    console: Console | None = None,
    repeats: int = 1,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run one scenario under each placement; returns (the JSON entry, its details).

    ``repeats`` > 1: every placement is run that many times, interleaved (local, peer, cloud,
    scheduled, local, ...: a slow spell of the shared host falls on every placement alike), and
    each row is the run with the median EDP (the lower median for an even count), a failed run
    ranking above every EDP (when the median falls on a failure the row is a failure); the
    details keep every run's EDP, energy and makespan (``repeats``).
    """
    console = console or Console(stderr=True)
    n = frames or scenario.frames
    if n < 2 * len(scenario.cameras):
        raise PlacementBenchError(f"--frames must be at least {2 * len(scenario.cameras)}, got {n}")
    if repeats < 1:
        raise PlacementBenchError(f"--repeats must be at least 1, got {repeats}")
    scene = scene_dir(scenario, n, out_dir / "scenes")
    refs = [p for p in scenario.references if placements == PLACEMENTS]
    order = (*placements, *refs)
    done: dict[str, list[_Run | str]] = {p: [] for p in order}
    for k in range(repeats):
        for placement in order:
            tag = f" (run {k + 1} of {repeats})" if repeats > 1 else ""
            console.print(f"[bold]{scenario.name}[/bold]: {placement}{tag} ...", highlight=False)
            run_dir = out_dir / scenario.name / placement
            if repeats > 1:
                run_dir = run_dir / f"run{k + 1}"
            try:
                report = run_local(
                    settings_for(scenario, placement, n), str(scene), run_dir, n_edges=len(scenario.edges)
                )
            except RunError as e:  # one failed run is reported as such; the others still count
                console.print(f"[red]{scenario.name} / {placement} failed: {e}[/red]")
                done[placement].append(str(e))
                continue
            done[placement].append(row_from_report(report, placement, scenario.cameras))
    rows, details = [], []
    for placement in order:
        ok = sorted((r for r in done[placement] if isinstance(r, _Run)), key=lambda r: r.row["edp_js"])
        errors = [r for r in done[placement] if isinstance(r, str)]
        k_median = (len(done[placement]) - 1) // 2  # failures rank last
        if k_median >= len(ok):
            rows.append({k: (placement if k == "placement" else None) for k in ROW_KEYS})
            details.append(
                {
                    "placement": placement,
                    "error": errors[0],
                    "failed_runs": len(errors),
                    "energy_by_node_j": {},
                }
            )
            continue
        median = ok[k_median]
        median.details["row"] = median.row
        if repeats > 1:
            median.details["median_of"] = len(done[placement])
            median.details["failed_runs"] = len(errors)
            median.details["repeats"] = [
                {"edp_js": r.row["edp_js"], "energy_j": r.row["energy_j"], "seconds": r.details["seconds"]}
                if isinstance(r, _Run)
                else {"error": r}
                for r in done[placement]
            ]
        rows.append(median.row)
        details.append(median.details)
    main = [r for r in rows if r["placement"] in PLACEMENTS]
    reference_runs = [d for d in details if d["placement"] in REFERENCES]
    runs = [d for d in details if d["placement"] not in REFERENCES]
    return {"scenario": scenario.name, "rows": main}, {
        "scenario": scenario.name,
        "description": scenario.description,
        "frames": n,
        "fps_hz": scenario.fps_hz,
        "resolution": [scenario.width, scenario.height],
        "edges": {e: spec.__dict__ for e, spec in zip(scenario.edge_ids, scenario.edges, strict=True)},
        "runs": runs,
        "references": reference_runs,
        "targets": targets(main, static=scenario.static),
    }


def targets(rows: list[dict[str, Any]], *, static: bool) -> dict[str, Any]:
    """The issue's targets, checked on the measured rows (never assumed)."""
    by = {r["placement"]: r for r in rows}
    fixed = [by[p] for p in ("local", "peer", "cloud") if p in by and by[p]["edp_js"] is not None]
    if "scheduled" not in by or by["scheduled"]["edp_js"] is None or not fixed:
        return {}
    sch = by["scheduled"]
    best = min(fixed, key=lambda r: r["edp_js"])
    worst = max(fixed, key=lambda r: r["edp_js"])
    best_f = max((r["fscore"] for r in fixed if r["fscore"] is not None), default=None)
    out: dict[str, Any] = {
        "best_fixed": best["placement"],
        "edp_ratio_to_best": sch["edp_js"] / best["edp_js"],
        "edp_ratio_to_worst": sch["edp_js"] / worst["edp_js"],
        "fscore_gap_to_best": (best_f - sch["fscore"])
        if best_f is not None and sch["fscore"] is not None
        else None,
    }
    if static:
        out["met"] = out["edp_ratio_to_best"] <= 1.05 and out["edp_ratio_to_worst"] <= 0.5
    else:
        out["met"] = out["edp_ratio_to_best"] <= 0.7
    if out["fscore_gap_to_best"] is not None:
        out["met"] = out["met"] and out["fscore_gap_to_best"] <= 0.02
    return out


def print_table(entry: dict[str, Any], details: dict[str, Any], console: Console) -> None:
    t = Table(title=f"placement: {entry['scenario']} ({details['description']})")
    for col in (
        "placement",
        "ATE m",
        "RMSE m",
        "F@5cm",
        "p50 ms",
        "p95 ms",
        "energy J (per node)",
        "EDP J·s",
        "bytes",
    ):
        t.add_column(col, justify="left" if col.startswith(("placement", "energy")) else "right")
    refs = details.get("references") or []
    pairs = list(zip(entry["rows"], details["runs"], strict=True))
    pairs += [(d.get("row") or {"placement": d["placement"], "edp_js": None}, d) for d in refs]
    for row, d in pairs:
        if d["placement"] in REFERENCES:
            row = {**row, "placement": f"{row['placement']} (reference)"}
        if row["edp_js"] is None:
            t.add_row(row["placement"], *(["failed"] + [""] * 7))
            continue
        per_node = ", ".join(f"{k} {v:.1f}" for k, v in d["energy_by_node_j"].items())
        t.add_row(
            row["placement"],
            common.fmt(row["ate_rmse_m"], ".4f"),
            common.fmt(row["rmse_m"], ".4f"),
            common.fmt(row["fscore"], ".3f"),
            common.fmt(row["frame_ms_p50"], ".1f"),
            common.fmt(row["frame_ms_p95"], ".1f"),
            f"{row['energy_j']:.1f} ({per_node})",
            common.fmt(row["edp_js"], ".1f"),
            common.fmt(row["bytes"], ",d"),
        )
    console.print(t)
    tg = details.get("targets") or {}
    if tg:
        console.print(
            f"scheduled/best fixed ({tg['best_fixed']}) EDP {tg['edp_ratio_to_best']:.3f}, "
            f"scheduled/worst {tg['edp_ratio_to_worst']:.3f}, F-score gap "
            f"{common.fmt(tg['fscore_gap_to_best'], '.3f')}: targets {'met' if tg['met'] else 'NOT met'}",
            highlight=False,
        )
    for d in refs:
        if d.get("row") and d["row"]["edp_js"] and tg:
            by = {r["placement"]: r["edp_js"] for r in entry["rows"]}
            ref_edp = d["row"]["edp_js"]
            console.print(
                f"reference {d['placement']} (not one of the fixed placements compared): EDP "
                f"{ref_edp / by[tg['best_fixed']]:.3f} of the best fixed; scheduled/reference "
                f"{by['scheduled'] / ref_edp:.3f}",
                highlight=False,
            )


def write_chart(entries: list[dict[str, Any]], path: Path) -> None:
    """EDP and energy per placement, one panel per scenario (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(entries), figsize=(4.2 * len(entries), 3.6), squeeze=False)
    for ax, entry in zip(axes[0], entries, strict=True):
        names = [r["placement"] for r in entry["rows"]]
        edp = [r["edp_js"] or 0.0 for r in entry["rows"]]
        colors = ["#4c72b0" if n != "scheduled" else "#dd8452" for n in names]
        ax.bar(names, edp, color=colors)
        ax.set_title(entry["scenario"], fontsize=9)
        ax.set_ylabel("EDP (J·s, modelled)")
        for i, r in enumerate(entry["rows"]):
            label = "failed" if r["energy_j"] is None else f"{r['energy_j']:.0f} J"
            ax.text(i, edp[i], label, ha="center", va="bottom", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_placement_bench(
    scenario: str,
    json_out: Path,
    *,
    frames: int | None = None,
    out_dir: Path | None = None,
    quiet: bool = False,
    repeats: int = 1,
) -> dict[str, Any] | list[dict[str, Any]]:
    """``edgerecon bench placement``: run, print, write the JSON, its details and a bar chart."""
    names = list(SCENARIOS) if scenario == "all" else [scenario]
    for name in names:
        if name not in SCENARIOS:
            raise PlacementBenchError(f"unknown scenario {name!r}: one of {', '.join(SCENARIOS)} or 'all'")
    # Every scenario's frames checked first, not after the ones before it have run.
    for name in names:
        need = 2 * len(SCENARIOS[name].cameras)
        if frames is not None and frames < need:
            raise PlacementBenchError(f"--frames must be at least {need} for {name}, got {frames}")
    json_out = Path(json_out)
    out_dir = Path(out_dir) if out_dir is not None else json_out.with_name(f"{json_out.stem}-runs")
    console = Console(stderr=True, quiet=quiet)
    entries, details = [], []
    for name in names:
        entry, det = run_scenario(SCENARIOS[name], out_dir, frames=frames, console=console, repeats=repeats)
        entries.append(entry)
        details.append(det)
        print_table(entry, det, console)
    result: dict[str, Any] | list[dict[str, Any]] = entries if scenario == "all" else entries[0]
    common.write_json(json_out, result) if isinstance(result, dict) else _write_list(json_out, result)
    side = {"machine": common.machine_info(), "scenarios": details}
    common.write_json(json_out.with_name(f"{json_out.stem}.details.json"), side)
    write_chart(entries, json_out.with_suffix(".png"))
    return result


def _write_list(path: Path, data: list[dict[str, Any]]) -> None:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(common.json_safe(data), indent=2, allow_nan=False) + "\n")
