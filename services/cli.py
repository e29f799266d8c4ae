"""The ``edgerecon`` command line."""

from __future__ import annotations

import json
import os
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

# OpenBLAS's idle worker threads fight Open3D's kernels for the cores (measured: 80x slower
# small matmuls on 2 vCPUs); set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="Distributed edge/cloud 3-D reconstruction."
)
console = Console(stderr=True)


class Role(StrEnum):
    router = "router"
    edge = "edge"
    cloud = "cloud"
    scheduler = "scheduler"


def _fail(msg: str) -> None:
    """One line, exit status 2, no traceback: for bad arguments and bad datasets."""
    console.print(f"[red]error:[/red] {escape(msg)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _validation_line(e) -> str:
    """A pydantic ValidationError's first error in one line: where, and what is wrong."""
    err = e.errors()[0]
    return f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}"


def _settings(config: Path | None, overrides: dict[str, Any]):
    from pydantic import ValidationError

    from services.config import load_settings

    try:
        return load_settings(config, overrides)
    except ValidationError as e:
        _fail(f"invalid configuration: {_validation_line(e)}")
    except ValueError as e:
        _fail(str(e))


def _writable_file(path: Path | None, what: str = "--json") -> None:
    """Fail before any work if ``path`` cannot be written: not a folder, writable if it exists,
    and its nearest existing folder writable (the folders missing below it are made when the
    file is written)."""
    if path is None:
        return
    if path.is_dir():
        _fail(f"{what} {path}: is a folder, not a file")
    if path.exists() and not os.access(path, os.W_OK):
        _fail(f"{what} {path}: the file is not writable")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        _fail(f"{what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        _fail(f"{what} {path}: folder {parent} is not writable")


ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="JSON config file")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="no progress display (for CI)")]


def _print_summary(report: dict[str, Any]) -> None:
    t = Table(title="edgerecon run")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_row("frames", str(report["frames"]))
    t.add_row("edges", str(report["edges"]))
    t.add_row("seconds", f"{report['seconds']:.1f}")
    for eid, e in report["per_edge"].items():
        t.add_row(f"{eid} fps / p95 ms", f"{e['fps']:.1f} / {e['frame_ms_p95']:.1f}")
        # Frames a run did not fuse: dropped (late, or missed by a live source) or lost by tracking.
        dropped = int(e.get("frames_dropped") or 0) + int(e.get("frames_dropped_source") or 0)
        lost = int(e.get("frames_lost") or 0)
        if dropped or lost:
            t.add_row(f"{eid} frames dropped / lost", f"{dropped} / {lost}")
    c = report["cloud"]
    t.add_row("fragments received / fused", f"{c['fragments_received']} / {c['fragments_fused']}")
    joined = [e for e, v in c["edges"].items() if v["joined"]]
    t.add_row("edges in the world frame", ", ".join(joined))
    n = report["network"]
    t.add_row("bytes sent / raw RGB-D", f"{n['bytes_total']:,} / {n['raw_rgbd_bytes']:,}")
    t.add_row("energy (modelled) J", f"{report['energy']['total_j']:.1f}")
    acc = report.get("accuracy") or {}
    for k in ("ate_rmse_m", "chamfer_m", "fscore", "rmse_m"):
        if acc.get(k) is not None:
            t.add_row(k, f"{acc[k]:.4f}")
    Console().print(t)


def _run(settings, dataset: str, out: Path, edges: int) -> None:
    from edge_node.sources import SourceError
    from services.orchestrator import RunConfigError, RunError, run_local

    try:
        report = run_local(settings, dataset, out, n_edges=edges)
    except (SourceError, RunConfigError) as e:  # a source that cannot be read, bad run settings
        _fail(str(e))
    except RunError as e:
        console.print(f"[red]run failed:[/red] {escape(str(e))}")
        raise typer.Exit(1) from None
    except KeyboardInterrupt:  # (run_local has stopped every service by now)
        console.print(
            f"interrupted: the run's services are stopped; {escape(str(out))} holds an incomplete run "
            "(the next run there clears it)"
        )
        raise typer.Exit(130) from None
    _print_summary(report)
    console.print(f"wrote {escape(str(out))}/mesh.ply, trajectory.txt, report.json, report.html, config.json")
    verdict, empty = _reconstruction_verdict(report, out / "mesh.ply")
    if verdict:
        console.print(f"[{'red' if empty else 'yellow'}]{escape(verdict)}[/]")
    if empty:
        raise typer.Exit(1)


