"""Cost of end-to-end sealing (proto.sealing, ChaCha20-Poly1305): time per MB and energy.

Sealing is optional because it costs CPU time on the edge (seal) and the cloud (open) for every
byte of fragments and offloaded frames. This bench measures that time on real-size payloads,
made by the project's own code rather than random bytes of a guessed size:

- ``fragment``: the first encoded ``Fragment`` of a short synthetic run (160x120, the room
  preset, the edge pipeline's defaults except ``fragment_frames``), sealed under its fragment key;
- ``frame_packet_640x480``: one 640x480 synthetic RGB-D frame as the edge offloads it (JPEG colour
  + 16-bit PNG depth in an encoded ``FramePacket``), sealed under its frames key.

For each payload it times ``seal`` and ``open_sealed`` (median of ``repeats`` runs after a
warm-up) and turns the time into energy with the issue's formula ``E_security = C_encrypt ·
T_encrypt``, here ``E_security_j = P_active_w · T_encrypt_s`` for each device profile, with
``T_encrypt_s`` scaled from this host to the device by the profile's ``relative_speed``. MB here
is 10**6 bytes. All energies are *modelled* (profiles, not meters), like the rest of the project.
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from proto import Keys, encode
from proto.sealing import OVERHEAD_BYTES, generate_key, open_sealed, seal
from scheduler.profiles import load_profile

__all__ = [
    "DEFAULT_PROFILES",
    "SealTiming",
    "measure_sealing",
    "run_security_bench",
    "sample_payloads",
    "security_energy_j",
]

MB = 1_000_000
DEFAULT_PROFILES = ("bench-host", "raspberry-pi-5", "jetson-orin-nano", "laptop-cpu", "cloud-gpu-server")


@dataclass(frozen=True)
class SealTiming:
    """Median wall times of one seal and one open of a payload on this host."""

    payload_bytes: int
    seal_s: float
    open_s: float

    @property
    def seal_s_per_mb(self) -> float:
        return self.seal_s * MB / self.payload_bytes

    @property
    def open_s_per_mb(self) -> float:
        return self.open_s * MB / self.payload_bytes


def sample_payloads(site: str = "local", edge_id: str = "edge0") -> dict[str, tuple[bytes, bytes]]:
    """Real-size payloads and the key expression each is sealed under: ``{name: (payload, aad)}``."""
    from edge_node.offload import encode_frame
    from edge_node.pipeline import EdgeParams, EdgePipeline
    from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource

    keys = Keys(site)
    frames_per_fragment = 5
    src = SyntheticSource(
        SyntheticConfig.from_preset("room", frames=frames_per_fragment + 1, width=160, height=120)
    )
    pipe = EdgePipeline(edge_id, src.intrinsics, EdgeParams(fragment_frames=frames_per_fragment))
    frags = [f for frame in src for f in pipe.process(frame)]
    if not frags:  # cannot happen with more frames than fragment_frames, but say so if it does
        raise RuntimeError("the synthetic run produced no fragment")
    frag = frags[0]
    big = SyntheticSource(SyntheticConfig.from_preset("room", frames=1, width=640, height=480))
    pkt = encode_frame(big.frame(0), edge_id, 0)
    return {
        "fragment": (encode(frag), keys.fragment(edge_id, frag.seq).encode()),
        "frame_packet_640x480": (encode(pkt), keys.frames(edge_id).encode()),
    }


def measure_sealing(payload: bytes, aad: bytes, *, repeats: int = 30, key: bytes | None = None) -> SealTiming:
    """Median seal and open times of ``payload`` (one warm-up of each first)."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    if not payload:
        raise ValueError("payload is empty: time per MB is undefined")
    key = key or generate_key()
    env = seal(payload, key, aad)
    if open_sealed(env, key, aad) != payload:  # a broken round trip must not be timed as a cost
        raise RuntimeError("sealing round trip changed the payload")
    seal_s, open_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        env = seal(payload, key, aad)
        t1 = time.perf_counter()
        open_sealed(env, key, aad)
        t2 = time.perf_counter()
        seal_s.append(t1 - t0)
        open_s.append(t2 - t1)
    return SealTiming(len(payload), statistics.median(seal_s), statistics.median(open_s))


