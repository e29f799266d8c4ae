"""The ``edgerecon`` command line on broken datasets and bad arguments.

An operator who points ``edgerecon run`` or ``edgerecon eval`` at a broken folder must get exit
status 2 and one line on stderr that names the file and what is wrong with it, never a Python
traceback and never a run that starts and dies later with a log tail. Each case is a small TUM
folder (six 160×120 frames of the synthetic room) broken in one way.

Every case runs in-process through Typer's ``CliRunner`` (a CLI start costs seconds of Open3D
imports), and a representative subset runs as the installed ``edgerecon`` script in
subprocesses, concurrently, which also sees what native libraries print on file descriptor 2.

Cases marked ``xfail(strict=True)`` do not behave yet; the reason names the fix. They turn into
failures (XPASS) once the fix lands, so the marker is removed then.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from evaluation.mesh import ply_vertex_count

REPO = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).with_name("edgerecon")
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "services.cli"]
N_FRAMES = 6


@dataclass(frozen=True)
class Case:
    """One broken input: how to break a copy of the good folder, the command, what to expect."""

    breaks: Callable[[Path], object]  # breaks the (copied) folder it is given
    file: str | None  # what the line must name, relative to the case folder ("" the folder itself)
    problem: str  # regex the error line must match
    args: Callable[[Path], list[str]] = lambda d: _run(d)  # the CLI arguments for the folder
    timeout_s: float = 90.0
    xfail: str = ""  # why it fails in both modes
    subprocess: bool = False  # also run as a real subprocess
    only_subprocess: bool = False  # a run that starts services: not in-process
    xfail_subprocess: str = ""  # why it fails as a subprocess only


def _intrinsics(d: Path, **changes: object) -> None:
    path = d / "intrinsics.json"
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))  # json writes NaN as NaN, which json.loads reads back


def _run(d: Path, *extra: str) -> list[str]:
    return ["run", "--dataset", str(d), "--out", str(d.parent / f"{d.name}-out"), "--quiet", *extra]


def _eval(d: Path, run_dir: Path | None = None) -> list[str]:
    """``edgerecon eval`` of the folder against its ``run/`` (or ``run_dir``)."""
    return ["eval", "--dataset", str(d), "--run", str(run_dir or d / "run")]


def _fake_run(d: Path, trajectory: str | None = None, mesh: bytes | None = None) -> Path:
    """A run directory as ``edgerecon run`` leaves it: the ground truth as trajectory, a mesh."""
    run = d / "run"
    run.mkdir()
    (run / "trajectory.txt").write_text(trajectory or (d / "groundtruth.txt").read_text())
    (run / "mesh.ply").write_bytes(mesh if mesh is not None else _TINY_PLY)
    return run


_TINY_PLY = (
    b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 1\n1 0 1\n0 1 1\n3 0 1 2\n"
)


def _garbage(d: Path, rel: str) -> None:
    (d / rel).write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")


def _png(d: Path, rel: str, img: np.ndarray) -> None:
    assert cv2.imwrite(str(d / rel), img)


def _empty_folder(d: Path) -> None:
    for p in d.iterdir():
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def _one_frame(d: Path) -> None:
    lines = (d / "associations.txt").read_text().splitlines()
    (d / "associations.txt").write_text(lines[0] + "\n")


def _swap_two_frames(d: Path) -> None:
    lines = (d / "associations.txt").read_text().splitlines()
    rows = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    lines[rows[1]], lines[rows[2]] = lines[rows[2]], lines[rows[1]]
    (d / "associations.txt").write_text("\n".join(lines) + "\n")


def _configured(text: str, problem: str, file: str | None = None) -> Case:
    """``edgerecon run`` of the good folder with ``--config c.json`` holding ``text``."""
    return Case(
        lambda d: (d / "c.json").write_text(text),
        file,
        problem,
        args=lambda d: [*_run(d), "--config", str(d / "c.json")],
    )


_OPENCV_NOISE = (
    "OpenCV logs [ WARN ]/[ERROR] lines for a corrupt PNG on fd 2 "
    "(patch: OPENCV_LOG_LEVEL=OFF in services.cli.main)"
)

CASES: dict[str, Case] = {
    # -------------------------------------------------------------------- edgerecon run
    "missing_folder": Case(shutil.rmtree, "", r"no such file or folder", subprocess=True),
    "not_a_dataset": Case(_empty_folder, "", r"no registered source reads this path"),
    "corrupt_colour": Case(
        lambda d: _garbage(d, "color/000000.png"),
        "color/000000.png",
        r"cannot read colour image \(missing or corrupt\)",
        subprocess=True,
    ),
    "corrupt_depth": Case(
        lambda d: _garbage(d, "depth/000000.png"),
        "depth/000000.png",
        r"cannot read depth image \(missing or corrupt\)",
    ),
    "missing_image": Case(
        lambda d: (d / "depth/000004.png").unlink(),
        "depth/000004.png",
        r"image file not found",
    ),
    "depth_smaller_than_colour": Case(
        lambda d: _png(d, "depth/000000.png", np.zeros((60, 80), np.uint16)),
        "depth/000000.png",
        r"depth is 80x60 but colour 000000\.png is 160x120",
    ),
    "images_not_intrinsics_size": Case(
        lambda d: _intrinsics(d, width=320, height=240),
        "color/000000.png",
        r"image is 160x120 but .*intrinsics\.json says 320x240",
    ),
    "depth_8_bit": Case(
        lambda d: _png(d, "depth/000000.png", np.zeros((120, 160), np.uint8)),
        "depth/000000.png",
        r"depth must be a single-channel 16-bit PNG",
    ),
    "fx_zero": Case(
        lambda d: _intrinsics(d, fx=0.0),
        "intrinsics.json",
        r"impossible intrinsics: focal lengths must be positive, got fx=0\.0",
        subprocess=True,
    ),
    "fy_negative": Case(
        lambda d: _intrinsics(d, fy=-131.25),
        "intrinsics.json",
        r"impossible intrinsics: focal lengths must be positive, got fx=131\.25, fy=-131\.25",
    ),
    "fx_nan": Case(
        lambda d: _intrinsics(d, fx=float("nan")),
        "intrinsics.json",
        r"impossible intrinsics: intrinsics must be finite",
    ),
    "principal_point_outside": Case(
        lambda d: _intrinsics(d, cx=500.0),
        "intrinsics.json",
        r"impossible intrinsics: principal point \(500\.0, 59\.5\) lies outside the 160x120 image",
    ),
    "empty_sequence": Case(
        lambda d: (d / "associations.txt").write_text("# timestamp rgb timestamp depth\n"),
        "associations.txt",
        r"empty sequence: no frames listed",
    ),
    # Taken in the order listed: accepted silently, the trajectory's time then went backwards
    # (and replay: refused it only after every service had started, naming no file).
    "timestamps_out_of_order": Case(
        _swap_two_frames, "associations.txt", r"line \d+: timestamp .* is before the previous line's"
    ),
    "bad_config_value": Case(
        lambda d: (d / "config.json").write_text('{"site": "a/b"}'),
        None,  # the value may come from the file or the environment: the line names the setting
        r"invalid configuration: site: String should match pattern",
        args=lambda d: [*_run(d), "--config", str(d / "config.json")],
    ),
    "misspelt_nested_option": Case(
        lambda d: (d / "config.json").write_text('{"cloud": {"mesh_interval": 1}}'),
        None,
        r"invalid configuration: cloud\.mesh_interval: Extra inputs are not permitted",
        args=lambda d: [*_run(d), "--config", str(d / "config.json")],
    ),
    "missing_config": Case(
        lambda d: None,
        "nope.json",
        r"config file not found",
        args=lambda d: [*_run(d), "--config", str(d / "nope.json")],
    ),
    "more_edges_than_frames": Case(
        _one_frame,
        "",
        r"1 frame.* 2 edges",
        args=lambda d: _run(d, "--edges", "2"),
    ),
    "corrupt_colour_mid_sequence": Case(
        lambda d: _garbage(d, "color/000003.png"),
        "color/000003.png",
        r"cannot read colour image \(missing or corrupt\)",
        args=lambda d: _run(d, "--edges", "1"),
        timeout_s=180.0,
        only_subprocess=True,
    ),
    "bad_argument": Case(
        lambda d: None,
        None,
        r"run: Invalid value for '--edges'",
        args=lambda d: _run(d, "--edges", "0"),
        only_subprocess=True,  # the console script's main() is what formats usage errors
    ),
    "config_not_an_object": _configured(
        "[1, 2]", r"the top level must be a JSON object of settings .*got list", "c.json"
    ),
    "config_is_a_folder": Case(
        lambda d: (d / "c.json").mkdir(),
        "c.json",
        r"is a folder, not a config file",
        args=lambda d: [*_run(d), "--config", str(d / "c.json")],
    ),
    "infinite_setting": _configured(
        '{"edge": {"ack_timeout_s": Infinity}}',
        r"invalid configuration: edge\.ack_timeout_s: .*finite number",
    ),
    # 1e300 s passed and overflowed the services' waits, killing their threads mid-run.
    "absurdly_long_time": _configured(
        '{"scheduler": {"decide_interval_s": 1e300}}',
        r"invalid configuration: scheduler\.decide_interval_s: .*at most 1e\+07 s",
    ),
    "edge_stop_under_run": _configured('{"edge": {"stop": 3}}', r"edge\.start / edge\.stop are set by a run"),
    "link_schedule_nan": _configured(
        '{"edge": {"link_rate_schedule": [[NaN, NaN]]}}',
        r"invalid configuration: edge\.link_rate_schedule\.0\.0: .*finite number",
    ),
    "bad_edge_frames": _configured(
        '{"run": {"edge_frames": [5, 0, 1]}}', r"run\.edge_frames must give 2 counts >= 0, got \[5, 0, 1\]"
    ),
    "override_for_an_edge_not_in_the_run": _configured(
        '{"run": {"edge_overrides": {"edge7": {"cpu_share": 0.5}}}}',
        r"run\.edge_overrides names edge7, not in this run \(edges: edge0, edge1\)",
    ),
    # run.edges counts where --edges is not given: the override of edge2 is then checked
    "run_edges_from_the_config": _configured(
        '{"run": {"edges": 3, "edge_overrides": {"edge2": {"params": {"fragment_frames": 2500}}}}}',
        r"edge2's settings .*fewer than 512 voxel blocks",
    ),
    "out_is_a_file": Case(
        lambda d: (d / "out").write_text("not a folder\n"),
        "out",
        r"the output path is a file, not a folder",
        args=lambda d: [*_run(d)[:-3], "--out", str(d / "out"), "--quiet"],
    ),
    "out_not_made_by_a_run": Case(
        lambda d: (d / "out" / "run").mkdir(parents=True),
        "out",
        r"holds run but neither \.edgerecon-run nor an edgerecon config\.json, so it is not an edgerecon "
        r"run's output folder: refusing",
        args=lambda d: [*_run(d)[:-3], "--out", str(d / "out"), "--quiet"],
    ),
    "serve_bad_endpoint": Case(
        lambda d: None,
        None,
        r"zenoh\.listen \['bogus'\]: Endpoints must be of the form",
        args=lambda d: ["serve", "router", "--listen", "bogus"],
        only_subprocess=True,  # serve sets up the process's logging
    ),
    "path_with_brackets": Case(
        lambda d: None,
        "scans/[v2]",  # printed as given (rich markup took "[v2]" for a tag and dropped it)
        r"no such file or folder",
        args=lambda d: ["run", "--dataset", str(d / "scans" / "[v2]"), "--out", str(d / "o"), "--quiet"],
    ),
    "replay_rate_zero": Case(
        lambda d: None,
        None,  # refused before the output is cleared or a service started (it was found by the edge)
        r"replay rate must be a positive number, got '0'",
        args=lambda d: ["run", "--dataset", f"replay:{d}@0", "--out", str(d / "o"), "--quiet"],
    ),
    # -------------------------------------------------------------------- edgerecon demo
    "demo_more_edges_than_frames": Case(
        lambda d: None,
        None,
        # 20: more than demo's old cap of 16 (run.edges allows 64), so the frames are what is refused
        r"10 frame\(s\) cannot be split over 20 edges",
        args=lambda d: ["demo", "--frames", "10", "--edges", "20", "--out", str(d / "demo"), "--quiet"],
    ),
    "demo_into_a_folder_with_its_own_scene": Case(
        lambda d: (d / "mine" / "scene").mkdir(parents=True),  # someone's recording, no run's marker
        "mine",
        r"holds scene but neither \.edgerecon-run nor an edgerecon config\.json.*"
        r"refusing to delete or overwrite",
        args=lambda d: ["demo", "--frames", "10", "--out", str(d / "mine"), "--quiet"],
    ),
    "demo_unknown_preset": Case(
        lambda d: None,
        None,
        r"unknown synthetic preset 'bogus'; presets: room",  # and nothing rendered first: one line
        args=lambda d: ["demo", "--preset", "bogus", "--out", str(d / "demo"), "--quiet"],
    ),
    "demo_scene_out_of_range": Case(
        lambda d: None,
        None,
        r"invalid scene: laps: ",
        args=lambda d: ["demo", "--laps", "inf", "--out", str(d / "demo"), "--quiet"],
    ),
    # -------------------------------------------------------------------- edgerecon bench
    "bench_frames_too_few_for_a_later_scenario": Case(
        lambda d: None,
        None,
        r"--frames must be at least 4 for two-edges-one-idle-peer, got 3",  # before any scenario ran
        args=lambda d: [
            "bench",
            "placement",
            "--scenario",
            "all",
            "--frames",
            "3",
            "--json",
            str(d / "p.json"),
        ],
    ),
    "bench_json_under_a_file": Case(
        lambda d: (d / "afile").write_text("a file\n"),
        "afile",
        r"--json .*afile is a file, not a folder",  # before the bench starts (folders missing are made)
        args=lambda d: [
            *["bench", "placement", "--scenario", "low-battery"],
            *["--json", str(d / "afile" / "sub" / "x.json")],
        ],
    ),
    # -------------------------------------------------------------------- edgerecon eval
    "eval_missing_dataset": Case(
        shutil.rmtree, "", r"dataset folder not found", args=lambda d: _eval(d, d.parent)
    ),
    "eval_missing_run": Case(lambda d: None, "run/trajectory.txt", r"does not exist", args=_eval),
    "eval_no_groundtruth": Case(
        lambda d: (_fake_run(d), (d / "groundtruth.txt").unlink()),
        "groundtruth.txt",
        r"does not exist",
        args=_eval,
    ),
    "eval_corrupt_trajectory": Case(
        lambda d: _fake_run(d, trajectory="0.0 1 2\n"),
        "run/trajectory.txt",
        r":1: expected 8 values",
        args=_eval,
    ),
    "eval_corrupt_mesh": Case(
        lambda d: _fake_run(d, mesh=b"this is no mesh\n"),
        "run/mesh.ply",
        r"not a PLY file",
        args=_eval,
        subprocess=True,
    ),
    "eval_json_under_a_file": Case(
        lambda d: (_fake_run(d), (d / "afile").write_text("a file\n")),
        "afile",
        r"--json .*afile is a file, not a folder",
        args=lambda d: [*_eval(d), "--json", str(d / "afile" / "x.json")],
    ),
}


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str
    folder: Path
    exception: BaseException | None = None


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EDGERECON_")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def _subprocess(case: Case, folder: Path) -> Result:
    case.breaks(folder)
    proc = subprocess.run(
        [*CLI, *case.args(folder)],
        capture_output=True,
        text=True,
        timeout=case.timeout_s,
        cwd=REPO,
        env=_clean_env(),
    )
    return Result(proc.returncode, proc.stdout, proc.stderr, folder)


@pytest.fixture(scope="module")
def cases_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bad-input")
    src = SyntheticSource(SyntheticConfig.from_preset("room", frames=N_FRAMES, width=160, height=120))
    write_tum_folder(root / "good", src, fps_hz=src.fps_hz)
    return root


@pytest.fixture(scope="module")
def subprocess_results(cases_root: Path) -> Iterator[dict[str, Future[Result]]]:
    """The subprocess cases, all started at once in the background; each test waits on its own."""
    pool = ThreadPoolExecutor(max_workers=3)
    futures = {}
    for name, case in CASES.items():
        if case.subprocess or case.only_subprocess:
            folder = cases_root / f"sub-{name}"
            shutil.copytree(cases_root / "good", folder)
            futures[name] = pool.submit(_subprocess, case, folder)
    yield futures
    pool.shutdown(wait=True)


def _in_process(case: Case, folder: Path) -> Result:
    from typer.testing import CliRunner

    from services.cli import app

    case.breaks(folder)
    unset: dict[str, str | None] = {k: None for k in os.environ if k.startswith("EDGERECON_")}
    res = CliRunner().invoke(app, case.args(folder), env=unset)
    exc = None if isinstance(res.exception, SystemExit) else res.exception
    return Result(res.exit_code, res.stdout, res.stderr, folder, exc)


def _check(case: Case, res: Result) -> None:
    both = res.stdout + res.stderr
    assert res.exception is None, f"{type(res.exception).__name__}: {res.exception}"
    assert "Traceback" not in both, both[-3000:]
    assert res.returncode == 2, f"exit {res.returncode}: {both[-2000:]}"
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{res.stderr}"
    line = lines[0]
    assert line.startswith("error: "), line
    if case.file is not None:
        named = res.folder / case.file if case.file else res.folder
        assert str(named) in line, f"{line!r} does not name {named}"
    assert re.search(case.problem, line), f"{line!r} does not say {case.problem!r}"


def _params(subprocess_mode: bool) -> list:
    out = []
    for name, case in CASES.items():
        if subprocess_mode and not (case.subprocess or case.only_subprocess):
            continue
        if not subprocess_mode and case.only_subprocess:
            continue
        why = case.xfail or (case.xfail_subprocess if subprocess_mode else "")
        marks = [pytest.mark.xfail(strict=True, reason=why)] if why else []
        out.append(pytest.param(name, id=name, marks=marks))
    return out


@pytest.mark.parametrize("name", _params(subprocess_mode=False))
def test_bad_input_in_process(name: str, cases_root: Path, subprocess_results: dict) -> None:
    # (asking for subprocess_results starts the slow subprocess cases before the first of these)
    folder = cases_root / name
    shutil.copytree(cases_root / "good", folder)
    _check(CASES[name], _in_process(CASES[name], folder))


@pytest.mark.parametrize("name", _params(subprocess_mode=True))
def test_bad_input_subprocess(name: str, subprocess_results: dict[str, Future[Result]]) -> None:
    _check(CASES[name], subprocess_results[name].result())


def test_good_folder_is_accepted(cases_root: Path) -> None:
    """The untouched folder opens, so every failure above is caused by its one break."""
    from edge_node.sources import open_source

    src = open_source(str(cases_root / "good"))
    assert len(src) == N_FRAMES
    assert src.frame(N_FRAMES - 1).color.shape == (120, 160, 3)


def test_a_run_refused_for_its_settings_leaves_the_last_runs_results_alone(cases_root: Path) -> None:
    """Every check comes before anything is cleared: a bad edge override, an override for an
    edge not in the run, or bad edge_frames leaves the previous run's mesh, trajectory, store
    and logs where they were; a folder a run did not make is never cleared."""
    from services.config import Settings
    from services.orchestrator import RunConfigError, run_local

    out = cases_root / "previous-run"
    (out / "run" / "logs").mkdir(parents=True)
    (out / "cloud-store").mkdir()
    for name in ("config.json", "report.json", "mesh.ply", "trajectory.txt", "run/logs/edge0.log"):
        (out / name).write_text("from the last run\n")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    bad = [
        ({"edge_overrides": {"edge1": {"params": {"fragment_frames": 2500}}}}, {}),
        ({"edge_overrides": {"edge7": {"cpu_share": 0.5}}}, {}),
        ({"edge_frames": [3]}, {}),
        ({"edges": 9}, {}),  # more edges than the six frames
        ({}, {"zenoh": {"cfg": ["no/such/key:1"]}}),
    ]
    for run, other in bad:
        settings = Settings.model_validate({"run": {"quiet": True, **run}, **other})
        with pytest.raises(RunConfigError):
            run_local(settings, str(cases_root / "good"), out)
        assert sorted(p.relative_to(out) for p in out.rglob("*")) == before, run
        assert (out / "mesh.ply").read_text() == "from the last run\n"
    # Not a run's folder (no config.json, no marker): refused, nothing touched.
    (out / "config.json").unlink()
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    (out / "config.json").write_text('{"run": {}}')  # someone else's config.json
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(RunConfigError, match="not an edgerecon run's output folder"):
        run_local(Settings.model_validate({"run": {"quiet": True}}), str(cases_root / "good"), out)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


def test_a_run_clears_every_output_of_the_last_one(tmp_path: Path) -> None:
    """The next run in a run's folder removes all that the last one wrote, the report and its
    figures included: a run that then fails or is interrupted leaves no old report beside its
    own partial results (report.json, report.html, cloud_stats.json and the PNGs stayed)."""
    from services.orchestrator import RUN_MARKER, RUN_OUTPUTS, _clear_output

    out = tmp_path / "out"
    (out / "run").mkdir(parents=True)
    (out / "cloud-store").mkdir()
    (out / RUN_MARKER).write_text("")
    for name in RUN_OUTPUTS:
        if not (out / name).exists():
            (out / name).write_text("from the last run\n")
    (out / "scene").mkdir()  # a demo's rendered scene is its input, not an output: kept
    assert {"report.json", "report.html", "cloud_stats.json", "trajectory_edges.txt"} <= set(RUN_OUTPUTS)
    assert any(n.endswith(".png") for n in RUN_OUTPUTS)
    _clear_output(out)
    assert sorted(p.name for p in out.iterdir()) == sorted([RUN_MARKER, "scene"])


def test_a_ctrl_c_while_the_services_stop_leaves_none_running(tmp_path: Path) -> None:
    """A second Ctrl-C while a run stops its services is ignored until they have stopped (the
    services run in sessions of their own and never see the terminal's SIGINT: cut short, the
    stop left the router and the cloud running, orphaned)."""
    import signal
    import threading
    import time

    from services.config import Settings
    from services.orchestrator import LocalCluster, _Proc

    before = signal.getsignal(signal.SIGINT)
    cluster = LocalCluster(Settings(), tmp_path)
    slow_stop = (
        "import signal, sys, time; "
        "signal.signal(signal.SIGTERM, lambda *a: (time.sleep(1.0), sys.exit(0))); time.sleep(60)"
    )
    for i, role in enumerate(("edge", "cloud", "router")):
        p = subprocess.Popen([sys.executable, "-c", slow_stop], start_new_session=True)
        cluster.procs.append(_Proc(f"n{i}", role, p, tmp_path / f"n{i}.log"))
    time.sleep(0.5)  # their SIGTERM handlers are installed
    timer = threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGINT))  # the Ctrl-C
    timer.start()
    try:
        codes = cluster.stop_all(timeout_s=10)
    finally:
        timer.join()
        for p in cluster.procs:
            if p.popen.poll() is None:
                p.popen.kill()
    assert codes == {"n0": 0, "n1": 0, "n2": 0}
    assert signal.getsignal(signal.SIGINT) is before  # restored


def test_demo_warns_when_its_scene_has_too_few_frames_a_lap() -> None:
    """40 frames over the default 2 laps: 20 a lap, steps tracking loses (measured: ATE 0.79 m,
    F-score 0.07, where 240 frames give 2.9 mm and 0.988); the warning names a --laps that works."""
    from services.cli import lap_warning

    assert lap_warning(240, 2.0) == "" and lap_warning(120, 2.0) == ""
    msg = lap_warning(40, 2.0)
    assert "20 frames a lap (the default: 120)" in msg and "--laps 0.33" in msg
    assert "--laps 0.1" in lap_warning(10, 2.0)  # never below the option's minimum


def test_a_router_that_cannot_listen_says_so_in_one_line() -> None:
    """The port is taken: exit 2 and one line naming the router and zenoh's reason."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [*CLI, "serve", "router", "--listen", f"tcp/127.0.0.1:{port}"],
            capture_output=True,
            text=True,
            timeout=90,
            cwd=REPO,
            env=_clean_env(),
        )
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert re.match(r"error: zenoh router cannot open: .*Address already in use", lines[0]), lines[0]