def _reconstruction_verdict(report: dict[str, Any], mesh_path: Path) -> tuple[str, bool]:
    """A line for a run that made little or nothing, and whether it made nothing (an empty
    mesh: the run fails). Its cause is in the edges' logs; the counts say which."""
    from evaluation.mesh import ply_vertex_count

    frames = int(report.get("frames") or 0)
    lost = sum(int(e.get("frames_lost") or 0) for e in report["per_edge"].values())
    no_depth = sum(int(e.get("frames_no_depth") or 0) for e in report["per_edge"].values())
    counts = f"{lost} of {frames} frames lost by tracking, {no_depth} with no depth in range"
    if ply_vertex_count(mesh_path) == 0:
        return (
            f"no reconstruction: the mesh is empty ({counts}; a dataset's depth_scale or a covered lens? "
            f"see {mesh_path.parent}/run/logs/edge*.log)",
            True,
        )
    if frames and lost > frames / 2:
        return f"most frames were not tracked ({counts}): the mesh holds little of the scene", False
    return "", False


def lap_warning(frames: int, laps: float) -> str:
    """Why ``demo``'s scene will not track, or "": fewer than half the default's 120 frames a lap."""
    per_lap = frames / laps
    if per_lap >= 60:
        return ""
    return (
        f"{frames} frames over {laps:g} laps is {per_lap:.0f} frames a lap (the default: 120); steps "
        f"that long are lost by tracking, and the map with them: give more --frames or fewer --laps "
        f"(e.g. --laps {max(0.1, frames / 120):.2g})"
    )


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="output directory")] = Path("out/demo"),
    frames: Annotated[int, typer.Option(help="frames to render", min=10)] = 240,
    laps: Annotated[float, typer.Option(help="times the camera circles the room", min=0.1)] = 2.0,
    edges: Annotated[
        int | None, typer.Option(help="edge processes (default: run.edges, 2)", min=1, max=64)
    ] = None,
    preset: Annotated[str, typer.Option(help="synthetic scene preset")] = "room",
    config: ConfigOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Render the built-in synthetic scene and reconstruct it with every service on this machine."""
    from pydantic import ValidationError

    from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
    from edge_node.sources.tum import write_tum_folder
    from services.orchestrator import check_output_dir, check_run_settings, mark_output_dir

    settings = _settings(config, {"run": {"quiet": True}} if quiet else {})
    n_edges = edges or settings.run.edges
    try:
        cfg = SyntheticConfig.from_preset(preset, frames=frames, laps=laps)
        check_run_settings(settings, frames, n_edges)
        check_output_dir(out, also=("scene",))  # (rendered into: not a folder of someone else's)
        mark_output_dir(out)  # before rendering: a render cut short leaves the run's folder
    except ValidationError as e:
        _fail(f"invalid scene: {_validation_line(e)}")
    except ValueError as e:  # an unknown preset; the run's settings (RunConfigError); --out
        _fail(str(e))
    warning = lap_warning(frames, laps)
    if warning:
        console.print(f"[yellow]warning:[/yellow] {warning}", highlight=False)
    scene_dir = out / "scene"
    console.print(
        f"rendering synthetic scene '{escape(preset)}' ({frames} frames) to {escape(str(scene_dir))}"
    )
    src = SyntheticSource(cfg)
    write_tum_folder(
        scene_dir,
        src,
        fps_hz=src.fps_hz,
        gt_mesh=src.visible_mesh(),
        gt_mesh_full=src.scene_mesh(),
    )
    _run(settings, str(scene_dir), out, n_edges)


@app.command()
def run(
    dataset: Annotated[str, typer.Option("--dataset", "-d", help="TUM-layout folder, or 'synthetic'")],
    out: Annotated[Path, typer.Option("--out", "-o", help="output directory")] = Path("out/run"),
    edges: Annotated[
        int | None,
        typer.Option(help="edge processes, each takes a part (default: run.edges, 2)", min=1, max=64),
    ] = None,
    config: ConfigOpt = None,
    quiet: QuietOpt = False,
    tls: Annotated[bool, typer.Option(help="mutual TLS and access control between the processes")] = False,
    seal: Annotated[
        bool, typer.Option(help="seal fragments and frames end to end (ChaCha20-Poly1305, a fresh key)")
    ] = False,
) -> None:
    """Reconstruct a dataset with router, scheduler, cloud and N edges as processes on this machine."""
    from edge_node.sources import SourceError, open_source
    from services.orchestrator import recording_of

    run_over = {**({"quiet": True} if quiet else {}), **({"tls": True} if tls else {})}
    settings = _settings(config, {"run": run_over | ({"seal": True} if seal else {})})
    n_edges = edges or settings.run.edges
    try:
        n_frames = len(open_source(recording_of(dataset)))
    except SourceError as e:
        _fail(str(e))
    if n_frames < n_edges and settings.run.edge_frames is None:
        _fail(f"{dataset}: {n_frames} frame(s) cannot be split over {n_edges} edges (use --edges {n_frames})")
    _run(settings, dataset, out, n_edges)


@app.command()
def serve(
    role: Annotated[Role, typer.Argument(help="which service to run")],
    config: ConfigOpt = None,
    node_id: Annotated[str | None, typer.Option("--id", help="node id (overrides the config)")] = None,
    mode: Annotated[str | None, typer.Option(help="zenoh mode: peer, client or router")] = None,
    connect: Annotated[list[str] | None, typer.Option(help="zenoh endpoint to connect to")] = None,
    listen: Annotated[list[str] | None, typer.Option(help="zenoh endpoint to listen on")] = None,
    cfg: Annotated[list[str] | None, typer.Option(help="extra zenoh setting KEY:JSON5")] = None,
) -> None:
    """Run one service in the foreground (what containers and `edgerecon run` start)."""
    z: dict[str, Any] = {}
    if mode:
        z["mode"] = mode
    if connect:
        z["connect"] = connect
    if listen:
        z["listen"] = listen
    if cfg:
        z["cfg"] = cfg
    overrides: dict[str, Any] = {"zenoh": z} if z else {}
    if node_id and role in (Role.edge, Role.cloud, Role.scheduler):
        overrides[role.value] = {"id": node_id}
    settings = _settings(config, overrides)
    from services.runtime import setup_logging

    ident = (
        node_id
        or {
            Role.router: "router",
            Role.edge: settings.edge.id,
            Role.cloud: settings.cloud.id,
            Role.scheduler: settings.scheduler.id,
        }[role]
    )
    setup_logging(ident, settings.log_level)
    import zenoh

    from services.runtime import ZenohConfigError, zenoh_config, zenoh_error_text

    # The zenoh settings the node will open with (a router always runs as one): a bad endpoint
    # or zenoh.cfg entry is one line now, not a traceback from the node.
    zs = settings.zenoh.model_copy(update={"mode": "router"}) if role is Role.router else settings.zenoh
    try:
        zenoh_config(zs, ident, settings.site)
    except (ZenohConfigError, FileNotFoundError, ValueError) as e:  # (a TLS file missing, an ACL's roles)
        _fail(str(e))
    if role in (Role.edge, Role.cloud):
        import open3d as o3d

        # Open3D's warnings (its memory statistics at exit among them) are not the node's: its
        # log keeps the node id on every line. Its errors still raise.
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    if role is Role.router:
        from services.router import RouterNode

        node = RouterNode(settings, ident)
    elif role is Role.edge:
        from edge_node.sources import SourceError
        from services.edge import EdgeNode

        try:
            node = EdgeNode(settings)
        except SourceError as e:
            _fail(str(e))
    elif role is Role.cloud:
        from services.cloud import CloudNode

        node = CloudNode(settings)
    else:
        from services.scheduler_service import SchedulerNode

        node = SchedulerNode(settings)
    try:
        rc = node.run()
    except zenoh.ZError as e:  # a router or peer that cannot open (an address in use, say)
        _fail(f"zenoh {zs.mode} cannot open: {zenoh_error_text(e)}")
    raise typer.Exit(rc)


@app.command()
def certs(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="folder for ca.pem/.key and <node>.pem/.key")
    ] = Path("deploy/certs"),
    nodes: Annotated[
        list[str] | None, typer.Option("--node", help="node id (repeat); default: compose names")
    ] = None,
    days: Annotated[int, typer.Option(help="validity in days", min=1, max=36500)] = 365,
    force: Annotated[bool, typer.Option(help="overwrite: a new CA and new certificates")] = False,
) -> None:
    """Create the private CA and per-node certificates for Zenoh mutual TLS (idempotent)."""
    from services.certs import DEFAULT_NODES, CertError, make_certs

    try:
        res = make_certs(out, list(nodes or DEFAULT_NODES), days=days, overwrite=force)
    except CertError as e:
        _fail(str(e))
    except OSError as e:  # the folder cannot be made or written
        _fail(f"{out}: {e.strerror or e}")
    made = ", ".join(res["created"]) or "nothing (all present)"
    console.print(f"{escape(str(out))}: created {made}; {len(res['nodes'])} node certificates")


@app.command("seal-key")
def seal_key(
    out: Annotated[Path, typer.Option("--out", "-o", help="key file to write (hex, mode 0600)")],
    force: Annotated[bool, typer.Option(help="overwrite an existing key file")] = False,
) -> None:
    """Create a 32-byte key for end-to-end sealing (settings: sealing.enabled, sealing.key_file)."""
    from proto.sealing import SealingKeyError, write_key_file

    try:
        write_key_file(out, overwrite=force)
    except (SealingKeyError, FileExistsError, OSError) as e:
        _fail(str(e))
    console.print(f"{escape(str(out))}: new sealing key (give the same file to every edge and the cloud)")


@app.command("eval")
def eval_cmd(
    dataset: Annotated[Path, typer.Option("--dataset", "-d", help="TUM-layout folder with ground truth")],
    run_dir: Annotated[Path, typer.Option("--run", help="directory with trajectory.txt and mesh.ply")],
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    threshold_m: Annotated[float, typer.Option(help="F-score threshold (m)")] = 0.05,
) -> None:
    """Score a run against ground truth: ATE/RPE, accuracy, completeness, Chamfer, F-score, RMSE, IoU."""
    from services.evaluate import evaluate

    if not dataset.is_dir():
        _fail(f"{dataset}: dataset folder not found")
    _writable_file(json_out)
    try:
        res = evaluate(dataset, run_dir, threshold_m=threshold_m)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    text = json.dumps(res, indent=2)
    print(text)
    if json_out:
        try:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(text + "\n")
        except OSError as e:
            _fail(f"--json {json_out}: {e.strerror or e} (the figures are printed above)")


bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: each prints its figures and writes JSON.")
app.add_typer(bench_app, name="bench")


@bench_app.command("edge")
def bench_edge(
    dataset: Annotated[str, typer.Option("--dataset", "-d", help="TUM-layout folder or 'synthetic'")],
    json_out: Annotated[Path, typer.Option("--json", help="write the figures here")] = Path(
        "bench-edge.json"
    ),
    frames: Annotated[int | None, typer.Option(help="use only the first N frames")] = None,
    quiet: QuietOpt = False,
) -> None:
    """The edge pipeline alone against Open3D's single-process dense SLAM loop, same frames."""
    from bench.edge_bench import run_edge_bench

    _bench(lambda: run_edge_bench(dataset, json_out, frames=frames, quiet=quiet), json_out)


