"""The README's Zenoh CLI commands (``zenoh-cli``, a test dependency) against real nodes.

A router and a scheduler run as ``edgerecon serve`` processes on loopback; the commands are the
README's, word for word but for the port: statuses decoded by edgerecon's decoder plugin
(``--decoder edgerecon``, registered by the package's entry point), liveliness, the router's
admin space, and a subscription to telemetry this test publishes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from proto import Keys, MeshBlob, OffloadProgress, Telemetry, encode
from proto.cli_decoder import decode_to_json
from services.orchestrator import _wait_port, free_port

REPO = Path(__file__).resolve().parents[1]
ZENOH = shutil.which("zenoh", path=str(Path(sys.executable).parent)) or shutil.which("zenoh")
_SCRIPT = Path(sys.executable).with_name("edgerecon")
EDGERECON = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "services.cli"]

pytestmark = pytest.mark.integration


def _telemetry(n: int) -> Telemetry:
    return Telemetry(
        node_id="edge9",
        role="edge",
        profile="raspberry-pi-5",
        unix_s=time.time(),
        cpu_load=0.5,
        queue_depth=n,
        frames_behind=0,
        exec_ms={"track": 12.5},
        bytes_sent=0,
        frames_done=n,
    )


def test_the_decoder_prints_a_message_as_one_json_line_with_arrays_summarised() -> None:
    line = decode_to_json("edgerecon/v1/local/telemetry/edge9", encode(_telemetry(3)))
    assert "\n" not in line
    msg = json.loads(line)
    assert msg["schema"] == "edgerecon.Telemetry" and msg["v"] == 1
    assert msg["body"]["queue_depth"] == 3 and msg["body"]["exec_ms"] == {"track": 12.5}
    # An array is its header (dtype, shape, bytes on the wire), never its values; bytes their length.
    progress = OffloadProgress(
        edge_id="edge0", session=1, fragment_seq=2, packets_before=3, T_edge_cam_last=np.eye(4)
    )
    arr = json.loads(decode_to_json("k", encode(progress)))["body"]["T_edge_cam_last"]
    assert arr["array"] == "float64" and arr["shape"] == [4, 4] and arr["wire_bytes"] > 128
    blob = json.loads(decode_to_json("k", encode(MeshBlob(seq=1, unix_s=1.0, ply=b"ply\n" * 10))))
    assert blob["body"]["ply"] == {"bytes": 40}
    # Not an edgerecon message: UTF-8 text as it is (the admin space's JSON), else a note.
    assert decode_to_json("@/x/router", b'{"zid": "x"}') == '{"zid": "x"}'
    assert json.loads(decode_to_json("k", b"\x83\xff"))["bytes"] == 2
    # Valid UTF-8 that is not printable: an edge's 32 KB link probe of zeros (it printed a line of
    # 32768 NULs) and terminal control sequences are a note too; tabs and line ends pass.
    assert json.loads(decode_to_json("edgerecon/v1/local/edge/e0/peer-probe", bytes(32768)))["bytes"] == 32768
    assert json.loads(decode_to_json("k", b"\x01hello\x1b[2J"))["bytes"] == 10
    assert decode_to_json("k", b"a\tb\r\n") == "a\tb\r\n"


@pytest.fixture(scope="module")
def router_and_scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    if ZENOH is None:
        if os.environ.get("CI") == "true":
            pytest.fail("the zenoh command (zenoh-cli, in the test extra) is not installed")
        pytest.skip("the zenoh command (pip install zenoh-cli) is not installed")
    port = free_port()
    logs = tmp_path_factory.mktemp("zenoh-cli")
    env = {k: v for k, v in os.environ.items() if not k.startswith("EDGERECON_")}
    procs = []
    try:
        for role, args in (
            ("router", ["--listen", f"tcp/127.0.0.1:{port}"]),
            ("scheduler", ["--connect", f"tcp/127.0.0.1:{port}"]),
        ):
            log = open(logs / f"{role}.log", "w")  # noqa: SIM115 (closed with the process)
            procs.append(
                (
                    subprocess.Popen(
                        [*EDGERECON, "serve", role, *args], stdout=log, stderr=log, env=env, cwd=logs
                    ),
                    log,
                )
            )
            if role == "router":
                _wait_port(port, 60)
        yield port
    finally:
        for p, _log in procs:
            p.terminate()
        for p, log in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            log.close()


def _zenoh(port: int, *args: str, timeout_s: float = 30) -> subprocess.CompletedProcess:
    assert ZENOH is not None
    return subprocess.run(
        [ZENOH, "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def _until(port: int, args: list[str], ok, wait_s: float = 40) -> subprocess.CompletedProcess:
    """Run the command until ``ok(result)`` (the scheduler may still be joining)."""
    deadline = time.time() + wait_s
    while True:
        res = _zenoh(port, *args)
        if ok(res) or time.time() > deadline:
            return res
        time.sleep(0.5)


def test_statuses_liveliness_and_admin_space_as_the_readme_shows(router_and_scheduler: int) -> None:
    port = router_and_scheduler
    res = _until(
        port,
        ["get", "-s", "edgerecon/**/status/**", "--decoder", "edgerecon", "--line", "{key} {value}"],
        lambda r: r.stdout.count("\n") >= 2,
    )
    lines = [ln.split(" ", 1) for ln in res.stdout.splitlines()]
    statuses = {m["body"]["node_id"]: m for m in (json.loads(v) for _k, v in lines)}
    assert {k for k, _v in lines} == {f"edgerecon/v1/local/status/{n}" for n in statuses}
    assert set(statuses) == {"router", "scheduler"}, res.stdout + res.stderr
    assert all(m["schema"] == "edgerecon.NodeStatus" for m in statuses.values())
    assert statuses["scheduler"]["body"]["state"] == "running"
    assert "failed" not in res.stderr.lower(), res.stderr

    live = _zenoh(port, "liveliness", "get", "-k", "edgerecon/**")
    keys = {json.loads(line)["key"] for line in live.stdout.splitlines()}
    assert keys == {"edgerecon/v1/local/alive/router", "edgerecon/v1/local/alive/scheduler"}, live

    admin = _zenoh(port, "get", "-s", "@/**", "--line", "{key}")
    zid = statuses["router"]["body"]["stats"]["zid"]
    assert f"@/{zid}/router" in admin.stdout.split(), admin.stdout[-2000:] + admin.stderr[-2000:]


def test_subscribe_shows_telemetry_decoded(router_and_scheduler: int) -> None:
    import zenoh

    from services.config import ZenohSection
    from services.runtime import zenoh_config

    port = router_and_scheduler
    keys = Keys("local")
    session = zenoh.open(zenoh_config(ZenohSection(mode="client", connect=[f"tcp/127.0.0.1:{port}"])))
    stop = threading.Event()

    def publish() -> None:
        n = 0
        while not stop.is_set():
            session.put(keys.telemetry("edge9"), encode(_telemetry(n)))
            n += 1
            stop.wait(0.2)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        sub = subprocess.Popen(
            [
                ZENOH,
                "--mode",
                "client",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "subscribe",
                "-k",
                "edgerecon/**/telemetry/**",
                "--decoder",
                "edgerecon",
                "--line",
                "{key} {value}",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(8)
        sub.terminate()
        out, err = sub.communicate(timeout=20)
    finally:
        stop.set()
        t.join()
        session.close()
    lines = [line.split(" ", 1) for line in out.splitlines() if line.strip()]
    assert {k for k, _v in lines} == {"edgerecon/v1/local/telemetry/edge9"}, out + err
    got = [json.loads(v) for _k, v in lines]
    assert len(got) >= 5, out + err
    assert {m["body"]["node_id"] for m in got} == {"edge9"}
    depths = [m["body"]["queue_depth"] for m in got]
    assert depths == sorted(depths)