def test_json_paths_are_checked_before_the_work_and_missing_folders_are_fine(tmp_path: Path) -> None:
    import typer

    from services.cli import _writable_file

    _writable_file(tmp_path / "new" / "deeper" / "x.json")  # made when written: accepted
    (tmp_path / "f").write_text("x")
    for bad in (tmp_path, tmp_path / "f" / "x.json"):
        with pytest.raises(typer.Exit):
            _writable_file(bad)


def test_a_run_port_held_by_another_program_is_one_line(cases_root: Path, tmp_path: Path) -> None:
    """run.port taken by a program that is not a Zenoh router: the router could not listen, the
    port answered anyway, and the run died in a Zenoh traceback (exit 1). Now refused before
    anything starts."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        case = _configured(json.dumps({"run": {"port": port}}), rf"run\.port {port} is in use .*pick another")
        folder = tmp_path / "held"
        shutil.copytree(cases_root / "good", folder)
        _check(case, _in_process(case, folder))


def _run_without_depth(
    cases_root: Path, folder: Path, out: Path, *, frames: int
) -> subprocess.CompletedProcess[str]:
    """``edgerecon run`` (one edge) of the good folder with its first ``frames`` depth images zero."""
    shutil.copytree(cases_root / "good", folder)
    for png in sorted((folder / "depth").iterdir())[:frames]:
        shape = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).shape
        cv2.imwrite(str(png), np.zeros(shape, np.uint16))
    args = ["run", "--dataset", str(folder), "--out", str(out), "--edges", "1", "--quiet"]
    return subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=180, cwd=REPO, env=_clean_env()
    )


def test_a_bad_frame_where_an_edges_part_starts_is_bad_input(cases_root: Path, tmp_path: Path) -> None:
    """Each edge opens its own part; an 8-bit depth PNG where edge1's part starts ended the run
    as "run failed: edge1 exited with status 2" (exit 1), where one edge finding it mid-run
    gives the file's one line and exit 2 (the edge review). Now the same."""
    folder = tmp_path / "bad-part"
    shutil.copytree(cases_root / "good", folder)
    third = sorted((folder / "depth").iterdir())[N_FRAMES // 2]
    depth = cv2.imread(str(third), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(third), (depth // 256).astype(np.uint8))
    out = tmp_path / "out"
    args = ["run", "--dataset", str(folder), "--out", str(out), "--edges", "2", "--quiet"]
    proc = subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=180, cwd=REPO, env=_clean_env()
    )
    text = " ".join((proc.stdout + proc.stderr).split())
    assert proc.returncode == 2, text[-2000:]
    assert (
        text.startswith("error: ") and third.name in text and "16-bit" in text and "run failed" not in text
    ), text


def test_a_first_frame_with_no_depth_in_range_is_fused_as_nothing(cases_root: Path, tmp_path: Path) -> None:
    """Frame 0's depth all zero (a covered lens; depth in other units looks the same): Open3D's
    "No block is touched" ended the edge on it (exit 1, the error line Open3D's memory dump).
    Now the frame fuses nothing, the edge says why once in its log, and the run goes on."""
    out = tmp_path / "out"
    proc = _run_without_depth(cases_root, tmp_path / "no-depth", out, frames=1)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["per_edge"]["edge0"]["frames_no_depth"] >= 1
    # The track starts at frame 1 (frame 0 as its reference lost every later frame; the 6
    # frames move fast: 3 lost with frame 0 intact too).
    assert report["per_edge"]["edge0"]["frames_lost"] <= N_FRAMES // 2, report["per_edge"]["edge0"]
    assert ply_vertex_count(out / "mesh.ply")
    log = (out / "run" / "logs" / "edge0.log").read_text()
    assert "has no depth within 0-4 m" in log and "depth_scale" in log


def test_a_run_that_fuses_nothing_fails_and_says_why(cases_root: Path, tmp_path: Path) -> None:
    """Every depth image zero: the run printed its summary and "wrote mesh.ply" (a mesh of no
    vertices) and exited 0, the cause only in the edge's log. Now it ends with one line naming
    the lost and depthless frames and the log, and exit 1."""
    out = tmp_path / "out"
    proc = _run_without_depth(cases_root, tmp_path / "no-depth-at-all", out, frames=N_FRAMES)
    text = " ".join((proc.stdout + proc.stderr).split())
    assert proc.returncode == 1, text[-2000:]
    assert "no reconstruction: the mesh is empty" in text and "with no depth in range" in text, text[-2000:]
    assert "Read PLY failed" not in text
    assert ply_vertex_count(out / "mesh.ply") == 0


@pytest.mark.parametrize(
    ("settings", "role", "said"),
    [
        ({"sealing": {"enabled": True, "key_file": "{dir}/short.key"}}, "edge", "neither 64 hex digits"),
        ({"zenoh": {"tls_certs_dir": "{dir}/no-certs"}}, "edge", "ca.pem: TLS file missing"),
        ({"zenoh": {"tls_certs_dir": "{dir}/no-certs"}}, "router", "ca.pem: TLS file missing"),
    ],
)
def test_a_node_with_unusable_key_files_says_so_in_one_line(
    tmp_path: Path, settings: dict, role: str, said: str
) -> None:
    """A sealing key of the wrong length and missing TLS files ended `serve` in a traceback
    (exit 1; the security review); now one line and exit 2, before anything opens."""
    (tmp_path / "short.key").write_bytes(b"short")
    (tmp_path / "no-certs").mkdir()
    config = tmp_path / "c.json"
    config.write_text(json.dumps(settings).replace("{dir}", str(tmp_path)))
    proc = subprocess.run(
        [*CLI, "serve", role, "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
        env=_clean_env(),
    )
    text = " ".join((proc.stdout + proc.stderr).split())
    assert proc.returncode == 2 and said in text and "Traceback" not in text, text[-2000:]