@bench_app.command("compare")
def bench_compare(
    dataset: Annotated[str, typer.Option("--dataset", "-d", help="TUM-layout folder or 'synthetic'")],
    json_out: Annotated[Path, typer.Option("--json", help="write the figures here")] = Path(
        "bench-compare.json"
    ),
    frames: Annotated[int | None, typer.Option(help="use only the first N frames")] = None,
    edges: Annotated[int, typer.Option(help="edge processes for edgerecon", min=1)] = 2,
    quiet: QuietOpt = False,
) -> None:
    """edgerecon (all services) against Open3D's single-process dense SLAM loop, as ratios."""
    from bench.compare import run_compare

    _bench(lambda: run_compare(dataset, json_out, frames=frames, edges=edges, quiet=quiet), json_out)


@bench_app.command("casestudy")
def bench_casestudy(
    json_out: Annotated[Path, typer.Option("--json", help="write the figures here")] = Path("casestudy.json"),
    quick: Annotated[bool, typer.Option(help="only N=10 views at 256x256")] = False,
    quiet: QuietOpt = False,
) -> None:
    """The seed's case study: object from N views, refinement, honest tables."""
    from bench.casestudy import run_casestudy

    _bench(lambda: run_casestudy(json_out, quick=quick, quiet=quiet), json_out)


