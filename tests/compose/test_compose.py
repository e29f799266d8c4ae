"""The `docker compose up` bench end to end: containers, Zenoh between them, restarts, accuracy.

Two routers (edge site, cloud site), cloud, scheduler and two CPU-limited edges replaying the
synthetic room (docker-compose.yml). The tests run in order against one running project:
every node healthy and visible through the Zenoh CLI container, an edge stopped mid-stream and
started again without losing an acknowledged fragment, the cloud killed and restarted from its
store, and the final mesh scored against the scene's ground-truth mesh.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from compose_bench import ROOT, Bench

from services.linkshape import clear_uplink, conditions

pytestmark = pytest.mark.compose

NODES = {  # compose service -> node id
    "router-cloud": "router-cloud",
    "router-edge": "router-edge",
    "cloud": "cloud",
    "scheduler": "scheduler",
    "edge0": "edge0",
    "edge1": "edge1",
}
EDGES = ("edge0", "edge1")
SITE = "local"
HEALTHY_TIMEOUT_S = 300.0
RUN_TIMEOUT_S = 600.0
FSCORE_MIN = 0.8
TRAJECTORY_COVERAGE_MIN = 0.95


def _cloud(bench: Bench) -> dict[str, Any] | None:
    st = bench.status("cloud")
    return st["stats"] if st else None


def test_edge_restart_loses_no_acknowledged_fragment(bench: Bench) -> None:
    """Stop edge1 mid-stream (a third of its frames done), start it again: the cloud's store
    only grows, the restarted edge goes on after the last fragment the cloud stored (it asks,
    docs/COMPOSE.md) instead of making its stream again, and it ends with nothing
    unacknowledged. The first test of the bench: an edge streams its part in 11-20 s, and it
    was done before every node was healthy (30-45 s), so this stopped a finished edge and
    never a stream (the compose review)."""

    def edge1_a_third_in() -> dict[str, Any] | None:
        st = bench.status("edge1")
        if st is None:
            return None
        s = st["stats"]
        third = st["state"] == "running" and 3 * s["frames_done"] >= s["frames_total"]
        return st if third or st["state"] in ("draining", "done", "error") else None

    st = bench.wait_for("edge1 a third in", edge1_a_third_in, RUN_TIMEOUT_S, poll_s=0.2)
    print(f"stopping edge1 in state {st['state']} at frame {st['stats']['frames_done']}")
    assert st["state"] == "running" and st["stats"]["frames_done"] < st["stats"]["frames_total"], (
        f"edge1 was {st['state']} at frame {st['stats']['frames_done']} before it could be stopped mid-stream"
    )
    bench.compose("stop", "edge1", timeout_s=120)
    before = bench.wait_for("cloud status", lambda: _cloud(bench), 60)
    bench.compose("start", "edge1", timeout_s=120)

    def edge1_done_again() -> dict[str, Any] | None:
        st = bench.status("edge1")
        if st is None:
            return None
        assert st["state"] != "error", f"edge1 after restart: {st['state']} {st['stats']}"
        done = st["state"] == "done" and st["stats"]["fragments_unacked"] == 0
        return st if done else None

    again = bench.wait_for("edge1 done after restart", edge1_done_again, RUN_TIMEOUT_S)
    after = bench.wait_for("cloud status", lambda: _cloud(bench), 60)
    assert after["fragments_stored"] >= before["fragments_stored"], (before, after)
    print(f"edge1 restarted: {again['stats']['frames_resumed']} frames already stored, skipped")
    if before["edges"].get("edge1", {}).get("fragments"):
        # The cloud held some of edge1's fragments: the edge resumed after them.
        assert again["stats"]["frames_resumed"] > 0, (before["edges"]["edge1"], again["stats"])


def test_every_node_healthy_with_its_own_settings(bench: Bench) -> None:
    bench.wait_for(
        "all healthy",
        lambda: all(bench.health(s) == "healthy" for s in NODES) or None,
        HEALTHY_TIMEOUT_S,
    )
    scene = bench.container("scene")
    scene.reload()
    assert scene.attrs["State"]["ExitCode"] == 0, "the scene job did not render the dataset"
    for service, node_id in NODES.items():
        st = bench.status(service)
        assert st is not None and st["node_id"] == node_id, f"{service} answers as {st}"
        assert st["state"] != "error", f"{service}: {st}"
    # Each edge has its own CPU share, profile and part of the scene (from the compose file).
    cpus = {e: bench.container(e).attrs["HostConfig"]["NanoCpus"] / 1e9 for e in EDGES}
    assert cpus == {"edge0": 1.0, "edge1": 0.75}, cpus
    frames = {}
    for e, profile in zip(EDGES, ("laptop-cpu", "raspberry-pi-5"), strict=True):
        s = bench.status(e)["stats"]
        assert s["profile"] == profile, s["profile"]
        frames[e] = s["frames_total"]
    assert frames == {"edge0": 120, "edge1": 120}, frames


def test_nodes_visible_through_zenoh_cli(bench: Bench) -> None:
    """The `inspect` profile's Zenoh CLI, on the edge network, sees every node."""
    z = "zenoh --mode client --connect tcp/router-edge:7447"
    script = (
        f"{z} liveliness get -k 'edgerecon/v1/{SITE}/alive/*' && "
        f"for n in {' '.join(NODES.values())}; do "
        f"{z} get -s edgerecon/v1/{SITE}/status/$n --line 'status {{key}}' || exit 1; "
        f"{z} get -s edgerecon/v1/{SITE}/status/$n --decoder edgerecon --line 'json {{value}}' || exit 1; "
        "done && "
        f"{z} get -s 'edgerecon/**/status/**' --line 'any {{key}}' && "
        f"{z} get -s '@/**' --line 'admin {{key}}'"
    )
    out = bench.compose(
        "--profile", "inspect", "run", "--rm", "-T", "--entrypoint", "sh", "zenoh-cli", "-c", script,
        timeout_s=180,
    )  # fmt: skip
    alive = {line for line in out.splitlines() if '"status": "ALIVE"' in line}
    for node_id in NODES.values():
        assert any(f'"edgerecon/v1/{SITE}/alive/{node_id}"' in line for line in alive), (node_id, out)
        assert f"status edgerecon/v1/{SITE}/status/{node_id}" in out.splitlines(), (node_id, out)
    assert any(line.startswith("any edgerecon/") for line in out.splitlines()), out
    # edgerecon's decoder plugin (installed with the package) prints each status as JSON.
    decoded = [json.loads(line[5:]) for line in out.splitlines() if line.startswith("json ")]
    assert {m["body"]["node_id"] for m in decoded} >= set(NODES.values()), out
    assert all(m["schema"] == "edgerecon.NodeStatus" for m in decoded), out
    # The routers answer on their admin space (zenoh.adminspace, read only).
    assert any(re.fullmatch(r"admin @/[0-9a-f]+/router", line) for line in out.splitlines()), out