def _device_costs(t: SealTiming, profiles: Sequence[str]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for name in profiles:
        p = load_profile(name)
        t_seal_s = t.seal_s / p.relative_speed
        t_open_s = t.open_s / p.relative_speed
        out[p.name] = {
            "p_active_w": p.p_active_w,
            "relative_speed": p.relative_speed,
            "T_encrypt_s": t_seal_s,
            "T_decrypt_s": t_open_s,
            "E_security_j": p.p_active_w * t_seal_s,
            "E_open_j": p.p_active_w * t_open_s,
            "T_encrypt_s_per_mb": t_seal_s * MB / t.payload_bytes,
            "E_security_j_per_mb": p.p_active_w * t_seal_s * MB / t.payload_bytes,
            "E_open_j_per_mb": p.p_active_w * t_open_s * MB / t.payload_bytes,
        }
    return out


def security_energy_j(bytes_sealed: int, figures: dict[str, Any], profile: str = "bench-host") -> float:
    """Modelled sealing energy of ``bytes_sealed`` bytes on ``profile``, from this bench's figures.

    Uses the ``fragment`` payload's per-MB cost (fragments are most of the bytes an edge sends);
    e.g. ``security_energy_j(report["per_edge"]["edge0"]["bytes_sent"], figures)``.
    """
    if bytes_sealed < 0:
        raise ValueError(f"bytes_sealed must be non-negative, got {bytes_sealed}")
    per = figures["payloads"]["fragment"]["devices"]
    if profile not in per:
        raise ValueError(f"profile {profile!r} not in the bench figures (have {', '.join(per)})")
    return float(per[profile]["E_security_j_per_mb"]) * bytes_sealed / MB


def run_security_bench(
    json_out: Path | None = None,
    *,
    profiles: Sequence[str] = DEFAULT_PROFILES,
    repeats: int = 30,
    quiet: bool = False,
    console: Console | None = None,
) -> dict[str, Any]:
    """Measure sealing on the sample payloads; print a table, write ``json_out``, return the figures.

    Returned dict: ``cipher``, ``overhead_bytes``, ``repeats``, ``host``, ``energy_source`` and
    ``payloads: {name: {payload_bytes, sealed_bytes, seal_ms, open_ms, seal_ms_per_mb,
    open_ms_per_mb, seal_mb_per_s, devices: {profile: {p_active_w, relative_speed, T_encrypt_s,
    T_decrypt_s, E_security_j, E_open_j, T_encrypt_s_per_mb, E_security_j_per_mb,
    E_open_j_per_mb}}}}``. Takes a few seconds (most of it rendering the two sample frames).
    """
    console = console or Console(stderr=True, quiet=quiet)
    key = generate_key()
    payloads: dict[str, Any] = {}
    for name, (payload, aad) in sample_payloads().items():
        t = measure_sealing(payload, aad, repeats=repeats, key=key)
        payloads[name] = {
            "payload_bytes": t.payload_bytes,
            "sealed_bytes": t.payload_bytes + OVERHEAD_BYTES,
            "seal_ms": t.seal_s * 1e3,
            "open_ms": t.open_s * 1e3,
            "seal_ms_per_mb": t.seal_s_per_mb * 1e3,
            "open_ms_per_mb": t.open_s_per_mb * 1e3,
            "seal_mb_per_s": 1.0 / t.seal_s_per_mb,
            "devices": _device_costs(t, profiles),
        }
    figures = {
        "cipher": "ChaCha20-Poly1305 (cryptography/OpenSSL), proto.sealing envelope v1",
        "overhead_bytes": OVERHEAD_BYTES,
        "repeats": repeats,
        "host": {"machine": platform.machine(), "python": platform.python_version()},
        "formula": "E_security_j = P_active_w * T_encrypt_s, T_encrypt_s = T_host_s / relative_speed",
        "energy_source": "modelled",
        "payloads": payloads,
    }
    if not quiet:
        table = Table(title="end-to-end sealing cost (this host; energy modelled per profile)")
        for col in ("payload", "bytes", "seal ms", "open ms", "seal ms/MB", "profile", "E_security mJ"):
            table.add_column(col)
        for name, p in payloads.items():
            for i, (prof, d) in enumerate(p["devices"].items()):
                cells = [name, str(p["payload_bytes"]), f"{p['seal_ms']:.3f}", f"{p['open_ms']:.3f}"]
                cells.append(f"{p['seal_ms_per_mb']:.3f}")
                head = cells if i == 0 else [""] * len(cells)
                table.add_row(*head, prof, f"{d['E_security_j'] * 1e3:.4f}")
        console.print(table)
    if json_out is not None:
        from bench.common import write_json

        write_json(Path(json_out), figures)
    return figures