@bench_app.command("placement")
def bench_placement(
    scenario: Annotated[
        str,
        typer.Option(
            "--scenario",
            help="weak-edge-fast-link, strong-edge-slow-link, low-battery, two-edges-one-idle-peer, "
            "link-drops-mid-run, or all",
        ),
    ],
    json_out: Annotated[Path, typer.Option("--json", help="write the figures here")] = Path(
        "bench-placement.json"
    ),
    frames: Annotated[int | None, typer.Option(help="frames per scenario (default: its own)", min=2)] = None,
    repeats: Annotated[
        int,
        typer.Option(
            help="runs of each placement, interleaved; each row is the run with the median EDP", min=1
        ),
    ] = 1,
    quiet: QuietOpt = False,
) -> None:
    """Each fixed placement (local, peer, cloud) and the scheduler on the same frames, emulated links."""
    from bench.placement import PlacementBenchError, run_placement_bench

    try:
        _bench(
            lambda: run_placement_bench(scenario, json_out, frames=frames, quiet=quiet, repeats=repeats),
            json_out,
        )
    except PlacementBenchError as e:
        _fail(str(e))


@bench_app.command("security")
def bench_security(
    json_out: Annotated[Path, typer.Option("--json", help="write the figures here")] = Path("security.json"),
    quiet: QuietOpt = False,
) -> None:
    """Cost of end-to-end sealing: time per MB and E_security = P_active * T_encrypt per device."""
    from bench.security import run_security_bench

    _bench(lambda: run_security_bench(json_out, quiet=quiet), json_out)