SINK = """
import socket, sys
srv = socket.create_server(("0.0.0.0", int(sys.argv[1])))
while True:
    c, _ = srv.accept()
    while c.recv(1 << 16):
        pass
    c.sendall(b"k")
    c.close()
"""
SEND = """
import socket, sys, time
n, host, port = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
for _ in range(50):
    try:
        s = socket.create_connection((host, port), timeout=30); break
    except OSError:
        time.sleep(0.2)
t0 = time.perf_counter(); s.sendall(bytes(n)); s.shutdown(socket.SHUT_WR); s.recv(1)
print(8 * n / (time.perf_counter() - t0))
"""
SINK_PORT = 18099


def _send_rate_bps(bench: Bench, service: str, to: str, nbytes: int) -> float:
    rc, out = bench.container(service).exec_run(
        ["python", "-c", SEND, str(nbytes), to, str(SINK_PORT)], demux=False
    )
    text = out.decode(errors="replace").strip()
    assert rc == 0, f"timed send from {service}: {text}"
    return float(text.splitlines()[-1])


def test_an_edges_uplink_shaped_with_tc_holds_its_transfers_to_the_rate(bench: Bench) -> None:
    """`edgerecon shape edge0 --rate-bps 8e6`: the kernel's token bucket on edge0's interface
    (set from the host in its network namespace) holds a 2 MB transfer from edge0 to its router
    to that rate, leaves edge1 alone, and is named with edge0's CPU limit; cleared, the link is
    fast again. The edge's Zenoh traffic crosses that interface (containers share no memory for
    Zenoh's shared-memory transport to take it past), and its own measured uplink is printed."""
    edge0 = bench.container("edge0")
    st = bench.status("edge0")
    rc, out = edge0.exec_run(["cat", "/sys/class/net/eth0/statistics/tx_bytes"])
    assert rc == 0 and st is not None, out
    assert int(out) >= st["stats"]["bytes_sent"] > 0, (int(out), st["stats"]["bytes_sent"])
    bench.container("router-edge").exec_run(["python", "-c", SINK, str(SINK_PORT)], detach=True)
    base = _send_rate_bps(bench, "edge0", "router-edge", 2_000_000)
    cli = [sys.executable, "-m", "services.cli", "shape", "edge0", "--project", bench.project]
    res = subprocess.run(
        [*cli, "--rate-bps", "8e6"], capture_output=True, text=True, timeout=60, cwd=ROOT, check=False
    )
    assert res.returncode == 0, res.stdout + res.stderr
    shown = json.loads(res.stdout)
    assert shown[0]["cpus"] == 1.0 and shown[0]["uplink"]["rate_bps"] == 8e6, shown
    try:
        shaped = _send_rate_bps(bench, "edge0", "router-edge", 2_000_000)
        other = _send_rate_bps(bench, "edge1", "router-edge", 2_000_000)
        q = conditions(edge0)["uplink"]
        st = bench.status("edge0")
        own = {k: (st or {}).get("stats", {}).get(k) for k in ("link_rate_bps", "link_rate_source")}
        print(
            f"edge0 uplink: {base / 1e6:.0f} Mbit/s, shaped to 8 Mbit/s {shaped / 1e6:.2f} Mbit/s "
            f"(edge1 {other / 1e6:.0f} Mbit/s); the bucket passed {q['bytes_sent']} bytes, "
            f"dropped {q['drops']} packets; edge0's own last measurement of its uplink: {own}"
        )
        assert 0.7 * 8e6 < shaped < 1.2 * 8e6, shaped
        assert base > 5 * 8e6 and other > 5 * 8e6, (base, other)
        assert q["bytes_sent"] >= 2_000_000, q
    finally:
        assert clear_uplink(edge0)
    assert conditions(edge0)["uplink"] is None
    assert _send_rate_bps(bench, "edge0", "router-edge", 2_000_000) > 5 * 8e6


