"""Runs the whole system on one machine: router, scheduler, cloud and N edges as processes.

Used by ``edgerecon run`` and ``edgerecon demo``. Every service is a separate OS process that
talks to the others only over Zenoh (loopback TCP to the embedded router); this module starts
them, watches their status queryables for progress, asks the cloud for the final mesh, writes
``report.json`` and ``config.json``, and stops everything with SIGTERM.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

import evaluation.report as report_files
from edge_node.pipeline import check_fragment_room
from edge_node.sources import SourceError, open_source
from edge_node.sources.live import is_live_spec, replay_recording
from proto import Keys, NodeStatus, decode
from services.config import Settings, write_settings
from services.runtime import ZenohConfigError, query_statuses, zenoh_config

log = logging.getLogger("edgerecon.run")


class RunError(RuntimeError):
    """The run could not complete (a service died, a timeout passed)."""


class RunConfigError(ValueError):
    """The run's settings cannot work (found before anything starts)."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def split_frames(n_frames: int, n_edges: int) -> list[tuple[int, int]]:
    """Contiguous, near-equal parts of a sequence, one per edge."""
    if n_edges > n_frames:
        raise RunConfigError(f"{n_frames} frame(s) cannot be split over {n_edges} edges")
    bounds = np.linspace(0, n_frames, n_edges + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def edge_parts(n_frames: int, n_edges: int, edge_frames: list[int] | None) -> list[tuple[int, int]]:
    """Each edge's ``[start, stop)`` of the sequence: even parts, or ``edge_frames`` counts in order
    (0: an idle edge, ``(start, start)``, that only serves peers)."""
    if edge_frames is None:
        return split_frames(n_frames, n_edges)
    if len(edge_frames) != n_edges or any(n < 0 for n in edge_frames):
        raise RunConfigError(f"run.edge_frames must give {n_edges} counts >= 0, got {edge_frames}")
    if sum(edge_frames) > n_frames or not any(edge_frames):
        raise RunConfigError(f"run.edge_frames {edge_frames} must sum to 1..{n_frames} frames")
    bounds = np.cumsum([0, *edge_frames])
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def recording_of(dataset: str) -> str:
    """The recorded dataset a run reads: the dataset itself, or the recording of a
    ``replay:PATH[@RATE]`` spec (replayed to each edge like a live camera, dropping late frames).

    A device (``camera:N``, ``realsense``, ``k4a``) has no frames to split or score: it streams
    from the edge it is plugged into (``edgerecon serve edge`` with ``edge.dataset`` set to it).
    """
    if not is_live_spec(dataset):
        return dataset
    if str(dataset).startswith("replay:"):
        return replay_recording(dataset)[0]
    raise SourceError(
        f"{dataset} is a device: run it on its edge (edgerecon serve edge, "
        f"EDGERECON_EDGE__DATASET={dataset}); edgerecon run takes a recording, or "
        "replay:PATH[@RATE] to play one like a camera"
    )


def edge_settings(base: Settings, edge_id: str, dataset: str, start: int, stop: int) -> Settings:
    """One edge's settings: its part of the sequence and its ``run.edge_overrides`` entry."""
    es = base.model_copy(deep=True)
    extra = dict(base.run.edge_overrides.get(edge_id, {}))
    edge = es.edge.model_dump() | extra | {"id": edge_id, "dataset": dataset}
    if stop > start:
        edge |= {"start": start, "stop": stop}
    else:
        edge |= {"start": 0, "stop": 1, "serve_only": True}  # the source only gives intrinsics
    es.edge = type(es.edge).model_validate(edge)
    try:
        check_fragment_room(es.edge.params, es.fragment_bytes_limit())
    except ValueError as e:
        raise RunConfigError(f"{edge_id}'s settings (with run.edge_overrides[{edge_id!r}]): {e}") from e
    return es


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _last_words(lines: list[str]) -> str:
    """What a dead node's log says of why: its last error lines, else its last lines (Open3D's
    own log lines, such as its memory statistics at exit, left out)."""
    own = [ln for ln in lines if ln.strip() and not _ANSI.sub("", ln).lstrip().startswith("[Open3D")]
    errors = [ln for ln in own if " ERROR " in ln or "Error:" in ln or "Error]" in ln]
    return " | ".join(errors[-2:] if errors else own[-5:])


@dataclass
class _Proc:
    node_id: str
    role: str
    popen: subprocess.Popen
    log_path: Path


def own_certs(certs_dir: Path, node: str) -> Path:
    """``certs_dir/nodes/<node>/``: a copy of ``ca.pem`` and ``node``'s own certificate and key
    only (no other node's key, nor the CA's)."""
    from services.certs import node_paths

    dest = certs_dir / "nodes" / node
    dest.mkdir(parents=True, exist_ok=True)
    for src in (certs_dir / "ca.pem", *node_paths(certs_dir, node)):
        shutil.copy2(src, dest / src.name)
        if src.suffix == ".key":
            os.chmod(dest / src.name, 0o600)
    return dest.resolve()


class LocalCluster:
    """The processes of one run, started and stopped together."""

    def __init__(self, settings: Settings, work_dir: Path) -> None:
        self.settings = settings
        self.work_dir = work_dir
        self.node_certs: Path | None = None  # run --tls: <certs>/nodes/<node>/ (see own_certs)
        self.procs: list[_Proc] = []
        (work_dir / "logs").mkdir(parents=True, exist_ok=True)
        (work_dir / "configs").mkdir(parents=True, exist_ok=True)

    def start(self, role: str, node_id: str, settings: Settings) -> _Proc:
        cfg = self.work_dir / "configs" / f"{node_id}.json"
        if self.node_certs is not None and settings.zenoh.tls_certs_dir is not None:
            # (run --tls) each node points at its own folder: ca.pem and its own pair only
            settings = settings.model_copy(deep=True)
            settings.zenoh.tls_certs_dir = (
                self.node_certs / ("router" if role == "router" else node_id)
            ).resolve()
        write_settings(settings, cfg)
        log_path = self.work_dir / "logs" / f"{node_id}.log"
        # The settings reach the node in its config file only; EDGERECON_NUMBA is not a setting.
        env = {
            k: v for k, v in os.environ.items() if not k.startswith("EDGERECON_") or k == "EDGERECON_NUMBA"
        }
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        with open(log_path, "ab") as fh:  # appended: a restarted node keeps its history
            p = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "serve", role, "--config", str(cfg)],
                stdout=fh,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
        proc = _Proc(node_id, role, p, log_path)
        self.procs.append(proc)
        return proc

    def proc(self, node_id: str) -> _Proc:
        return next(p for p in reversed(self.procs) if p.node_id == node_id)

    def kill(self, node_id: str, sig: int = signal.SIGKILL) -> int:
        """Stop one process abruptly (fault tests); it no longer counts as a failure."""
        p = self.proc(node_id)
        p.popen.send_signal(sig)
        rc = p.popen.wait(30)
        self.procs.remove(p)
        return rc

    def restart(self, node_id: str) -> _Proc:
        """Start a killed process again with the same configuration."""
        role = {"router": "router", self.settings.cloud.id: "cloud", self.settings.scheduler.id: "scheduler"}
        cfg = json.loads((self.work_dir / "configs" / f"{node_id}.json").read_text())
        return self.start(role.get(node_id, "edge"), node_id, Settings(**cfg))

    def check_alive(self) -> None:
        for p in self.procs:
            rc = p.popen.poll()
            if rc is not None:
                lines = p.log_path.read_text(errors="replace").strip().splitlines()
                # A dataset problem found mid-run (an edge reads frames lazily) is bad input, not a
                # crash: report its one line, as if open_source had found it.
                bad = [ln.split("SourceError: ", 1)[1] for ln in lines if "SourceError: " in ln]
                if bad:
                    raise SourceError(bad[-1].strip())
                # A service refuses bad input with one "error: ..." line and status 2 (an edge
                # whose part of the dataset does not open, say): bad input here too.
                said = [ln.split("error: ", 1)[1] for ln in lines if ln.startswith("error: ")]
                if rc == 2 and said:
                    raise (
                        SourceError(said[-1].strip())
                        if p.role == "edge"
                        else RunConfigError(said[-1].strip())
                    )
                why = _last_words(lines)
                raise RunError(f"{p.node_id} exited with status {rc}: {why} (log: {p.log_path})")

    def stop_all(self, timeout_s: float = 15.0) -> dict[str, int | None]:
        """SIGTERM to every process, edges first and the router last (so that everyone can close
        its session cleanly); one that does not stop within ``timeout_s`` is killed. A Ctrl-C
        meanwhile is ignored (the processes run in sessions of their own, so the terminal's
        SIGINT never reaches them: an interrupted stop left the router and cloud running), and
        whatever still runs if this is cut short anyway is killed."""
        order = {"edge": 0, "scheduler": 1, "cloud": 2, "router": 3}
        codes: dict[str, int | None] = {}
        in_main = threading.current_thread() is threading.main_thread()
        previous = signal.getsignal(signal.SIGINT) if in_main else None
        if in_main:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            for p in sorted(self.procs, key=lambda p: order.get(p.role, 0)):
                if p.popen.poll() is None:
                    p.popen.send_signal(signal.SIGTERM)
                    try:
                        p.popen.wait(timeout_s)
                    except subprocess.TimeoutExpired:
                        log.warning("%s did not stop in %.0f s; killing it", p.node_id, timeout_s)
                        p.popen.kill()
                        p.popen.wait()
                codes[p.node_id] = p.popen.returncode
        finally:
            for p in self.procs:
                if p.popen.poll() is None:
                    p.popen.kill()
            if in_main:  # (None: a handler not set from Python; the default then)
                signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        return codes