@bench_app.command("gt-consistency")
def bench_gt_consistency(
    dataset: Annotated[str, typer.Option("--dataset", "-d", help="TUM-layout folder or 'synthetic:PRESET'")],
    json_out: Annotated[Path, typer.Option("--json", help="write the figures here")] = Path(
        "bench-gt-consistency.json"
    ),
    pairs: Annotated[int, typer.Option(help="frame pairs of each kind", min=1)] = 30,
    min_gap: Annotated[int, typer.Option(help="frames between a revisit's two frames", min=2)] = 150,
    frames: Annotated[int | None, typer.Option(help="use only the first N frames")] = None,
    quiet: QuietOpt = False,
) -> None:
    """How far the dataset's ground-truth poses agree with its depth (ICP from the ground truth)."""
    from bench.gt_consistency import run_gt_consistency

    _bench(
        lambda: run_gt_consistency(
            dataset, json_out, pairs=pairs, min_gap=min_gap, frames=frames, quiet=quiet
        ),
        json_out,
    )


def _bench(fn, json_out: Path) -> None:
    """Run a benchmark whose figures go to ``json_out`` (checked writable first): a source
    that cannot be read, a file that cannot be written or bad settings (``EDGERECON_*``) end it
    with one line."""
    from pydantic import ValidationError

    from edge_node.sources import SourceError
    from services.orchestrator import RunConfigError

    _writable_file(json_out)
    try:
        fn()
    except (SourceError, RunConfigError, OSError) as e:
        _fail(str(e))
    except ValidationError as e:
        _fail(f"invalid configuration: {_validation_line(e)}")


@app.command("config")
def config_cmd(
    config: ConfigOpt = None,
    options: Annotated[
        bool, typer.Option("--options", help="list every option with its default and meaning instead")
    ] = False,
) -> None:
    """Print the resolved configuration (defaults < --config file < EDGERECON_* environment) as
    JSON, or with --options every option with its default and meaning."""
    from services.config import describe_options

    if options:
        t = Table(title="edgerecon options (EDGERECON_<SECTION>__<NAME> in the environment)")
        for col in ("option", "default", "meaning"):
            t.add_column(col, overflow="fold")
        for name, default, meaning in describe_options():
            t.add_row(escape(name), escape(json.dumps(default, default=str)), escape(meaning))
        Console(width=160).print(t)
        return
    print(json.dumps(_settings(config, {}).model_dump(mode="json"), indent=2))