def _finished(bench: Bench) -> dict[str, Any] | None:
    """The cloud's stats once both edges are done and a mesh holds every fragment."""
    edges = [bench.status(e) for e in EDGES]
    if not all(st and st["state"] == "done" for st in edges):
        return None
    c = _cloud(bench)
    if not c or not c.get("all_complete") or c.get("inbox"):
        return None
    mesh = c.get("mesh") or {}
    if not mesh.get("seq") or sorted(mesh.get("edges_joined", [])) != sorted(EDGES):
        return None
    if mesh.get("fragments_fused") != c["fragments_fused"]:
        return None
    return c


def test_every_fragment_stored_once_and_mesh_written(bench: Bench) -> None:
    """Each edge's stream 0..final_seq is complete and fused once, and the store holds it."""
    c = bench.wait_for("mesh of every fragment", lambda: _finished(bench), RUN_TIMEOUT_S)
    per_edge = {e: c["edges"][e] for e in EDGES}
    for e, v in per_edge.items():
        assert v["complete"] and v["fragments"] == v["final_seq"] + 1, (e, v)
    streams = sum(v["final_seq"] + 1 for v in per_edge.values())
    assert c["fragments_fused"] == streams, c
    # The store may also keep a fragment of the stopped run that the replay superseded
    # (docs/COMPOSE.md, "Known issues"), never fewer than the streams.
    assert c["fragments_stored"] >= streams, c
    assert c["fragments_rejected"] == 0, c["last_reject_reason"]
    assert c["mesh"]["triangles"] > 10_000, c["mesh"]


def test_cloud_killed_and_restarted_reloads_its_store(bench: Bench) -> None:
    """SIGKILL, no goodbye: what the cloud acknowledged is in its volume and comes back."""
    before = _cloud(bench)
    assert before is not None
    bench.container("cloud").kill()
    bench.compose("start", "cloud", timeout_s=120)
    c = bench.wait_for("cloud reloaded", lambda: _finished(bench), RUN_TIMEOUT_S)
    assert c["fragments_reloaded"] == before["fragments_stored"] == c["fragments_stored"], (before, c)


def test_mesh_fscore_against_ground_truth(bench: Bench, tmp_path: Path) -> None:
    from services.evaluate import evaluate

    bench.wait_for("final mesh", lambda: _finished(bench), RUN_TIMEOUT_S)
    run_dir, scene_dir = tmp_path / "run", tmp_path / "scene"
    run_dir.mkdir()
    scene_dir.mkdir()
    for name in ("mesh.ply", "trajectory.txt"):
        bench.copy_out("cloud", f"/data/cloud/out/{name}", run_dir)
    for name in ("groundtruth.txt", "gt_mesh.ply"):
        bench.copy_out("edge0", f"/data/scene/{name}", scene_dir)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    acc = evaluate(scene_dir, run_dir, threshold_m=0.05)
    print(
        f"compose mesh: fscore {acc['fscore']:.3f} chamfer {acc['chamfer_m'] * 100:.1f} cm "
        f"ATE {acc['ate_rmse_m'] * 100:.1f} cm over {acc['trajectory_frames']} frames"
    )
    assert acc["reference_kind"] == "gt_mesh"
    # Every frame of both streams, once. The restarted edge resumes where the store ends (240
    # of 240 frames once it did; 235 and 228 when it made its stream again from frame 0); a
    # fragment relayed by a peer past a hole in the stored run can still be made again
    # (docs/COMPOSE.md, "Known issues"), hence a bound a little under 1.
    coverage = acc["trajectory_frames"] / acc["groundtruth_frames"]
    assert TRAJECTORY_COVERAGE_MIN <= coverage <= 1.0, acc
    assert acc["fscore"] >= FSCORE_MIN, acc
