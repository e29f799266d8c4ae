"""Emulated uplinks for the compose bench: the kernel's token bucket (``tc`` tbf) on a container.

The process bench (``edgerecon run``, ``bench placement``) shapes inside the edge's own
transport (``edge.link_rate_limit_bps``). Containers get the kernel's shaper instead, on their
own interface: a ``tbf`` root qdisc on the container's ``eth0`` limits what the node sends (its
uplink to its router). It is set from the host, inside the container's network namespace
(``nsenter -t PID -n tc ...``), so the image needs neither ``tc`` nor ``NET_ADMIN``; the host
needs root, ``nsenter`` (util-linux) and ``tc`` (iproute2). ``edgerecon shape`` is the command;
the compose tests call the same functions through the Docker SDK.

Only what the container sends is shaped (egress); what it receives is not. A change applies at
once, mid-run (``tc qdisc replace``), which is how a link drop is emulated.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from typing import Any

__all__ = [
    "DEFAULT_LATENCY_MS",
    "LinkShapeError",
    "clear_uplink",
    "conditions",
    "container_pid",
    "find_container",
    "parse_root_qdisc",
    "shape_uplink",
    "tbf_args",
]

#: The longest a packet may wait in the bucket before the kernel drops it (TCP then backs off).
DEFAULT_LATENCY_MS = 400.0
TC_TIMEOUT_S = 20.0


class LinkShapeError(RuntimeError):
    """A container that cannot be shaped: not running, no tools, no privileges, bad numbers."""


def tbf_args(
    dev: str, rate_bps: float, *, burst_bytes: int | None = None, latency_ms: float = DEFAULT_LATENCY_MS
) -> list[str]:
    """``tc`` arguments that make ``dev``'s root qdisc a token bucket of ``rate_bps`` bits/s.

    The default burst is 10 ms at the rate, at least 16 KiB (a bucket smaller than a few
    packets at the kernel's timer resolution cannot reach its rate). The kernel drops a packet
    larger than the bucket (segmented ones excepted), so the burst must exceed the interface's
    MTU (1500 bytes on a container's eth0).
    """
    if not rate_bps > 0 or rate_bps > 100e9:
        raise LinkShapeError(f"rate must be in (0, 100e9] bit/s, got {rate_bps!r}")
    if not latency_ms > 0:
        raise LinkShapeError(f"latency must be > 0 ms, got {latency_ms!r}")
    burst = int(burst_bytes) if burst_bytes is not None else max(16 * 1024, int(rate_bps / 8 * 0.01))
    if burst < 1500:
        raise LinkShapeError(f"burst must hold a packet (>= 1500 bytes), got {burst}")
    return [
        "tc", "qdisc", "replace", "dev", dev, "root", "tbf",
        "rate", f"{round(rate_bps)}bit", "burst", str(burst), "latency", f"{latency_ms:g}ms",
    ]  # fmt: skip


def parse_root_qdisc(tc_json: str) -> dict[str, Any] | None:
    """The root token bucket from ``tc -j -s qdisc show dev DEV``, or None when there is none.

    Returns ``rate_bps`` (bits/s), ``burst_bytes``, ``latency_ms`` and the counters the kernel
    keeps: ``bytes_sent``, ``packets_sent``, ``drops``, ``overlimits``.
    """
    try:
        qdiscs = json.loads(tc_json or "[]")
    except json.JSONDecodeError as e:
        raise LinkShapeError(f"unreadable tc output: {e}") from None
    for q in qdiscs:
        if q.get("root") and q.get("kind") == "tbf":
            opt = q.get("options") or {}
            return {
                "kind": "tbf",
                "rate_bps": float(opt.get("rate", 0)) * 8,  # tc's JSON gives bytes per second
                "burst_bytes": int(opt.get("burst", 0)),
                "latency_ms": float(opt.get("lat", 0)) / 1e3,  # microseconds
                "bytes_sent": int(q.get("bytes", 0)),
                "packets_sent": int(q.get("packets", 0)),
                "drops": int(q.get("drops", 0)),
                "overlimits": int(q.get("overlimits", 0)),
            }
    return None


def container_pid(container: Any) -> int:
    """The host PID of a running container's first process (its network namespace's owner)."""
    container.reload()
    pid = int(((container.attrs or {}).get("State") or {}).get("Pid") or 0)
    if container.status != "running" or pid <= 0:
        raise LinkShapeError(f"container {container.name} is not running ({container.status})")
    return pid


def _in_netns(pid: int, argv: list[str]) -> subprocess.CompletedProcess[str]:
    for tool in ("nsenter", "tc"):
        if shutil.which(tool) is None:
            pkg = "util-linux" if tool == "nsenter" else "iproute2"
            raise LinkShapeError(f"{tool} not found on this host (Debian package {pkg})")
    try:
        return subprocess.run(
            ["nsenter", "-t", str(pid), "-n", *argv],
            capture_output=True,
            text=True,
            timeout=TC_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise LinkShapeError(f"{' '.join(argv)} took longer than {TC_TIMEOUT_S:.0f} s") from None


def _show(pid: int, dev: str) -> dict[str, Any] | None:
    res = _in_netns(pid, ["tc", "-j", "-s", "qdisc", "show", "dev", dev])
    if res.returncode != 0:
        raise LinkShapeError(f"tc qdisc show dev {dev}: {(res.stderr or res.stdout).strip()}")
    return parse_root_qdisc(res.stdout)


def shape_uplink(
    container: Any,
    rate_bps: float,
    *,
    dev: str = "eth0",
    burst_bytes: int | None = None,
    latency_ms: float = DEFAULT_LATENCY_MS,
) -> dict[str, Any]:
    """Limit what ``container`` sends on ``dev`` to ``rate_bps``; returns the qdisc now in place."""
    args = tbf_args(dev, rate_bps, burst_bytes=burst_bytes, latency_ms=latency_ms)
    res = _in_netns(container_pid(container), args)
    if res.returncode != 0:
        why = (res.stderr or res.stdout).strip()
        hint = " (setting a qdisc needs root on the Docker host)" if "ermission" in why else ""
        raise LinkShapeError(f"{' '.join(args)} in {container.name}: {why}{hint}")
    shown = _show(container_pid(container), dev)
    if shown is None:
        raise LinkShapeError(f"{container.name}: the token bucket on {dev} did not take")
    return shown


def clear_uplink(container: Any, *, dev: str = "eth0") -> bool:
    """Remove the token bucket from ``dev``; False when there was none."""
    pid = container_pid(container)
    if _show(pid, dev) is None:
        return False
    res = _in_netns(pid, ["tc", "qdisc", "del", "dev", dev, "root"])
    if res.returncode != 0:
        raise LinkShapeError(
            f"tc qdisc del dev {dev} root in {container.name}: {(res.stderr or res.stdout).strip()}"
        )
    return True


def conditions(container: Any, *, dev: str = "eth0") -> dict[str, Any]:
    """What is emulated for ``container``: its uplink's token bucket and its CPU limit (cgroup)."""
    container.reload()
    host = (container.attrs or {}).get("HostConfig") or {}
    nano = host.get("NanoCpus") or 0
    quota, period = host.get("CpuQuota") or 0, host.get("CpuPeriod") or 0
    cpus = nano / 1e9 if nano else (quota / period if quota > 0 and period > 0 else None)
    uplink = _show(container_pid(container), dev) if container.status == "running" else None
    return {"container": container.name, "cpus": cpus, "uplink": uplink}


def find_container(client: Any, service: str, project: str | None = None) -> Any:
    """The one container of compose ``service`` (in ``project`` when given), else by name."""
    labels = [f"com.docker.compose.service={service}"]
    if project:
        labels.append(f"com.docker.compose.project={project}")
    found = client.containers.list(filters={"label": labels})
    if len(found) == 1:
        return found[0]
    if not found and not project:
        by_name = [c for c in client.containers.list() if c.name == service]
        if len(by_name) == 1:
            return by_name[0]
    if not found:
        raise LinkShapeError(
            f"no running container of service {service!r}" + (f" in {project!r}" if project else "")
        )
    names = ", ".join(sorted(c.name for c in found))
    raise LinkShapeError(f"{len(found)} running containers of service {service!r} ({names}): name --project")
