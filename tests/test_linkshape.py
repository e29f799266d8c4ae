"""The compose bench's emulated uplink (services/linkshape.py): tc arguments, tc's JSON, and a
token bucket set through a process's network namespace that really holds a transfer to its rate."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from services.linkshape import (
    LinkShapeError,
    clear_uplink,
    conditions,
    parse_root_qdisc,
    shape_uplink,
    tbf_args,
)

# `tc -j -s qdisc show dev lo` (iproute2 6.1) after `tc qdisc replace dev lo root tbf rate
# 2000000bit burst 16384 latency 400ms`: the rate in bytes per second, the latency in µs.
TC_TBF_JSON = (
    '[{"kind":"tbf","handle":"8001:","root":true,"refcnt":2,"options":{"rate":250000,'
    '"burst":16384,"lat":400000},"bytes":1234,"packets":5,"drops":1,"overlimits":7,'
    '"requeues":0,"backlog":0,"qlen":0}]'
)
TC_DEFAULT_JSON = '[{"kind":"noqueue","handle":"0:","root":true,"refcnt":2,"options":{}}]'


def test_tbf_arguments_carry_the_rate_burst_and_latency() -> None:
    args = tbf_args("eth0", 2e6)
    assert args[:7] == ["tc", "qdisc", "replace", "dev", "eth0", "root", "tbf"]
    opts = dict(zip(args[7::2], args[8::2], strict=True))
    # 10 ms at 2 Mbit/s is 2500 bytes: the floor of 16 KiB holds.
    assert opts == {"rate": "2000000bit", "burst": "16384", "latency": "400ms"}
    fast = dict(zip(*(iter(tbf_args("eth0", 1e9, latency_ms=50)[7:]),) * 2, strict=True))
    assert fast["burst"] == "1250000" and fast["latency"] == "50ms"  # 10 ms at 1 Gbit/s


@pytest.mark.parametrize(
    "kw",
    [{"rate_bps": 0}, {"rate_bps": -1e6}, {"rate_bps": float("nan")}, {"rate_bps": 1e6, "latency_ms": 0},
     {"rate_bps": 1e6, "burst_bytes": 100}],
)  # fmt: skip
def test_bad_shaping_numbers_are_refused(kw: dict[str, Any]) -> None:
    rate = kw.pop("rate_bps")
    with pytest.raises(LinkShapeError):
        tbf_args("eth0", rate, **kw)


def test_tc_json_is_read_in_bits_and_milliseconds() -> None:
    q = parse_root_qdisc(TC_TBF_JSON)
    assert q == {
        "kind": "tbf",
        "rate_bps": 2e6,
        "burst_bytes": 16384,
        "latency_ms": 400.0,
        "bytes_sent": 1234,
        "packets_sent": 5,
        "drops": 1,
        "overlimits": 7,
    }
    assert parse_root_qdisc(TC_DEFAULT_JSON) is None and parse_root_qdisc("") is None
    with pytest.raises(LinkShapeError, match="unreadable"):
        parse_root_qdisc("qdisc tbf 8001: root")


@dataclass
class FakeContainer:
    """What the functions use of a docker-py Container, for a plain process in a namespace."""

    name: str
    pid: int
    status: str = "running"
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.attrs = {"State": {"Pid": self.pid}, "HostConfig": {"NanoCpus": 750_000_000}}

    def reload(self) -> None:
        pass


def test_a_stopped_container_is_refused() -> None:
    with pytest.raises(LinkShapeError, match="not running"):
        shape_uplink(FakeContainer("edge9", 0, status="exited"), 1e6)


@pytest.fixture
def netns() -> Iterator[tuple[str, FakeContainer]]:
    """A fresh network namespace with its loopback up and a process holding it (root only)."""
    tools = [t for t in ("ip", "tc", "nsenter") if shutil.which(t) is None]
    if os.geteuid() != 0 or tools:
        why = "needs root" if os.geteuid() != 0 else f"needs {', '.join(tools)}"
        if os.environ.get("CI") == "true":
            pytest.fail(f"the namespace test {why} (CI runs as root with iproute2)")
        pytest.skip(f"the namespace test {why}")
    name = f"edgerecon-shape-{uuid.uuid4().hex[:8]}"
    subprocess.run(["ip", "netns", "add", name], check=True)
    holder = None
    try:
        # A bucket drops a packet larger than itself: loopback's 64 KiB MTU down to Ethernet's.
        subprocess.run(
            ["ip", "netns", "exec", name, "ip", "link", "set", "lo", "mtu", "1500", "up"], check=True
        )
        holder = subprocess.Popen(["ip", "netns", "exec", name, "sleep", "120"])
        time.sleep(0.2)
        yield name, FakeContainer("edge-test", holder.pid)
    finally:
        if holder is not None:
            holder.kill()
            holder.wait(10)
        subprocess.run(["ip", "netns", "del", name], check=False)


SEND = """
import socket, sys, threading, time
n = int(sys.argv[1])
srv = socket.socket(); srv.bind(("127.0.0.1", 0)); srv.listen(1)
got = []
def drain():
    c, _ = srv.accept(); k = 0
    while k < n:
        b = c.recv(1 << 16)
        if not b: break
        k += len(b)
    got.append(time.perf_counter())
