"""End to end: router, scheduler, cloud and two edges as separate processes on loopback.

A short synthetic sequence (two laps of the room, each edge takes one) is reconstructed by the
real services; meanwhile the test publishes malformed payloads on fragment keys, which the cloud
must refuse with a logged reason while it keeps running.
"""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import zenoh

from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from proto import Keys, encode
from services.config import Settings
from services.orchestrator import free_port, run_local
from services.runtime import zenoh_config
from tests.browser import WEBGL, chromium, screenshot

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Recorded at 10 Hz and replayed in real time, so that the run lasts long enough for the cloud
    # to publish meshes while frames still flow (what the live view is checked on).
    cfg = SyntheticConfig.from_preset("room", frames=120, laps=2.0, width=160, height=120, fps_hz=10.0)
    src = SyntheticSource(cfg)
    out = tmp_path_factory.mktemp("scene")
    write_tum_folder(out, src, fps_hz=src.fps_hz, gt_mesh=src.visible_mesh(), gt_mesh_full=src.scene_mesh())
    return out


def _inject_bad_fragments(port: int, stop: threading.Event, sent: list[str]) -> None:
    settings = Settings()
    settings.zenoh.connect = [f"tcp/127.0.0.1:{port}"]
    keys = Keys(settings.site)
    deadline = time.time() + 60
    while not stop.is_set() and time.time() < deadline:
        try:
            session = zenoh.open(zenoh_config(settings.zenoh))
            break
        except zenoh.ZError:
            time.sleep(0.2)
    else:
        return
    try:
        # Wait until the cloud is up, then feed it garbage, a truncated message and a wrong schema.
        while not stop.is_set() and time.time() < deadline:
            alive = [
                str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_all(), timeout=1) if r.ok
            ]
            if any(k.endswith("/cloud") for k in alive):
                break
            time.sleep(0.2)
        from proto import Ack

        valid_other = encode(Ack(edge_id="intruder", seq=0, status="stored"))
        for i, payload in enumerate(
            [b"\x00garbage\xff" * 10, valid_other[: len(valid_other) // 2], valid_other]
        ):
            session.put(
                keys.fragment("intruder", i), payload, congestion_control=zenoh.CongestionControl.BLOCK
            )
            sent.append(keys.fragment("intruder", i))
    finally:
        session.close()


def _viewer_during_run(port: int, stop: threading.Event, out: dict, tmp: Path) -> None:
    """Start `edgerecon view` against the running system; screenshot it once its mesh holds half
    of the run's fragments (or at the end of the run)."""
    http = free_port()
    exe = chromium()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "view",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--port",
            str(http),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not stop.is_set():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http}/state.json", timeout=2) as r:
                    state = json.loads(r.read())
            except OSError:
                state = {}
            if proc.poll() is not None:
                out["viewer_rc"] = proc.returncode
                return
            mesh = state.get("mesh") or {}
            if (mesh.get("triangles") or 0) > 0 and "mesh_seen_unix_s" not in out:
                out["mesh_seen_unix_s"] = time.time()
            # The picture is taken of a mesh with half of the run's 12 fragments in it (or the
            # last one the run served): the first mesh may hold a single fragment.
            fused = (state.get("cloud") or {}).get("fragments_fused") or 0
            if "mesh_seen_unix_s" in out and (fused >= 6 or stop.is_set()):
                break
            time.sleep(0.5)
        if "mesh_seen_unix_s" not in out or exe is None:
            return
        png = tmp / "viewer.png"
        screenshot(f"http://127.0.0.1:{http}/", png, tmp, size="800,600", extra=WEBGL)
        out["screenshot"] = png
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_two_edges_end_to_end(scene: Path, tmp_path: Path) -> None:
    settings = Settings()
    settings.run.quiet = True
    settings.run.port = free_port()
    settings.run.timeout_s = 600
    settings.edge.params.fragment_frames = 15
    settings.edge.realtime = True
    settings.cloud.mesh_interval_s = 1.0
    out = tmp_path / "run"
    stop = threading.Event()
    sent: list[str] = []
    injector = threading.Thread(target=_inject_bad_fragments, args=(settings.run.port, stop, sent))
    injector.start()
    seen: dict = {}
    viewer = threading.Thread(target=_viewer_during_run, args=(settings.run.port, stop, seen, tmp_path))
    viewer.start()
    try:
        report = run_local(settings, str(scene), out, n_edges=2)
        t_end = time.time()
    finally:
        stop.set()
        viewer.join(120)
        injector.join(30)

    for name in ("mesh.ply", "trajectory.txt", "report.json", "config.json"):
        assert (out / name).exists(), name
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["frames"] == 120 and on_disk["edges"] == 2
    # Both edges in one world frame, every fragment fused, every frame in the trajectory.
    assert all(v["joined"] for v in report["cloud"]["edges"].values()), report["cloud"]["edges"]
    n_frags = sum(e["fragments"] for e in report["per_edge"].values())
    assert report["cloud"]["fragments_fused"] == n_frags
    lines = [ln for ln in (out / "trajectory.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(lines) == 120
    # The cloud's own figures: every fragment's receipt and latency breakdown, and a timeline of
    # its main thread's stages (start after the node's start, duration) that ends with a mesh.
    cs = json.loads((out / "cloud_stats.json").read_text())
    assert len(cs["fragment_received_s"]) == len(cs["fragment_trace_ms"]) == n_frags
    assert all(len(v) == 4 and v == sorted(v) for v in cs["fragment_trace_ms"].values())
    tl = cs["main_thread_timeline_s"]
    assert {"fuse", "mesh"} <= {name for name, _, _ in tl}
    assert all(t >= 0 and dt >= 0 for _, t, dt in tl)
    starts = [t for _, t, _ in tl]
    assert all(b >= a - 0.002 for a, b in itertools.pairwise(starts))  # one thread, in turn
    assert min(cs["fragment_received_s"].values()) <= tl[0][1] + tl[0][2]
    for e in report["per_edge"].values():
        assert e["fps"] > 0 and e["frame_ms_p95"] >= e["frame_ms_p50"] > 0
        assert e["energy_source"] == "modelled" and e["energy_j"] > 0
    assert 0 < report["network"]["bytes_total"] < report["network"]["raw_rgbd_bytes"]
    assert report["energy"]["total_j"] > 0 and report["energy"]["edp_js"] > 0
    acc = report["accuracy"]
    assert acc["reference_kind"] == "gt_mesh"
    assert acc["ate_rmse_m"] < 0.10, acc
    assert acc["fscore"] > 0.6, acc
    # The malformed payloads were refused, with a reason in the log, and the cloud carried on.
    assert len(sent) == 3
    assert report["cloud"]["fragments_rejected"] >= 3
    log = (out / "run" / "logs" / "cloud.log").read_text()
    assert "refused fragment" in log and "intruder" in log
    assert np.isfinite(acc["chamfer_m"])
    # report.html was written; the live view showed the cloud's mesh while the run was going.
    assert (out / "report.html").stat().st_size > 10_000
    # The live view (started before the router: it waits for it) showed a mesh during the run.
    assert seen.get("viewer_rc") is None, f"the viewer exited early with status {seen.get('viewer_rc')}"
    assert seen.get("mesh_seen_unix_s", float("inf")) < t_end, "the live view got no mesh during the run"
    if chromium() is None:
        pytest.skip("no chromium: the live-view screenshot was not taken (make test-deps installs it)")
    img = mpimg.imread(seen["screenshot"])[..., :3]
    centre = img[200:520, 250:650]
    not_bg = np.abs(centre - np.array([27, 32, 39]) / 255.0).max(axis=2) > 0.06
    assert not_bg.mean() > 0.2, f"live view canvas is {not_bg.mean():.0%} non-background"
