"""The kernel's own measurements of a process's TCP connections: delivery rate and round trip.

An edge's puts return once Zenoh has queued the bytes (``CongestionControl.BLOCK`` blocks only
when its queues are full), and the socket's send buffer (megabytes, autotuned) hides a slow
link behind it: timed puts see the buffer, not the link (2 Mbit/s of ``tc tbf`` measured as
about 1 Gbit/s). The kernel measures what was delivered from the acknowledgements it gets:
``TCP_INFO`` gives each connection's smoothed and minimum round-trip time and its latest
delivery-rate sample, flagged when the sender had nothing more to send (app-limited: a sample
of the offered load, not of the link). This module reads those for the process's own
connections to a given remote port (the node's Zenoh router): it finds the socket in
``/proc/self/fd`` by the inode ``/proc/self/net/tcp`` lists for the connection, and reads the
option on a duplicate of that descriptor (Zenoh keeps the socket; the duplicate is closed).

:class:`DeliveryRate` keeps the busy samples of the last few seconds and estimates the link
as their maximum (the bottleneck rate: a busy sample can be lower, never higher, than what the
link delivers). Linux only; elsewhere :func:`connections` finds nothing.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from scheduler.policy import rate_window

__all__ = [
    "DeliveryRate",
    "TcpInfo",
    "connections",
    "endpoint_ports",
    "is_loopback_endpoint",
    "parse_proc_net_tcp",
    "parse_tcp_info",
    "read_tcp_info",
]

TCP_ESTABLISHED = 0x01
#: struct tcp_info up to tcpi_delivery_rate (Linux 4.9+): the fields read here.
_RTT_OFFSET = 68  # __u32 tcpi_rtt, µs (smoothed)
_MIN_RTT_OFFSET = 148  # __u32 tcpi_min_rtt, µs
_BYTES_ACKED_OFFSET = 120  # __u64 tcpi_bytes_acked
_NOTSENT_OFFSET = 144  # __u32 tcpi_notsent_bytes
_DELIVERY_RATE_OFFSET = 160  # __u64 tcpi_delivery_rate, bytes/s
_MIN_LEN = 168


@dataclass(frozen=True)
class TcpInfo:
    """One reading of a connection's ``TCP_INFO``."""

    rtt_ms: float  # smoothed round-trip time
    min_rtt_ms: float  # the smallest seen on the connection
    delivery_rate_bps: float  # the latest sample, bits/s
    app_limited: bool  # that sample was taken while the sender had nothing queued
    bytes_acked: int
    notsent_bytes: int  # queued in the socket, not yet sent