t = threading.Thread(target=drain); t.start()
s = socket.create_connection(srv.getsockname()); t0 = time.perf_counter()
s.sendall(bytes(n)); t.join(30)
print(8 * n / (got[0] - t0))
"""


def _rate_in(ns: str, nbytes: int) -> float:
    res = subprocess.run(
        ["ip", "netns", "exec", ns, sys.executable, "-c", SEND, str(nbytes)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return float(res.stdout.strip())


def test_the_token_bucket_holds_a_transfer_to_its_rate(netns: tuple[str, FakeContainer]) -> None:
    """Set through the holder's namespace as on a container: a 1 MB transfer on the shaped
    interface arrives at the bucket's rate (within 25 %), and at full speed once cleared."""
    ns, c = netns
    assert conditions(c, dev="lo") == {"container": "edge-test", "cpus": 0.75, "uplink": None}
    shown = shape_uplink(c, 8e6, dev="lo")
    assert shown["rate_bps"] == 8e6 and shown["latency_ms"] == 400.0
    rate = _rate_in(ns, 1_000_000)
    assert 0.75 * 8e6 < rate < 1.25 * 8e6, rate
    q = conditions(c, dev="lo")["uplink"]
    assert q is not None and q["bytes_sent"] >= 1_000_000
    shape_uplink(c, 16e6, dev="lo")  # mid-run change: replaced, not stacked
    assert conditions(c, dev="lo")["uplink"]["rate_bps"] == 16e6
    assert clear_uplink(c, dev="lo") and not clear_uplink(c, dev="lo")
    assert conditions(c, dev="lo")["uplink"] is None
    assert _rate_in(ns, 1_000_000) > 5 * 16e6


ZENOH_PAIR = """
import json, os, sys, threading, time
import zenoh
from services.tcpinfo import DeliveryRate

def conf(mode, key, port):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5(key, json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    # Processes on one host would pass large payloads through shared memory, not the interface.
    c.insert_json5("transport/shared_memory/enabled", "false")
    return c

port = int(sys.argv[1])
router = zenoh.open(conf("router", "listen/endpoints", port))
got = []
sub = router.declare_subscriber("t/**", lambda s: got.append(len(s.payload.to_bytes())))
client = zenoh.open(conf("client", "connect/endpoints", port))
mon, put_bps, kernel = DeliveryRate({port}), [], []
stop = threading.Event()

def watch():
    while not stop.wait(0.2):
        mon.sample()
        if mon.rate_bps() is not None:
            kernel.append(mon.rate_bps())

threading.Thread(target=watch, daemon=True).start()
for i in range(30):  # 60 kB at 10 Hz: 4.8 Mbit/s offered
    t0 = time.perf_counter()
    client.put("t/frame", os.urandom(60_000), congestion_control=zenoh.CongestionControl.BLOCK)
    dt = time.perf_counter() - t0
    put_bps.append(8 * 60_000 / dt)
    time.sleep(max(0.0, 0.1 - dt))
deadline = time.time() + 20
while len(got) < 30 and time.time() < deadline:
    time.sleep(0.1)
stop.set()
client.close(); router.close()
put_bps.sort()
print(json.dumps({"put_bps": put_bps[len(put_bps) // 2], "kernel_bps": kernel[-1] if kernel else None,
                  "rtt_ms": mon.rtt_ms(), "received": len(got)}))
"""


def test_the_kernels_delivery_rate_measures_a_shaped_zenoh_uplink_that_timed_puts_miss(
    netns: tuple[str, FakeContainer],
) -> None:
    """A Zenoh client streaming 60 kB puts at 10 Hz through a 4 Mbit/s token bucket: the puts
    return as soon as Zenoh has queued them (timed, they say hundreds of Mbit/s), the kernel's
    busy delivery-rate samples of the connection (what an edge without an emulated uplink
    reports) say the bucket's rate, and the round trip includes the bucket's queue."""
    import json

    ns, c = netns
    shape_uplink(c, 4e6, dev="lo")
    res = subprocess.run(
        ["ip", "netns", "exec", ns, sys.executable, "-c", ZENOH_PAIR, "17447"],
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert res.returncode == 0, res.stdout + res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    print(f"4 Mbit/s bucket: timed puts {out['put_bps'] / 1e6:.0f} Mbit/s, kernel {out}")
    assert out["received"] == 30
    assert out["put_bps"] > 5 * 4e6, out  # what timing the puts measures: the queues
    assert out["kernel_bps"] is not None and 0.6 * 4e6 < out["kernel_bps"] < 1.4 * 4e6, out
    assert out["rtt_ms"] > 20, out  # queued behind the bucket (the base round trip is ~0.05 ms)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["edge0", "--rate-bps", "-2e6"], "rate must be in"),
        (["edge0", "--rate-bps", "2e6", "--latency-ms", "0"], "latency must be > 0 ms"),
        (["edge0", "--rate-bps", "2e6", "--clear"], "not both"),
        (["edge0"], "no Docker engine answers here"),
    ],
)
def test_shape_command_refuses_bad_input_in_one_line(
    args: list[str], message: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from services.cli import app

    monkeypatch.setenv("DOCKER_HOST", f"unix://{tmp_path}/no-engine.sock")
    res = CliRunner().invoke(app, ["shape", *args])
    assert res.exit_code == 2, res.output
    lines = [line for line in res.output.strip().splitlines() if line]
    assert len(lines) == 1 and message in lines[0], res.output