def _check_port_free(port: int) -> None:
    """A fixed run.port must be free: held by another program, the router could not listen,
    yet the port answered, and the run died in a Zenoh traceback."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # (a port in TIME_WAIT is free)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            raise RunConfigError(
                f"run.port {port} is in use on 127.0.0.1 ({e.strerror}): pick another, or 0 for a free one"
            ) from None


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RunError(f"router did not listen on port {port} within {timeout_s:.0f} s")


def _alive_ids(session: zenoh.Session, keys: Keys) -> set[str]:
    ids = set()
    for rep in session.liveliness().get(keys.alive_all(), timeout=2.0):
        if rep.ok is not None:
            ids.add(str(rep.ok.key_expr).rsplit("/", 1)[-1])
    return ids


RUN_MARKER = ".edgerecon-run"


# What a run writes into its --out folder: the next run there removes them first, so that a
# run that fails or is interrupted leaves no old report beside its own partial results (an old
# store would also be reloaded into the new map).
RUN_OUTPUTS = (
    "cloud-store",
    "run",
    "mesh.ply",
    "trajectory.txt",
    "report.json",
    "cloud_stats.json",
    report_files.EDGES_SIDECAR,
    report_files.REPORT_HTML,
    report_files.MESH_VIEWS_PNG,
    report_files.TRAJECTORY_PNG,
    report_files.STAGE_TIMING_PNG,
    report_files.NETWORK_ENERGY_PNG,
)


def stale_outputs(out_dir: Path) -> tuple[Path, ...]:
    """What a run leaves in ``out_dir`` that the next run there removes first."""
    return tuple(out_dir / name for name in RUN_OUTPUTS)


def check_output_dir(out_dir: Path, also: tuple[str, ...] = ()) -> list[Path]:
    """Refuse an ``out_dir`` a run cannot use: a file, or a folder that holds what a run would
    remove (:func:`stale_outputs`) or overwrite (``also``: a demo's ``scene``) but was not made
    by a run (no ``RUN_MARKER``, no edgerecon ``config.json``). Returns the stale paths there;
    changes nothing."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise RunConfigError(f"{out_dir}: the output path is a file, not a folder")
    there = [p for p in stale_outputs(out_dir) if p.exists() or p.is_symlink()]
    overwritten = [out_dir / name for name in also if (out_dir / name).exists()]
    if (there or overwritten) and not _made_by_a_run(out_dir):
        names = ", ".join(p.name for p in there + overwritten)
        raise RunConfigError(
            f"{out_dir}: holds {names} but neither {RUN_MARKER} nor an edgerecon config.json, so it "
            "is not an edgerecon run's output folder: refusing to delete or overwrite them (choose "
            "another --out, or remove them yourself)"
        )
    return there


def _made_by_a_run(out_dir: Path) -> bool:
    """The marker a run writes first, or (a folder from before the marker) the config.json a
    run writes: a JSON object with edgerecon's sections."""
    if (out_dir / RUN_MARKER).is_file():
        return True
    try:
        cfg = json.loads((out_dir / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and {"run", "edge", "cloud", "scheduler"} <= set(cfg)


def mark_output_dir(out_dir: Path) -> None:
    """Make ``out_dir`` and mark it as a run's (before anything is written into it)."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / RUN_MARKER).write_text("an edgerecon run's output folder (edgerecon run/demo clears it)\n")
    except OSError as e:
        raise RunConfigError(f"{out_dir}: cannot make or write the output folder ({e.strerror or e})") from e


def _clear_output(out_dir: Path) -> None:
    """Make ``out_dir``, mark it as a run's, and remove the last run's results from it."""
    there = check_output_dir(out_dir)
    mark_output_dir(out_dir)
    for p in there:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def check_run_settings(
    settings: Settings, n_frames: int, n_edges: int, dataset: str = "synthetic"
) -> list[tuple[int, int]]:
    """Everything about a local run's settings that can be checked before anything is cleared,
    rendered or started; returns each edge's part of the sequence. :class:`RunConfigError`
    names what cannot work: the parts (``run.edge_frames``), an ``run.edge_overrides`` entry
    for an edge not in the run or that leaves an edge unusable, the zenoh settings
    (``zenoh.cfg``, ``zenoh.config_file``) as the run's nodes would open with them."""
    if settings.edge.start != 0 or settings.edge.stop is not None:
        raise RunConfigError(
            "edge.start / edge.stop are set by a run for each edge (its part of the sequence): give "
            "run.edge_frames (each edge's frame count), or a dataset of the frames wanted"
        )
    parts = edge_parts(n_frames, n_edges, settings.run.edge_frames)
    edge_ids = [f"edge{i}" for i in range(n_edges)]
    unknown = sorted(set(settings.run.edge_overrides) - set(edge_ids))
    if unknown:
        raise RunConfigError(
            f"run.edge_overrides names {', '.join(unknown)}, not in this run (edges: {', '.join(edge_ids)})"
        )
    for eid, (a, b) in zip(edge_ids, parts, strict=True):
        edge_settings(settings, eid, dataset, a, b)
    endpoint = f"{'tls' if settings.run.tls else 'tcp'}/127.0.0.1:7447"
    for mode in ("client", "router"):
        z = settings.zenoh.model_copy(
            update={"mode": mode, "connect": [] if mode == "router" else [endpoint], "listen": []}
        )
        try:
            zenoh_config(z)
        except ZenohConfigError as e:
            raise RunConfigError(str(e)) from None
    return parts


NO_SHEDDING_DEPTH = 1_000_000  # a backlog no run reaches: load shedding off


def run_local(
    settings: Settings,
    dataset: str,
    out_dir: Path,
    *,
    n_edges: int | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Run every service as its own process on this machine; returns the report."""
    t_start = time.time()
    console = console or Console(stderr=True, quiet=settings.run.quiet)
    n_edges = n_edges or settings.run.edges
    out_dir = Path(out_dir)
    source = open_source(recording_of(dataset))
    n_frames = len(source)
    parts = check_run_settings(settings, n_frames, n_edges, str(dataset))
    edge_ids = [f"edge{i}" for i in range(n_edges)]
    port = settings.run.port or free_port()
    if settings.run.port:
        _check_port_free(port)
    endpoint = f"{'tls' if settings.run.tls else 'tcp'}/127.0.0.1:{port}"
    work = out_dir / "run"
    store = out_dir / "cloud-store"
    _clear_output(out_dir)

    base = settings.model_copy(deep=True)
    base.zenoh.mode = "client"
    base.zenoh.connect = [endpoint]
    base.zenoh.listen = []
    base.cloud.output_dir = out_dir.resolve()
    base.cloud.store_path = (store / "fragments.sqlite").resolve()
    base.edge.spill_dir = (work / "spill").resolve()
    recorded = not base.edge.realtime and not is_live_spec(dataset)
    if recorded and not {"shed_inbox_depth", "shed_all_depth"} & base.cloud.model_fields_set:
        # A recorded sequence reconstructed as fast as the edges go has no camera to keep up
        # with: the cloud verifies every loop candidate (load shedding is for live streams; on
        # 7-Scenes split over 2 edges shedding cost 0.05 of F-score at 5 cm).
        base.cloud.shed_inbox_depth = base.cloud.shed_all_depth = NO_SHEDDING_DEPTH
    cluster = LocalCluster(base, work)
    keys = Keys(base.site)
    if settings.run.seal:
        from proto.sealing import write_key_file

        key_file = work / "sealing.key"
        write_key_file(key_file, overwrite=True)
        base.sealing.enabled = True
        base.sealing.key_file = key_file.resolve()
    if settings.run.tls:
        from services.certs import make_certs

        certs = work / "certs"
        nodes = ["router", base.scheduler.id, base.cloud.id, *edge_ids]
        make_certs(certs, [*nodes, "operator"], days=2)
        # Each node gets a folder with ca.pem and its own pair; then the CA's key and the nodes'
        # keys leave the shared folder, which keeps only what this operator needs. (On one host
        # under one user that is tidiness, not isolation; in containers, mount one node's folder.)
        for n in nodes:
            own_certs(certs, n)
        for k in certs.glob("*.key"):
            if k.name != "operator.key":
                k.unlink()
        cluster.node_certs = certs / "nodes"
        base.zenoh.tls_certs_dir = certs.resolve()
    # What the nodes run with (sealing and TLS included), beside the results.
    resolved = base.model_copy(deep=True)
    resolved.run.edges = n_edges
    resolved.run.port = port
    resolved.edge.dataset = str(dataset)
    edge_cfgs = [
        edge_settings(base, eid, str(dataset), a, b) for eid, (a, b) in zip(edge_ids, parts, strict=True)
    ]
    write_settings(resolved, out_dir / "config.json")
    with ExitStack() as stack:
        stack.callback(cluster.stop_all)
        router_cfg = base.model_copy(deep=True)
        router_cfg.zenoh.mode = "router"
        router_cfg.zenoh.connect = []
        router_cfg.zenoh.listen = [endpoint]
        if settings.run.tls:
            router_cfg.zenoh.access_control_edges = edge_ids
        cluster.start("router", "router", router_cfg)
        _wait_port(port, settings.run.startup_timeout_s)
        try:
            session = zenoh.open(zenoh_config(base.zenoh, "operator", base.site))
        except zenoh.ZError as e:  # the router died after all: say why, from its log
            time.sleep(0.5)
            cluster.check_alive()
            why = f"cannot reach the run's router on port {port}: {e}"
            raise RunError(f"{why} (see run/logs/router.log)") from None
        stack.callback(session.close)
        cluster.start("scheduler", base.scheduler.id, base)
        cluster.start("cloud", base.cloud.id, base)
        deadline = time.time() + settings.run.startup_timeout_s
        while not {base.cloud.id, base.scheduler.id} <= _alive_ids(session, keys):
            cluster.check_alive()
            if time.time() > deadline:
                raise RunError("cloud and scheduler did not come up in time (see run/logs)")
            time.sleep(0.2)
        for eid, es in zip(edge_ids, edge_cfgs, strict=True):
            cluster.start("edge", eid, es)

        statuses = _watch(session, keys, cluster, edge_ids, base, parts, console)
        final = _finalize(session, keys, base)
        statuses |= query_statuses(session, keys)  # the edges' last figures
        statuses[base.cloud.id] = final
        seconds = time.time() - t_start
    report = build_report(statuses, edge_ids, base, n_frames, seconds, dataset)
    accuracy = evaluate_run(dataset, out_dir, console)
    if accuracy:
        report["accuracy"] = accuracy
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    from evaluation.report import write_report

    try:
        write_report(out_dir)
    except Exception as e:  # the run's results stand even if a figure cannot be drawn
        console.print(f"[yellow]report.html not written: {e}[/yellow]")
    return report


def _watch(
    session: zenoh.Session,
    keys: Keys,
    cluster: LocalCluster,
    edge_ids: list[str],
    settings: Settings,
    parts: list[tuple[int, int]],
    console: Console,
) -> dict[str, NodeStatus]:
    """Show progress until every edge is done and the cloud holds all their fragments."""
    deadline = time.time() + settings.run.timeout_s
    statuses: dict[str, NodeStatus] = {}
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        disable=settings.run.quiet,
    ) as progress:
        tasks = {
            eid: progress.add_task(eid, total=b - a, info="")
            for eid, (a, b) in zip(edge_ids, parts, strict=True)
        }
        cloud_task = progress.add_task("cloud", total=None, info="")
        while True:
            cluster.check_alive()
            if time.time() > deadline:
                raise RunError(f"run did not finish within {settings.run.timeout_s:.0f} s")
            statuses = query_statuses(session, keys)
            for eid in edge_ids:
                st = statuses.get(eid)
                if st is not None:
                    s = st.stats
                    progress.update(
                        tasks[eid],
                        completed=s.get("frames_done", 0),
                        info=f"{s.get('fps', 0):5.1f} fps  {s.get('fragments_acked', 0)} fragments acked  "
                        f"{st.state}",
                    )
            cloud = statuses.get(settings.cloud.id)
            if cloud is not None:
                cs = cloud.stats
                joined = [e for e, v in cs.get("edges", {}).items() if v.get("joined")]
                progress.update(
                    cloud_task,
                    completed=cs.get("fragments_received", 0),
                    info=f"{cs.get('fragments_fused', 0)} fused, joined {joined}",
                )
            edge_states = [statuses[e].state if e in statuses else "?" for e in edge_ids]
            if any(s == "error" for s in edge_states):
                bad = [e for e, s in zip(edge_ids, edge_states, strict=True) if s == "error"]
                raise RunError(f"edge(s) {bad} failed (see run/logs)")
            if (
                all(s == "done" for s in edge_states)
                and cloud is not None
                and cloud.stats.get("all_complete")
            ):
                return statuses
            time.sleep(0.5)


def _finalize(session: zenoh.Session, keys: Keys, settings: Settings) -> NodeStatus:
    for rep in session.get(keys.control(settings.cloud.id, "finalize"), timeout=300.0):
        if rep.ok is not None:
            return decode(rep.ok.payload.to_bytes(), NodeStatus)
    raise RunError("the cloud did not answer the finalize request")


def _edp(energy_j: float, latency_s: float) -> float:
    from scheduler.cost import edp_js

    return edp_js(energy_j, latency_s)


def build_report(
    statuses: dict[str, NodeStatus],
    edge_ids: list[str],
    settings: Settings,
    n_frames: int,
    seconds: float,
    dataset: str,
) -> dict[str, Any]:
    per_edge: dict[str, Any] = {}
    for eid in edge_ids:
        s = statuses[eid].stats
        per_edge[eid] = {
            k: s.get(k)
            for k in (
                "fps",
                "frame_ms_p50",
                "frame_ms_p95",
                "bytes_sent",
                "energy_j",
                "energy_source",
                "frames_done",
                "frames_integrated",
                "frames_skipped",
                "sealing",
                "seal_ms_total",
                "energy_security_j",
                "cache_hits",
                "cache_accesses",
                "cache_hit_ratio",
                "frames_lost",
                "frames_lost_remote",
                "frames_no_depth",
                "frames_recovered",
                "keyframes",
                "fragments",
                "resends",
                "raw_rgbd_bytes",
                "placement",
                "frames_offloaded",
                "offload_fallbacks",
                "answers_refused",
                "frames_replayed",
                "placement_switches",
                "decisions_received",
                "profile",
                "stage_ms_total",
                "energy_model",
                "seconds",
                "frames_dropped",
                "frames_dropped_source",
                "frames_to_peer",
                "frames_via_peer",
                "frames_forwarded",
                "peer_frames_served",
                "relayed_fragments",
                "link_rate_bps",
                "link_rate_source",
                "router_rtt_ms",
                "lan_rate_bps",
                "link_rate_limit_bps",
                "cpu_share",
                "offload_errors",
            )
        }
    cs = statuses[settings.cloud.id].stats
    cloud = {
        k: cs.get(k)
        for k in (
            "fragments_received",
            "fragments_fused",
            "fragments_stored",
            "fragments_rejected",
            "fragments_duplicate",
            "fragments_conflicting",
            "fragments_not_fused",
            "fragments_store_corrupt",
            "fragments_held",
            "fragments_refs_unresolved",
            "payloads_unauthenticated",
            "sealing",
            "anchor_edge",
            "registration_attempts",
            "fragment_to_mesh_ms_p50",
            "fragment_to_mesh_ms_p95",
            "fragment_to_world_mesh_ms_p50",
            "fragment_to_world_mesh_ms_p95",
            "fuse_ms_mean",
            "mesh",
            "loop_closures",
            "optimisations",
            "frames_offloaded_received",
            "frames_offloaded_via_peer",
            "relays_refused",
            "offload_frame_ms_p50",
            "refine_history",
            "busy_s",
            "offload_busy_s",
            "offload_wall_busy_s",
            "slow_path_busy_s",
            "energy_j",
            "profile",
        )
    }
    cloud["edges"] = {
        e: {k: v.get(k) for k in ("joined", "joined_unix_s", "registration_attempts", "last_registration")}
        for e, v in cs.get("edges", {}).items()
    }
    sched = statuses.get(settings.scheduler.id)
    bytes_total = sum(int(per_edge[e]["bytes_sent"] or 0) for e in edge_ids)
    raw = sum(int(per_edge[e]["raw_rgbd_bytes"] or 0) for e in edge_ids)
    edge_energy = sum(float(per_edge[e]["energy_j"] or 0.0) for e in edge_ids)
    cloud_energy = float(cs.get("energy_j") or 0.0)
    total_j = edge_energy + cloud_energy
    return {
        "frames": n_frames,
        "edges": len(edge_ids),
        "seconds": seconds,
        "dataset": str(dataset),
        "per_edge": per_edge,
        "cloud": cloud,
        "scheduler": sched.stats if sched is not None else None,
        "network": {
            "bytes_total": bytes_total,
            "raw_rgbd_bytes": raw,
            "ratio_to_raw": bytes_total / raw if raw else None,
        },
        "energy": {
            "total_j": total_j,
            "edges_j": edge_energy,
            "cloud_j": cloud_energy,
            "edp_js": _edp(total_j, seconds),
            "edp_latency": "makespan of the run (seconds)",
            "energy_source": "modelled",
        },
    }


def evaluate_run(dataset: str, run_dir: Path, console: Console) -> dict[str, Any] | None:
    """Accuracy against the dataset's ground truth, where it has one."""
    from services.evaluate import evaluate

    try:
        accuracy = evaluate(Path(recording_of(dataset)), run_dir)
        if accuracy.get("scale_warning"):
            console.print(f"[yellow]{accuracy['scale_warning']}[/yellow]")
        return accuracy
    except (FileNotFoundError, ValueError) as e:
        # A degenerate trajectory (a few frames, all collinear) cannot be aligned: the run itself
        # succeeded, so report.json is still written, without accuracy figures.
        console.print(f"[yellow]no accuracy figures: {e}[/yellow]")
        return None