@app.command()
def shape(
    services: Annotated[
        list[str], typer.Argument(help="compose services (or container names) to shape or show")
    ],
    rate_bps: Annotated[
        float | None, typer.Option(help="limit what each sends to this many bits/s (e.g. 2e6)")
    ] = None,
    clear: Annotated[bool, typer.Option(help="remove the limit instead")] = False,
    latency_ms: Annotated[float, typer.Option(help="longest wait in the bucket before a drop")] = 400.0,
    burst_bytes: Annotated[int | None, typer.Option(help="bucket size (default: 10 ms at the rate)")] = None,
    project: Annotated[str | None, typer.Option(help="compose project, where several run")] = None,
    dev: Annotated[str, typer.Option(help="the containers' interface")] = "eth0",
) -> None:
    """Emulate a slow uplink on the compose bench: the kernel's token bucket (tc tbf) on each
    container's interface, set from this host (root) in its network namespace; applies at once,
    mid-run. Without --rate-bps or --clear: print what is emulated (uplink and CPU limit) as JSON."""
    from services.linkshape import (
        LinkShapeError,
        clear_uplink,
        conditions,
        find_container,
        shape_uplink,
        tbf_args,
    )

    if rate_bps is not None and clear:
        _fail("give --rate-bps or --clear, not both")
    try:
        if rate_bps is not None:
            tbf_args(dev, rate_bps, burst_bytes=burst_bytes, latency_ms=latency_ms)  # numbers first
    except LinkShapeError as e:
        _fail(str(e))
    try:
        import docker

        client = docker.from_env(timeout=60)
    except Exception as e:  # the SDK's DockerException, or a socket error
        _fail(f"no Docker engine answers here: {e}")
    out = []
    try:
        for service in services:
            c = find_container(client, service, project)
            if rate_bps is not None:
                shape_uplink(c, rate_bps, dev=dev, burst_bytes=burst_bytes, latency_ms=latency_ms)
            elif clear:
                clear_uplink(c, dev=dev)
            out.append({"service": service, **conditions(c, dev=dev)})
    except LinkShapeError as e:
        _fail(str(e))
    finally:
        client.close()
    print(json.dumps(out, indent=2))


@app.command()
def report(
    run_dir: Annotated[Path, typer.Argument(help="a run directory (with report.json)")],
) -> None:
    """(Re)build report.html and its PNG figures for a run directory."""
    from evaluation.report import ReportError, write_report

    if not (run_dir / "report.json").exists():
        _fail(f"{run_dir}/report.json not found")
    try:
        path = write_report(run_dir)
    except ReportError as e:
        _fail(str(e))
    console.print(f"wrote {escape(str(path))}")


@app.command()
def view(
    connect: Annotated[str, typer.Option(help="zenoh endpoint of a router, e.g. tcp/127.0.0.1:7447")],
    port: Annotated[
        int, typer.Option(help="HTTP port of the viewer page (0: any free one)", min=0, max=65535)
    ] = 8080,
    site: Annotated[str, typer.Option(help="edgerecon site")] = "local",
) -> None:
    """A live 3-D view of the cloud's mesh, the edges' poses and placements, in the browser."""
    from services.viewer import ViewerError, serve_viewer

    try:
        serve_viewer(connect=connect, http_port=port, site=site)
    except ViewerError as e:
        _fail(str(e))


def main() -> None:
    """The console script: usage errors on one line (exit 2), like every other bad-input error."""
    try:  # typer >= 0.2x carries its own copy of click
        from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
    except ImportError:  # pragma: no cover - older typer on top of click
        from click.exceptions import ClickException, NoArgsIsHelpError, UsageError

    # A corrupt image makes OpenCV log on fd 2 before the source reports it (in one line);
    # set before cv2 is first imported, and inherited by the services a run starts.
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    try:
        rc = app(standalone_mode=False)
    except NoArgsIsHelpError as e:
        e.show()
        sys.exit(0)
    except UsageError as e:
        where = f"{e.ctx.command_path}: " if e.ctx is not None else ""
        msg = " ".join(e.format_message().split())
        print(f"error: {where}{msg} (see --help)", file=sys.stderr)
        sys.exit(2)
    except ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