def endpoint_ports(endpoints: list[str]) -> set[int]:
    """The ports of Zenoh TCP (or TLS, which runs on TCP) endpoints: ``tcp/host:7447``,
    ``tls/[::1]:7447#iface=eth0``; other transports are left out."""
    ports: set[int] = set()
    for ep in endpoints:
        proto, _, rest = ep.partition("/")
        if proto not in ("tcp", "tls") or ":" not in rest:
            continue
        port = rest.split("#", 1)[0].split("?", 1)[0].rsplit(":", 1)[1]
        if port.isdigit() and 0 < int(port) < 65536:
            ports.add(int(port))
    return ports


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint names this host (``tcp/127.0.0.1:7447``, ``tcp/localhost:..``,
    ``tcp/[::1]:..``): no network link to measure, and Zenoh's shared-memory transport carries
    large payloads past the socket between processes on one host."""
    rest = endpoint.partition("/")[2].split("#", 1)[0].split("?", 1)[0]
    host = rest.rsplit(":", 1)[0].strip("[]").lower()
    return host == "localhost" or host == "::1" or host.startswith("127.")


def parse_tcp_info(raw: bytes) -> TcpInfo:
    """Decode the fields of ``struct tcp_info`` that :class:`TcpInfo` holds."""
    if len(raw) < _MIN_LEN:
        raise ValueError(f"tcp_info of {len(raw)} bytes: this kernel predates delivery-rate samples")
    (rtt_us,) = struct.unpack_from("=I", raw, _RTT_OFFSET)
    (min_rtt_us,) = struct.unpack_from("=I", raw, _MIN_RTT_OFFSET)
    (acked,) = struct.unpack_from("=Q", raw, _BYTES_ACKED_OFFSET)
    (notsent,) = struct.unpack_from("=I", raw, _NOTSENT_OFFSET)
    (rate,) = struct.unpack_from("=Q", raw, _DELIVERY_RATE_OFFSET)
    return TcpInfo(
        rtt_ms=rtt_us / 1e3,
        min_rtt_ms=min_rtt_us / 1e3,
        delivery_rate_bps=8.0 * rate,
        app_limited=bool(raw[7] & 0x01),  # tcpi_delivery_rate_app_limited:1, after the wscales
        bytes_acked=acked,
        notsent_bytes=notsent,
    )


def read_tcp_info(fd: int) -> TcpInfo:
    """``TCP_INFO`` of the connected TCP socket ``fd`` (read on a duplicate, then closed)."""
    s = socket.socket(fileno=os.dup(fd))
    try:
        return parse_tcp_info(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 256))
    finally:
        s.close()


def parse_proc_net_tcp(text: str, remote_ports: set[int]) -> set[int]:
    """Inodes of the established connections in a ``/proc/net/tcp{,6}`` table to those ports."""
    inodes: set[int] = set()
    for line in text.splitlines()[1:]:
        f = line.split()
        if len(f) < 10:
            continue
        try:
            port = int(f[2].rsplit(":", 1)[1], 16)
            state = int(f[3], 16)
            inode = int(f[9])
        except (IndexError, ValueError):
            continue
        if state == TCP_ESTABLISHED and port in remote_ports and inode:
            inodes.add(inode)
    return inodes


def connections(remote_ports: set[int], proc: Path = Path("/proc/self")) -> list[int]:
    """This process's descriptors of established TCP connections to any of ``remote_ports``."""
    inodes: set[int] = set()
    for table in ("tcp", "tcp6"):
        try:
            inodes |= parse_proc_net_tcp((proc / "net" / table).read_text(), remote_ports)
        except OSError:
            continue
    if not inodes:
        return []
    fds = []
    try:
        entries = list((proc / "fd").iterdir())
    except OSError:
        return []
    for entry in entries:
        try:
            target = os.readlink(entry)
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:[") and int(target[8:-1]) in inodes:
            fds.append(int(entry.name))
    return sorted(fds)


class DeliveryRate:
    """The link's rate from the kernel's busy delivery-rate samples over a sliding window.

    ``sample()`` reads every connection to the ports (call it often while sending: a few times a
    second); ``rate_bps()`` is the largest busy sample of the last ``window_s`` seconds, or None
    while there is none (the link idle, or only app-limited samples: it is faster than what was
    offered, by how much the kernel cannot tell). ``rtt_ms()`` is the latest smoothed round trip.
    """

    def __init__(self, remote_ports: set[int], window_s: float = 3.0):
        self.remote_ports = set(remote_ports)
        self.window_s = window_s
        self._busy: deque[tuple[float, float]] = deque()
        self._acked: dict[int, int] = {}
        self._rtt_ms: float | None = None
        self._min_rtt_ms: float | None = None
        self._fds: list[int] = []
        self._looked = 0.0

    def _lookup(self, now: float) -> None:
        if now - self._looked >= 1.0 or not self._fds:
            self._fds = connections(self.remote_ports)
            self._looked = now

    def sample(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._lookup(now)
        for fd in list(self._fds):
            try:
                info = read_tcp_info(fd)
            except (OSError, ValueError):
                self._fds.remove(fd)  # closed or reused: looked up again next time
                continue
            if info.rtt_ms > 0:
                self._rtt_ms = info.rtt_ms
                self._min_rtt_ms = info.min_rtt_ms
            # A new sample only where something was acknowledged since the last reading (else
            # it is the same sample, read again, of a link that has gone idle).
            fresh = info.bytes_acked > self._acked.get(fd, info.bytes_acked)
            self._acked[fd] = info.bytes_acked
            if fresh and not info.app_limited and info.delivery_rate_bps > 0:
                self._busy.append((now, info.delivery_rate_bps))
        while self._busy and now - self._busy[0][0] > self.window_s:
            self._busy.popleft()

    def rate_bps(self, told_bps: float | None = None, step_ratio: float = 3.0, run: int = 2) -> float | None:
        """The largest busy sample of the window; where the last ``run`` samples all step from
        ``told_bps`` (the rate last reported) the same way, the largest of those only: a link
        that dropped is reported at its second slow sample, not when the fast ones age out."""
        rates = rate_window([r for _, r in self._busy], told_bps, step_ratio, run=run)
        return max(rates, default=None)

    def rtt_ms(self) -> float | None:
        return self._rtt_ms

    def min_rtt_ms(self) -> float | None:
        return self._min_rtt_ms

    def found(self) -> bool:
        return bool(self._fds)
