"""The kernel's TCP measurements (services/tcpinfo.py): endpoints, /proc tables, struct tcp_info,
and a real loopback connection found by its remote port and read."""

from __future__ import annotations

import socket
import struct
import sys
import threading

import pytest

from services.tcpinfo import (
    DeliveryRate,
    connections,
    endpoint_ports,
    is_loopback_endpoint,
    parse_proc_net_tcp,
    parse_tcp_info,
    read_tcp_info,
)

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="TCP_INFO and /proc are Linux's")


def test_endpoint_ports_are_those_of_tcp_and_tls_endpoints() -> None:
    eps = ["tcp/router-edge:7447", "tls/[::1]:7448#iface=eth0", "udp/h:9000", "tcp/h", "tcp/h:x", "tcp/h:0"]
    assert endpoint_ports(eps) == {7447, 7448}
    assert endpoint_ports([]) == set()


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/localhost:7447", True),
        ("tls/[::1]:7447#iface=lo", True),
        ("tcp/router-edge:7447", False),
        ("tcp/172.18.0.2:7447", False),
        ("tcp/[fe80::1]:7447", False),
    ],
)
def test_loopback_endpoints_are_told_apart(endpoint: str, loopback: bool) -> None:
    assert is_loopback_endpoint(endpoint) is loopback


# Two rows of /proc/net/tcp: a connection to port 7447 (0x1D17), established (01), inode 4242,
# and a listening socket on it (0A), inode 99.
PROC_NET_TCP = """\
  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100007F:A1B2 0100007F:1D17 01 00000000:00000000 00:00000000 00000000     0        0 4242 1 0
   1: 0100007F:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 99 1 0
   2: garbage
"""


def test_proc_net_tcp_rows_are_matched_by_remote_port_and_state() -> None:
    assert parse_proc_net_tcp(PROC_NET_TCP, {7447}) == {4242}
    assert parse_proc_net_tcp(PROC_NET_TCP, {7448}) == set()


def _tcp_info_bytes(
    *, rtt_us: int, min_rtt_us: int, acked: int, notsent: int, rate_Bps: int, app: bool
) -> bytes:
    raw = bytearray(232)
    raw[7] = 0x01 if app else 0x00
    struct.pack_into("=I", raw, 68, rtt_us)
    struct.pack_into("=Q", raw, 120, acked)
    struct.pack_into("=I", raw, 144, notsent)
    struct.pack_into("=I", raw, 148, min_rtt_us)
    struct.pack_into("=Q", raw, 160, rate_Bps)
    return bytes(raw)


def test_tcp_info_fields_are_read_in_milliseconds_and_bits() -> None:
    info = parse_tcp_info(
        _tcp_info_bytes(rtt_us=1500, min_rtt_us=40, acked=10, notsent=3, rate_Bps=250_000, app=True)
    )
    assert (info.rtt_ms, info.min_rtt_ms, info.bytes_acked, info.notsent_bytes) == (1.5, 0.04, 10, 3)
    assert info.delivery_rate_bps == 2e6 and info.app_limited
    with pytest.raises(ValueError, match="predates"):
        parse_tcp_info(bytes(100))


class _Readings:
    """DeliveryRate with canned TCP_INFO readings instead of a socket."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.next: list[tuple[int, float, bool]] = []  # (bytes_acked, rate bit/s, app-limited)
        monkeypatch.setattr("services.tcpinfo.connections", lambda ports: [7])
        monkeypatch.setattr("services.tcpinfo.read_tcp_info", self._read)

    def _read(self, fd: int) -> object:
        acked, rate, app = self.next.pop(0)
        raw = _tcp_info_bytes(
            rtt_us=2000, min_rtt_us=100, acked=acked, notsent=0, rate_Bps=int(rate / 8), app=app
        )
        return parse_tcp_info(raw)


def test_delivery_rate_is_the_largest_fresh_busy_sample_of_its_window(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """App-limited samples (the offered load, not the link) and re-read ones (nothing acked since:
    a link gone idle) do not count; busy ones count for the window, then age out."""
    r = _Readings(monkeypatch)
    mon = DeliveryRate({7447}, window_s=3.0)
    r.next = [(1000, 50e6, True)]
    mon.sample(0.0)
    assert mon.rate_bps() is None and mon.rtt_ms() == 2.0 and mon.min_rtt_ms() == 0.1
    r.next = [(2000, 2e6, False), (3000, 1.5e6, False), (3000, 9e6, False)]
    for t in (1.0, 2.0, 2.5):  # the third: nothing newly acknowledged
        mon.sample(t)
    assert mon.rate_bps() == 2e6
    r.next = [(4000, 1e6, False)]
    mon.sample(4.5)  # the 2 Mbit/s sample (t=1) is older than 3 s now
    assert mon.rate_bps() == 1.5e6
    r.next = [(4000, 1e6, False)]
    mon.sample(8.0)  # idle: every sample aged out
    assert mon.rate_bps() is None


def test_delivery_rate_follows_a_drop_at_its_second_slow_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    """The window's largest sample would report a dropped link's old rate until it aged out:
    told the rate last reported, two slow samples in a row are the rate; one is not."""
    r = _Readings(monkeypatch)
    mon = DeliveryRate({7447}, window_s=3.0)
    r.next = [(1000 * (i + 1), 100e6, False) for i in range(4)] + [(5000, 2e6, False)]
    for t in (0.0, 0.25, 0.5, 0.75, 1.0):
        mon.sample(t)
    assert mon.rate_bps() == 100e6 and mon.rate_bps(100e6) == 100e6  # one slow sample
    r.next = [(6000, 2.2e6, False)]
    mon.sample(1.25)
    assert mon.rate_bps() == 100e6  # without the reported rate: the window's largest
    assert mon.rate_bps(100e6) == 2.2e6
    assert mon.rate_bps(2e6) == 100e6  # told the slow rate: the fast samples are no step down


@linux
def test_a_loopback_connection_is_found_by_its_remote_port_and_read() -> None:
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    got = []

    def drain() -> None:
        c, _ = srv.accept()
        with c:
            while b := c.recv(1 << 16):
                got.append(len(b))

    t = threading.Thread(target=drain)
    t.start()
    cli = socket.create_connection(("127.0.0.1", port))
    try:
        cli.sendall(bytes(1_000_000))
        assert connections({port}) == [cli.fileno()]  # not the listener, not the accepted end
        info = read_tcp_info(cli.fileno())
        assert info.rtt_ms > 0 and info.bytes_acked + info.notsent_bytes <= 1_000_001
        assert cli.fileno() >= 0  # the duplicate was closed, not the socket
        cli.sendall(b"x")
    finally:
        cli.close()
        t.join(10)
        srv.close()
    assert sum(got) == 1_000_001
    assert connections({port}) == []
