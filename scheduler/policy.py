"""Placement policy: where each edge's per-frame work runs (``local``, ``cloud``, ``peer:<id>`` or
``cloud-via:<id>``).

The service turns Zenoh telemetry into :class:`EdgeObservation` and :class:`TargetObservation`
and asks a :class:`Scheduler` to decide; everything here is plain arithmetic over those
dataclasses, so it is tested without a network.

Per-frame model of one option (all energies modelled from device profiles, never measured):

* ``local`` — the edge tracks and fuses the frame itself and ships its fragment share:
  ``D = fragment_bytes_per_frame`` over the edge's link, ``T_exec = t_exec_local_s``, so
  ``L = 8·D/R + T_exec``. The edge is busy for ``T_exec`` at the busy power of its current DVFS
  level and idle for the rest of the frame period ``1/fps_target``, and its radio spends
  ``radio_j_per_byte·D``.
* ``cloud`` / ``peer:<id>`` — the edge encodes the frame (``t_encode_s``) and sends
  ``D = frame_bytes_offload`` over the slower of its link and the target's; the target executes
  it in ``t_exec_s_per_frame``. ``L = 8·D/R + t_encode_s + T_exec_target + rtt_s``: the seed's
  ``L = D/R + T_exec`` plus the propagation round trip, which dominates a far cloud. The edge is
  busy only while encoding, idle for the rest of the period (its radio still spends
  ``radio_j_per_byte·D``); the target spends its busy power for its ``T_exec`` plus its own
  radio/NIC energy for receiving ``D``.
* ``cloud-via:<id>`` — the cloud's work, with the frames carried over peer ``<id>``'s uplink: the
  edge sends ``D`` over its local network to the peer (the slower of the edge's measured local
  network rate and the peer's), the peer forwards it over its own measured uplink (the slower of
  that and the cloud's), and the cloud executes it.
  ``L = 8·D/R_lan + 8·D/R_peer_up + t_encode_s + T_exec_cloud + rtt_s``. The edge's energy is as
  for any offload; the target's is the cloud's plus the peer's radio for receiving and sending
  ``D`` (forwarding is a copy, its compute is not modelled). Offered only to an edge that has
  measured a local network apart from its uplink, through a peer that has measured its uplink:
  without a separate local network the frames would cross the edge's own uplink anyway. It uses
  the cloud's capacity; the peer's uplink is not shared out between several relaying edges, nor
  with the peer's own offloaded frames (each option sees the peer's whole measured uplink).

The cost is the seed's ``C = α·L + β·E`` with ``E = target_energy_j + k·edge_energy_j``, where
``k = battery_beta_boost`` when the edge's battery is below ``low_battery_pct`` and 1 otherwise:
the battery is the edge's, so only the edge's joules become dearer.

An option is *feasible* when every pipeline stage keeps up with the frame rate (the bottleneck
stage time ≤ ``1/fps_target``; stages overlap across frames, so throughput is set by the slowest
one), the per-frame latency is within ``max_latency_s`` when one is given, and the target has
``capacity_fps − load_fps ≥ fps_target`` spare. ``local`` is always allowed as a fallback, even
when infeasible (the decision says so).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from scheduler.cost import energy_j, latency_s, offload_cost, transfer_time_s
from scheduler.profiles import DeviceProfile

__all__ = [
    "CLOUD",
    "LOCAL",
    "PEER_PREFIX",
    "VIA_PREFIX",
    "Decision",
    "DvfsChoice",
    "EdgeObservation",
    "OptionCost",
    "PolicyError",
    "Scheduler",
    "TargetObservation",
    "Weights",
    "assign",
    "choose_dvfs_level",
    "evaluate_option",
    "is_step",
    "options_for",
    "parse_placement",
    "placement_for",
    "rate_window",
]

LOCAL = "local"
CLOUD = "cloud"
PEER_PREFIX = "peer:"
VIA_PREFIX = "cloud-via:"

# Slack on "≤" comparisons of times and capacities, so that a value equal to the limit up to
# floating-point rounding counts as meeting it.
_REL_EPS = 1e-9


class PolicyError(ValueError):
    """An observation, weight or placement given to the policy was invalid."""


def is_step(old: float | None, new: float | None, ratio: float) -> bool:
    """``new`` is ``ratio`` times ``old`` or more, or ``1/ratio`` times or less: a real change
    (a link falling from 100 to 2 Mbit/s), not noise. False when either is missing (None or
    not positive: not measured)."""
    if old is None or new is None or old <= 0 or new <= 0:
        return False
    r = new / old
    return r >= ratio or r <= 1.0 / ratio


def rate_window(samples: list[float], told: float | None, ratio: float, *, run: int = 2) -> list[float]:
    """The measured-rate samples (oldest first) to take the median of, after a new one.

    Where the last ``run`` samples all step from ``told`` (the rate last reported) the same way,
    the link changed before them (a drop from 100 to 2 Mbit/s): the older samples measured the
    link as it was, so only those ``run`` are kept and the estimate follows the change at the
    ``run``-th slow transfer, not when slow ones are the median of the whole window. One sample
    alone (a put delayed by a pause) does not move it, and a window of unchanged samples is
    returned as it is."""
    if run < 1:
        raise PolicyError(f"run must be >= 1, got {run!r}")
    recent = samples[-run:]
    if len(recent) < run or told is None or told <= 0:
        return samples
    down = all(is_step(told, r, ratio) and r < told for r in recent)
    up = all(is_step(told, r, ratio) and r > told for r in recent)
    return list(recent) if (down or up) else samples


def _finite(name: str, value: float, *, minimum: float = 0.0, strict: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise PolicyError(f"{name} must be a finite number, got {value!r}")
    if value < minimum or (strict and value == minimum):
        op = ">" if strict else ">="
        raise PolicyError(f"{name} must be {op} {minimum}, got {value!r}")


def _check_id(name: str, value: str) -> None:
    if not isinstance(value, str) or not value or any(c in value for c in "/*?$# "):
        raise PolicyError(f"{name} must be a non-empty string without '/', '*', '?', '$', '#' or spaces")


def _check_profile(name: str, profile: DeviceProfile) -> None:
    if not isinstance(profile, DeviceProfile):
        raise PolicyError(f"{name} must be a DeviceProfile, got {type(profile).__name__}")


@dataclass(frozen=True)
class EdgeObservation:
    """What the scheduler knows about one edge, from its latest telemetry.

    ``t_exec_local_s`` is the measured per-frame local work time on this device at
    ``current_frequency_hz``; ``frame_bytes_offload`` the compressed bytes per frame if its frames
    are offloaded; ``fragment_bytes_per_frame`` the fragment bytes per frame when it fuses
    locally; ``t_encode_s`` the measured time to compress one frame for offloading;
    ``lan_rate_bps`` the measured rate to peer edges, when it differs from the uplink's.
    """

    edge_id: str
    profile: DeviceProfile
    fps_target: float
    t_exec_local_s: float
    current_frequency_hz: float
    frame_bytes_offload: float
    fragment_bytes_per_frame: float
    link_rate_bps: float
    rtt_s: float
    battery_pct: float | None
    unix_s: float
    t_encode_s: float = 0.0
    lan_rate_bps: float | None = None

    def __post_init__(self) -> None:
        _check_id("edge_id", self.edge_id)
        _check_profile("profile", self.profile)
        _finite("fps_target", self.fps_target, strict=True)
        _finite("t_exec_local_s", self.t_exec_local_s)
        _finite("current_frequency_hz", self.current_frequency_hz, strict=True)
        _finite("frame_bytes_offload", self.frame_bytes_offload)
        _finite("fragment_bytes_per_frame", self.fragment_bytes_per_frame)
        _finite("link_rate_bps", self.link_rate_bps, strict=True)
        _finite("rtt_s", self.rtt_s)
        _finite("unix_s", self.unix_s, minimum=-math.inf)
        _finite("t_encode_s", self.t_encode_s)
        if self.lan_rate_bps is not None:
            _finite("lan_rate_bps", self.lan_rate_bps, strict=True)
        if self.battery_pct is not None:
            _finite("battery_pct", self.battery_pct)
            if self.battery_pct > 100:
                raise PolicyError(f"battery_pct must be in [0, 100], got {self.battery_pct!r}")

    @property
    def frame_period_s(self) -> float:
        """The time budget of one frame, ``1/fps_target``."""
        return 1.0 / self.fps_target


@dataclass(frozen=True)
class TargetObservation:
    """A node that can take offloaded frames: the cloud, or a peer edge with spare capacity.

    ``capacity_fps`` is the total frame rate it can absorb, ``load_fps`` what is already
    committed to it by others (not by this scheduler's own current assignment, or it would be
    counted twice), ``t_exec_s_per_frame`` its measured time for one frame. ``uplink_bps``: a
    peer's own measured uplink rate, over which it can forward frames to the cloud
    (``cloud-via:<id>``); None when it has not measured one.
    """

    target_id: str
    kind: Literal["cloud", "peer"]
    profile: DeviceProfile
    capacity_fps: float
    load_fps: float
    link_rate_bps: float
    t_exec_s_per_frame: float
    unix_s: float
    uplink_bps: float | None = None

    def __post_init__(self) -> None:
        _check_id("target_id", self.target_id)
        if self.kind not in ("cloud", "peer"):
            raise PolicyError(f"kind must be 'cloud' or 'peer', got {self.kind!r}")
        _check_profile("profile", self.profile)
        _finite("capacity_fps", self.capacity_fps)
        _finite("load_fps", self.load_fps)
        _finite("link_rate_bps", self.link_rate_bps, strict=True)
        _finite("t_exec_s_per_frame", self.t_exec_s_per_frame)
        _finite("unix_s", self.unix_s, minimum=-math.inf)
        if self.uplink_bps is not None:
            _finite("uplink_bps", self.uplink_bps, strict=True)

    @property
    def spare_fps(self) -> float:
        """Frame rate it can still take: ``capacity_fps − load_fps``, not below zero."""
        return max(0.0, self.capacity_fps - self.load_fps)

    @property
    def placement(self) -> str:
        """The placement string that sends work here (``cloud`` or ``peer:<target_id>``)."""
        return placement_for(self)


@dataclass(frozen=True)
class Weights:
    """α (per second) and β (per joule) of ``C = α·L + β·E``, and the low-battery boost.

    When the edge reports ``battery_pct < low_battery_pct`` its own energy is weighted by
    ``β·battery_beta_boost`` instead of ``β``.
    """

    alpha: float = 1.0
    beta: float = 1.0
    battery_beta_boost: float = 4.0
    low_battery_pct: float = 20.0

    def __post_init__(self) -> None:
        _finite("alpha", self.alpha)
        _finite("beta", self.beta)
        _finite("battery_beta_boost", self.battery_beta_boost, minimum=1.0)
        _finite("low_battery_pct", self.low_battery_pct)
        if self.low_battery_pct > 100:
            raise PolicyError(f"low_battery_pct must be in [0, 100], got {self.low_battery_pct!r}")

    def edge_energy_factor(self, battery_pct: float | None) -> float:
        """Multiplier of the edge's energy: the boost when its battery is low, else 1."""
        if battery_pct is not None and battery_pct < self.low_battery_pct:
            return self.battery_beta_boost
        return 1.0


@dataclass(frozen=True)
class OptionCost:
    """The modelled per-frame cost of one placement for one edge."""

    placement: str
    target_id: str | None
    latency_s: float
    energy_j: float
    edge_energy_j: float
    target_energy_j: float
    cost: float
    feasible: bool
    bottleneck_s: float
    reason: str
    # False when the option's target lacks the spare frame rate (a capacity shortfall, not slowness).
    capacity_ok: bool = True
    # Seconds per frame it would deliver: the bottleneck, or one frame per 1/spare_fps when the
    # target is short of capacity (inf when it has none spare). Compared when nothing keeps up.
    effective_period_s: float = 0.0
    # cloud-via:<id>: the peer whose uplink carries the frames.
    relay_id: str | None = None


def placement_for(target: TargetObservation) -> str:
    """``cloud`` for the cloud target, ``peer:<target_id>`` for a peer."""
    return CLOUD if target.kind == "cloud" else f"{PEER_PREFIX}{target.target_id}"


def parse_placement(placement: str) -> tuple[Literal["local", "cloud", "peer", "via"], str | None]:
    """Split a placement string into its kind and, for a peer (``peer:<id>``, or ``via`` for
    ``cloud-via:<id>``), the peer's id."""
    if placement == LOCAL:
        return "local", None
    if placement == CLOUD:
        return "cloud", None
    if isinstance(placement, str) and placement.startswith(PEER_PREFIX):
        peer_id = placement[len(PEER_PREFIX) :]
        _check_id("peer id in placement", peer_id)
        return "peer", peer_id
    if isinstance(placement, str) and placement.startswith(VIA_PREFIX):
        peer_id = placement[len(VIA_PREFIX) :]
        _check_id("peer id in placement", peer_id)
        return "via", peer_id
    raise PolicyError(
        f"placement must be 'local', 'cloud', 'peer:<id>' or 'cloud-via:<id>', got {placement!r}"
    )


def _stage_check(
    stages: Mapping[str, float], period_s: float, latency: float, max_latency_s: float | None
) -> tuple[float, bool, str]:
    stage, bottleneck = max(stages.items(), key=lambda kv: kv[1])
    if bottleneck > period_s * (1 + _REL_EPS):
        return (
            bottleneck,
            False,
            f"{stage} takes {bottleneck * 1e3:.3g} ms > frame period {period_s * 1e3:.3g} ms",
        )
    if max_latency_s is not None and latency > max_latency_s * (1 + _REL_EPS):
        return (
            bottleneck,
            False,
            f"latency {latency * 1e3:.3g} ms > max {max_latency_s * 1e3:.3g} ms",
        )
    return bottleneck, True, f"keeps up: {stage} {bottleneck * 1e3:.3g} ms <= {period_s * 1e3:.3g} ms"


def evaluate_option(
    edge: EdgeObservation,
    placement: str,
    target: TargetObservation | None,
    weights: Weights,
    *,
    max_latency_s: float | None = None,
    relay: TargetObservation | None = None,
) -> OptionCost:
    """Model one frame of ``edge`` under ``placement`` (see the module docstring for the model).

    ``target`` must be ``None`` for ``local`` and the matching target otherwise (the cloud for
    ``cloud-via:<id>``, whose peer is ``relay``).
    """
    kind, peer_id = parse_placement(placement)
    if max_latency_s is not None:
        _finite("max_latency_s", max_latency_s, strict=True)
    profile = edge.profile
    period_s = edge.frame_period_s
    _, level = profile.nearest_level(edge.current_frequency_hz)
    edge_factor = weights.edge_energy_factor(edge.battery_pct)

    if kind == "local":
        if target is not None:
            raise PolicyError("placement 'local' takes no target")
        data_bytes = edge.fragment_bytes_per_frame
        t_exec = edge.t_exec_local_s
        t_tx = transfer_time_s(data_bytes, edge.link_rate_bps)
        latency = latency_s(data_bytes, edge.link_rate_bps, t_exec)
        edge_e = energy_j(
            profile.p_idle_w,
            max(0.0, period_s - t_exec),
            level.p_active_w,
            t_exec,
            profile.radio_j_per_byte,
            data_bytes,
        )
        target_e = 0.0
        bottleneck, feasible, reason = _stage_check(
            {"local compute": t_exec, "fragment uplink": t_tx}, period_s, latency, max_latency_s
        )
        capacity_ok = True
        effective_s = bottleneck
        target_id = None
        relay_id = None
    else:
        if target is None:
            raise PolicyError(f"placement {placement!r} needs its target observation")
        want_kind = "cloud" if kind == "via" else kind
        if target.kind != want_kind or (kind == "peer" and target.target_id != peer_id):
            raise PolicyError(
                f"placement {placement!r} does not match target {target.target_id!r} ({target.kind})"
            )
        if kind == "peer" and target.target_id == edge.edge_id:
            raise PolicyError(f"edge {edge.edge_id!r} cannot offload to itself")
        data_bytes = edge.frame_bytes_offload
        stages: dict[str, float] = {"edge encode": edge.t_encode_s}
        relay_id = None
        if kind == "via":
            if relay is None or relay.kind != "peer" or relay.target_id != peer_id:
                raise PolicyError(f"placement {placement!r} needs peer {peer_id!r}'s observation as relay")
            if relay.target_id == edge.edge_id:
                raise PolicyError(f"edge {edge.edge_id!r} cannot relay through itself")
            if relay.uplink_bps is None:
                raise PolicyError(f"peer {relay.target_id!r} has no measured uplink to relay over")
            relay_id = relay.target_id
            # Two hops: the local network to the peer, then the peer's uplink to the cloud.
            hop1_bps = min(edge.lan_rate_bps or edge.link_rate_bps, relay.link_rate_bps)
            hop2_bps = min(relay.uplink_bps, target.link_rate_bps)
            t_hop2 = transfer_time_s(data_bytes, hop2_bps)
            stages["frame to peer"] = t_tx = transfer_time_s(data_bytes, hop1_bps)
            stages["peer uplink"] = t_hop2
            rate_bps = hop1_bps
        else:
            # Frames to a peer cross the local network when the edge has measured one; the cloud
            # is behind the edge's uplink.
            edge_rate = edge.lan_rate_bps if kind == "peer" and edge.lan_rate_bps else edge.link_rate_bps
            rate_bps = min(edge_rate, target.link_rate_bps)
            stages["frame uplink"] = t_tx = transfer_time_s(data_bytes, rate_bps)
            t_hop2 = 0.0
        t_target = target.t_exec_s_per_frame
        stages["target compute"] = t_target
        latency = latency_s(data_bytes, rate_bps, edge.t_encode_s + t_target) + t_hop2 + edge.rtt_s
        edge_e = energy_j(
            profile.p_idle_w,
            max(0.0, period_s - edge.t_encode_s),
            level.p_active_w,
            edge.t_encode_s,
            profile.radio_j_per_byte,
            data_bytes,
        )
        target_e = energy_j(
            0.0, 0.0, target.profile.p_active_w, t_target, target.profile.radio_j_per_byte, data_bytes
        )
        if relay is not None and kind == "via":
            target_e += 2.0 * relay.profile.radio_j_per_byte * data_bytes  # received, then sent
        bottleneck, feasible, reason = _stage_check(stages, period_s, latency, max_latency_s)
        capacity_ok = target.spare_fps >= edge.fps_target * (1 - _REL_EPS)
        if capacity_ok:
            effective_s = bottleneck
        else:
            effective_s = max(bottleneck, 1.0 / target.spare_fps) if target.spare_fps > 0 else math.inf
        if feasible and not capacity_ok:
            feasible = False
            reason = f"target has {target.spare_fps:.3g} fps spare < {edge.fps_target:.3g} fps needed"
        target_id = target.target_id

    cost = offload_cost(weights.alpha, weights.beta, latency, target_e + edge_factor * edge_e)
    return OptionCost(
        placement=placement,
        target_id=target_id,
        latency_s=latency,
        energy_j=edge_e + target_e,
        edge_energy_j=edge_e,
        target_energy_j=target_e,
        cost=cost,
        feasible=feasible,
        bottleneck_s=bottleneck,
        reason=reason,
        capacity_ok=capacity_ok,
        effective_period_s=effective_s,
        relay_id=relay_id,
    )


def _check_targets(targets: Sequence[TargetObservation]) -> None:
    seen: set[str] = set()
    clouds = []
    for target in targets:
        if not isinstance(target, TargetObservation):
            raise PolicyError(f"targets must be TargetObservation, got {type(target).__name__}")
        if target.target_id in seen:
            raise PolicyError(f"duplicate target_id {target.target_id!r}")
        seen.add(target.target_id)
        if target.kind == "cloud":
            clouds.append(target.target_id)
    if len(clouds) > 1:
        raise PolicyError(f"at most one cloud target is supported (placement 'cloud'), got {clouds}")


def options_for(
    edge: EdgeObservation,
    targets: Sequence[TargetObservation],
    weights: Weights,
    *,
    max_latency_s: float | None = None,
    relays: bool = True,
) -> list[OptionCost]:
    """Every placement of ``edge``: ``local`` first, then each target except the edge itself,
    then (with ``relays``) the cloud via each peer that can carry the frames (see the module
    docstring: the edge has measured a local network of its own, the peer its uplink)."""
    _check_targets(targets)
    options = [evaluate_option(edge, LOCAL, None, weights, max_latency_s=max_latency_s)]
    ordered = sorted(targets, key=lambda t: (t.kind != "cloud", t.target_id))
    for target in ordered:
        if target.kind == "peer" and target.target_id == edge.edge_id:
            continue
        options.append(
            evaluate_option(edge, placement_for(target), target, weights, max_latency_s=max_latency_s)
        )
    cloud = next((t for t in ordered if t.kind == "cloud"), None)
    if relays and cloud is not None and edge.lan_rate_bps:
        for peer in ordered:
            if peer.kind != "peer" or peer.target_id == edge.edge_id or peer.uplink_bps is None:
                continue
            options.append(
                evaluate_option(
                    edge,
                    f"{VIA_PREFIX}{peer.target_id}",
                    cloud,
                    weights,
                    max_latency_s=max_latency_s,
                    relay=peer,
                )
            )
    return options


@dataclass(frozen=True)
class DvfsChoice:
    """The DVFS level picked for local work and its modelled energy per frame period.

    ``energy_top_j`` is the same period at the top level, ``saved_j`` the difference.
    """

    level_index: int
    frequency_hz: float
    t_exec_s: float
    energy_j: float
    energy_top_j: float
    saved_j: float
    meets_deadline: bool


def choose_dvfs_level(profile: DeviceProfile, t_exec_top_s: float, deadline_s: float) -> DvfsChoice:
    """Pick the lowest DVFS frequency whose execution time still meets ``deadline_s``.

    Model: the work is CPU-bound, so at level i it takes ``T_i = t_exec_top_s·f_top/f_i``. Over
    the period ``T_p = max(deadline_s, T_i)`` the device spends

        E_i = C_eff·V_i²·f_i·T_i + P_idle·T_p

    — the DVFS formula for the switching energy, plus the idle (static) power for the whole
    period: idle power while it waits, and the same floor under the switching power while it
    runs (busy power = P_idle + C_eff·V²·f). Since ``f_i·T_i`` is constant, the dynamic energy
    scales with V_i² alone, and with voltages that do not fall as frequency rises the slowest
    level meeting the deadline is also the cheapest. When no level meets the deadline the top
    level is chosen (``meets_deadline`` False).
    """
    _finite("t_exec_top_s", t_exec_top_s)
    _finite("deadline_s", deadline_s, strict=True)
    _check_profile("profile", profile)
    levels = profile.dvfs_levels
    f_top = levels[-1].frequency_hz
    times = [t_exec_top_s * f_top / level.frequency_hz for level in levels]
    meeting = [i for i, t in enumerate(times) if t <= deadline_s * (1 + _REL_EPS)]
    index = meeting[0] if meeting else len(levels) - 1
    period_s = max(deadline_s, times[index])

    def period_energy_j(i: int) -> float:
        level = levels[i]
        dynamic = profile.c_eff_f * level.voltage_v**2 * level.frequency_hz * times[i]
        return dynamic + profile.p_idle_w * period_s

    energy = period_energy_j(index)
    energy_top = period_energy_j(len(levels) - 1)
    return DvfsChoice(
        level_index=index,
        frequency_hz=levels[index].frequency_hz,
        t_exec_s=times[index],
        energy_j=energy,
        energy_top_j=energy_top,
        saved_j=energy_top - energy,
        meets_deadline=bool(meeting),
    )


# --- the assignment -------------------------------------------------------------------------

Key = tuple[float, ...]
# One allowed choice of one edge: its ranking key (summed lexicographically over edges), the
# target whose capacity it uses (None for local), its index in the edge's option list and the
# frames a second of the target's spare capacity it must fit in (the edge's rate; less for the
# placement it holds, within the hysteresis band).
_Candidate = tuple[Key, str | None, int, float]


def _add(a: Key, b: Key) -> Key:
    return tuple(x + y for x, y in zip(a, b, strict=True))


def _sub(a: Key, b: Key) -> Key:
    return tuple(x - y for x, y in zip(a, b, strict=True))


def _fits(used: Mapping[str, float], spare: Mapping[str, float], target_id: str | None, fps: float) -> bool:
    if target_id is None:
        return True
    limit = spare[target_id]
    return used.get(target_id, 0.0) + fps <= limit + _REL_EPS * max(1.0, limit)


def _regret(cands: Sequence[_Candidate], width: int) -> Key:
    if len(cands) < 2:
        return (math.inf,) * width
    return _sub(cands[1][0], cands[0][0])


@dataclass(frozen=True)
class _Roles:
    """Who is who, for the rule that no edge both offloads and serves as a peer (no chains or
    cycles of offloads): each edge's id, and for each edge the peer each of its ``peer:<id>``
    options (by option index) would have fuse its frames."""

    edge_ids: Sequence[str]
    peer_of: Sequence[Mapping[int, str]]

    @classmethod
    def of(cls, edge_ids: Sequence[str], options: Sequence[Sequence[OptionCost]]) -> _Roles:
        """The roles of edges ``edge_ids`` with option lists ``options`` (one list per edge)."""
        return cls(
            list(edge_ids),
            [
                {
                    j: o.target_id
                    for j, o in enumerate(opts)
                    if o.placement.startswith(PEER_PREFIX) and o.target_id
                }
                for opts in options
            ],
        )

    def allows(
        self, i: int, option_index: int, target_id: str | None, off: Mapping[str, int], srv: Mapping[str, int]
    ) -> bool:
        """Edge ``i`` may take the option, given the edges offloading (``off``) and serving (``srv``)."""
        if target_id is None:
            return True  # local
        if srv.get(self.edge_ids[i], 0):
            return False  # a serving peer fuses its own frames itself
        peer = self.peer_of[i].get(option_index)
        return peer is None or not off.get(peer, 0)  # nor hands them to an edge that offloads

    def take(
        self,
        i: int,
        option_index: int,
        target_id: str | None,
        off: dict[str, int],
        srv: dict[str, int],
        step: int,
    ) -> None:
        """Count the option in (``step`` 1) or out again (``step`` -1)."""
        if target_id is None:
            return
        eid = self.edge_ids[i]
        off[eid] = off.get(eid, 0) + step
        peer = self.peer_of[i].get(option_index)
        if peer is not None:
            srv[peer] = srv.get(peer, 0) + step


def _solve_exact(
    cands: Sequence[Sequence[_Candidate]], spare: Mapping[str, float], roles: _Roles | None = None
) -> list[int]:
    """Branch and bound over all combinations: exact, with the sum of per-edge minima as bound."""
    n = len(cands)
    width = len(cands[0][0][0])
    zero: Key = (0.0,) * width
    # Most regretful edges first: their choice matters most, so good totals are found early.
    order = sorted(range(n), key=lambda i: _regret(cands[i], width), reverse=True)
    suffix: list[Key] = [zero] * (n + 1)
    for pos in range(n - 1, -1, -1):
        suffix[pos] = _add(suffix[pos + 1], cands[order[pos]][0][0])
    used: dict[str, float] = {}
    off: dict[str, int] = {}
    srv: dict[str, int] = {}
    choice = [0] * n
    best_total: Key | None = None
    best_choice: list[int] = []

    def dfs(pos: int, acc: Key) -> None:
        nonlocal best_total, best_choice
        if pos == n:
            if best_total is None or acc < best_total:
                best_total, best_choice = acc, list(choice)
            return
        i = order[pos]
        for key, target_id, option_index, demand in cands[i]:
            total = _add(acc, key)
            if best_total is not None and _add(total, suffix[pos + 1]) >= best_total:
                break  # candidates are sorted by key: the rest are no better
            if not _fits(used, spare, target_id, demand):
                continue
            if roles is not None and not roles.allows(i, option_index, target_id, off, srv):
                continue
            if target_id is not None:
                used[target_id] = used.get(target_id, 0.0) + demand
            if roles is not None:
                roles.take(i, option_index, target_id, off, srv, 1)
            choice[i] = option_index
            dfs(pos + 1, total)
            if target_id is not None:
                used[target_id] -= demand
            if roles is not None:
                roles.take(i, option_index, target_id, off, srv, -1)

    dfs(0, zero)
    # Local never uses capacity, so the all-local leaf is always reachable.
    return best_choice


def _solve_greedy(
    cands: Sequence[Sequence[_Candidate]], spare: Mapping[str, float], roles: _Roles | None = None
) -> list[int]:
    """Greedy by regret: repeatedly settle the edge that would lose most by not getting its best."""
    n = len(cands)
    width = len(cands[0][0][0])
    used: dict[str, float] = {}
    off: dict[str, int] = {}
    srv: dict[str, int] = {}
    choice = [0] * n
    remaining = list(range(n))
    while remaining:
        pick_pos, pick_cand, pick_regret = 0, None, None
        for pos, i in enumerate(remaining):
            fitting = [
                c
                for c in cands[i]
                if _fits(used, spare, c[1], c[3]) and (roles is None or roles.allows(i, c[2], c[1], off, srv))
            ]
            regret = _regret(fitting, width)
            if pick_regret is None or regret > pick_regret:
                pick_pos, pick_cand, pick_regret = pos, fitting[0], regret
        i = remaining.pop(pick_pos)
        assert pick_cand is not None
        _, target_id, option_index, demand = pick_cand
        if target_id is not None:
            used[target_id] = used.get(target_id, 0.0) + demand
        if roles is not None:
            roles.take(i, option_index, target_id, off, srv, 1)
        choice[i] = option_index
    return choice


def _solve(
    cands: Sequence[Sequence[_Candidate]],
    spare: Mapping[str, float],
    *,
    exact_max_edges: int,
    exact_max_combinations: int,
    roles: _Roles | None = None,
) -> list[int]:
    if not cands:
        return []
    cands = [sorted(c, key=lambda cand: (cand[0], cand[2])) for c in cands]
    combinations = math.prod(len(c) for c in cands)
    if len(cands) <= exact_max_edges and combinations <= exact_max_combinations:
        return _solve_exact(cands, spare, roles)
    return _solve_greedy(cands, spare, roles)


def _candidates(options: Sequence[OptionCost], keys: Sequence[Key], fps: float) -> list[_Candidate]:
    """Local (index 0) always; an offload only when feasible on its own."""
    return [
        (key, option.target_id, index, fps)
        for index, (option, key) in enumerate(zip(options, keys, strict=True))
        if index == 0 or option.feasible
    ]


def _no_offload_chains(
    edges: Sequence[EdgeObservation],
    options: Sequence[Sequence[OptionCost]],
    chosen: list[int],
    current: Sequence[int | None] | None = None,
    spare: Mapping[str, float] | None = None,
    demands: Sequence[Mapping[int, float]] | None = None,
) -> list[int]:
    """A peer that takes another edge's frames fuses its own frames itself.

    The per-edge options cannot see chains or cycles (A -> peer B while B -> peer A). The
    :class:`Scheduler`'s solve keeps this rule itself (``_Roles``); this pass guards what
    ``_overloaded_offloads`` moves after it. Offloads are accepted in order of their saving
    against local; one that would offload a peer already
    serving, or offload to an edge already offloading, falls back to local. With ``current``
    (each edge's current option index, or None) edges that keep their placement are settled
    first, and an edge whose new choice conflicts keeps its current one if that still fits:
    a new offload must not push a serving peer, or an offloading edge, off its placement (that
    was a source of flapping: the pushed edge's capacity as a peer then flips back). With
    ``spare`` (and ``demands[k][j]``, the rate option ``j`` of edge ``k`` takes of its target,
    else the edge's rate), an edge moved off its choice keeps its current option only if that
    target still has room beside the others' choices.
    """
    n = len(edges)
    held = list(current) if current is not None else [None] * n

    def demand(k: int, j: int) -> float:
        return demands[k].get(j, edges[k].fps_target) if demands is not None else edges[k].fps_target

    used: dict[str, float] = {}
    for k in range(n):
        tid = options[k][chosen[k]].target_id
        if tid is not None:
            used[tid] = used.get(tid, 0.0) + demand(k, chosen[k])

    def moved(k: int) -> bool:
        return held[k] is not None and held[k] != chosen[k]

    order = sorted(range(n), key=lambda k: (moved(k), options[k][chosen[k]].cost - options[k][0].cost))
    offloading: set[str] = set()
    serving: set[str] = set()
    for k in order:
        first = chosen[k]
        was = options[k][first].target_id
        if was is not None:
            used[was] -= demand(k, first)  # counted again below for what this edge ends with
        tries = [first] + ([held[k]] if held[k] is not None else []) + [0]
        for j in tries:
            option = options[k][j]
            if option.placement == LOCAL:
                chosen[k] = j
                break
            if edges[k].edge_id in serving or option.target_id in offloading:
                continue
            if j != first and spare is not None and not _fits(used, spare, option.target_id, demand(k, j)):
                continue  # its capacity went to the others' choices
            chosen[k] = j
            offloading.add(edges[k].edge_id)
            if option.placement.startswith(PEER_PREFIX) and option.target_id is not None:
                serving.add(option.target_id)
            break
        tid = options[k][chosen[k]].target_id
        if tid is not None:
            used[tid] = used.get(tid, 0.0) + demand(k, chosen[k])
    return chosen


def assign(
    edges: Iterable[EdgeObservation],
    targets: Iterable[TargetObservation],
    weights: Weights | None = None,
    *,
    max_latency_s: float | None = None,
    exact_max_edges: int = 8,
    exact_max_combinations: int = 1_000_000,
    relays: bool = True,
) -> dict[str, OptionCost]:
    """Choose one placement per edge, minimising Σ C subject to target capacity.

    Objective, lexicographic: first the number of edges left infeasible (an infeasible ``local``
    fallback is allowed but counted), then Σ C. Constraints: for each target, the assigned edges'
    ``fps_target`` sum to at most ``capacity_fps − load_fps``; no chains or cycles of offloads
    (an edge that is also a peer target either fuses another edge's frames or offloads its own,
    never both, the rule :class:`Scheduler` keeps too). Offload options infeasible on their own
    are never chosen. Exact (branch and bound over the product of options) for at most
    ``exact_max_edges`` edges and ``exact_max_combinations`` combinations; greedy by regret beyond.
    """
    weights = weights or Weights()
    edges = list(edges)
    targets = list(targets)
    _check_targets(targets)
    ids = [e.edge_id for e in edges]
    if len(set(ids)) != len(ids):
        raise PolicyError(f"duplicate edge_id in {ids}")
    options = [options_for(e, targets, weights, max_latency_s=max_latency_s, relays=relays) for e in edges]
    cands = [
        _candidates(opts, [(0.0 if o.feasible else 1.0, o.cost) for o in opts], e.fps_target)
        for e, opts in zip(edges, options, strict=True)
    ]
    spare = {t.target_id: t.spare_fps for t in targets}
    chosen = _solve(
        cands,
        spare,
        exact_max_edges=exact_max_edges,
        exact_max_combinations=exact_max_combinations,
        roles=_Roles.of(ids, options),
    )
    return {e.edge_id: opts[j] for e, opts, j in zip(edges, options, chosen, strict=True)}


# --- the stateful scheduler -----------------------------------------------------------------


@dataclass(frozen=True)
class Decision:
    """The scheduler's answer for one edge: what to do, what it costs, and why."""

    edge_id: str
    placement: str
    cost: float
    option: OptionCost
    costs_by_option: dict[str, float]
    reason: str
    dvfs: DvfsChoice | None
    changed: bool
    held_since_s: float
    # Every option's modelled cost terms at this decision (for logs and explanations).
    options: tuple[OptionCost, ...] = ()


class Scheduler:
    """Keeps smoothed observations and decides placements that do not flap.

    Why the extra machinery: on a shared, loaded host the measured execution times swing by
    tens of percent from one telemetry sample to the next, and they depend on the placement
    itself (the node that takes an edge's frames gets slower, the one it left gets faster). With
    two options near a tie, a plain "cheaper by the hysteresis margin after the dwell time" rule
    then flips an edge every few seconds. So:

    * **Smoothing.** Every measured quantity (execution, encoding and per-frame times, link
      rates, round trip, bytes per frame) is an exponentially weighted moving average with time
      constant ``smoothing_tau_s`` (weight ``1 − exp(−Δt/τ)`` per sample), except that a sample
      at least ``step_ratio`` times above or below the average replaces it at once: that is a
      real change (a link falling from 100 to 2 Mbit/s), not noise.
    * **Sustained advantage.** Past the dwell time, an edge leaves its placement for another
      only when that one has been better for at least ``sustain_s`` without a break: cheaper by
      more than ``hysteresis`` (relative), or (when nothing keeps up) with a bottleneck shorter
      by more than ``hysteresis``. One that keeps up where the current no longer does (past the
      band below, on smoothed data) is taken once the dwell time is over.
    * **Hysteresis on the constraint.** The held placement counts as keeping up while its
      bottleneck stays within ``(1 + hysteresis)`` frame periods (and its target has at least
      ``(1 − hysteresis)`` of the frame rate spare); a new one must keep up outright.
    * **Back-off.** The dwell time starts at ``min_dwell_s`` and doubles (up to ``max_dwell_s``)
      each time an edge switches back to the placement it left less than ``flap_window_s`` (or
      twice the dwell, if longer) ago; it halves for each such window a placement is then held.
    * **Decisive changes skip all of that**, so that a real change is acted on at the first
      decision after the telemetry that shows it: the current target vanished (stale or
      removed), or the frame period the current placement delivers (its bottleneck, or
      ``1/spare_fps`` when its target is short of capacity: infinite when it has none spare) is
      more than ``decisive_factor`` frame periods while another keeps up, or more than
      ``decisive_factor`` times another's when nothing keeps up.

    Observations older than ``stale_after_s`` (by their ``unix_s`` against ``now_s``) are
    dropped at each :meth:`decide`. The gating is part of the joint assignment: a switch not yet
    allowed ranks before feasibility and cost (so it is only taken when nothing else fits), the
    current option's cost is discounted by ``hysteresis``, so capacity is still respected
    across edges. With more than one fresh cloud target, the most recently heard one is used.

    When no option of an edge keeps up (a weak device on a slow link, a loaded host), the
    option closest to keeping up is taken (smallest bottleneck in frame periods; a target
    without enough spare capacity counts as delivering its spare rate), subject to the same
    gating. A peer that takes another edge's frames fuses its own frames locally (no chains or
    cycles of offloads): a rule of the joint solve, as in :func:`assign`, so that an edge kept
    off a chain takes its next best placement (the cloud, say), not local.
    """

    def __init__(
        self,
        weights: Weights | None = None,
        *,
        stale_after_s: float = 5.0,
        hysteresis: float = 0.15,
        min_dwell_s: float = 2.0,
        max_latency_s: float | None = None,
        exact_max_edges: int = 8,
        exact_max_combinations: int = 1_000_000,
        smoothing_tau_s: float = 4.0,
        step_ratio: float = 3.0,
        sustain_s: float = 2.0,
        max_dwell_s: float = 32.0,
        flap_window_s: float = 30.0,
        decisive_factor: float = 2.0,
        relays: bool = True,
    ) -> None:
        _finite("stale_after_s", stale_after_s, strict=True)
        _finite("hysteresis", hysteresis)
        if hysteresis >= 1:
            raise PolicyError(f"hysteresis must be in [0, 1), got {hysteresis!r}")
        _finite("min_dwell_s", min_dwell_s)
        if max_latency_s is not None:
            _finite("max_latency_s", max_latency_s, strict=True)
        _finite("smoothing_tau_s", smoothing_tau_s)
        _finite("step_ratio", step_ratio, minimum=1.0, strict=True)
        _finite("sustain_s", sustain_s)
        _finite("max_dwell_s", max_dwell_s, minimum=min_dwell_s)
        _finite("flap_window_s", flap_window_s)
        _finite("decisive_factor", decisive_factor, minimum=1.0, strict=True)
        self.weights = weights or Weights()
        self.stale_after_s = float(stale_after_s)
        self.hysteresis = float(hysteresis)
        self.min_dwell_s = float(min_dwell_s)
        self.max_latency_s = max_latency_s
        self.exact_max_edges = exact_max_edges
        self.exact_max_combinations = exact_max_combinations
        self.smoothing_tau_s = float(smoothing_tau_s)
        self.step_ratio = float(step_ratio)
        self.sustain_s = float(sustain_s)
        self.max_dwell_s = float(max_dwell_s)
        self.flap_window_s = float(flap_window_s)
        self.decisive_factor = float(decisive_factor)
        self.relays = bool(relays)
        self._edges: dict[str, EdgeObservation] = {}
        self._targets: dict[str, TargetObservation] = {}
        self._placement: dict[str, str] = {}
        self._held_since_s: dict[str, float] = {}
        self._left: dict[str, tuple[str, float]] = {}  # placement last left, and when
        self._dwell_s: dict[str, float] = {}  # the edge's current (backed-off) dwell time
        self._better_since: dict[tuple[str, str], float] = {}
        self.switches = 0
        self.switch_backs = 0
        # Edges the last decide() could not price (why): left out of that round, the rest decided.
        self.unpriced: dict[str, str] = {}

    # -- observations ------------------------------------------------------------------------
    def _smooth(self, old: float, new: float, dt_s: float) -> float:
        """One EWMA step from ``old`` towards ``new`` after ``dt_s``; a step change replaces it."""
        if old <= 0 or new <= 0 or self.smoothing_tau_s == 0:
            return new  # zero means "not measured": nothing to average with
        if is_step(old, new, self.step_ratio):
            return new
        w = 1.0 - math.exp(-max(0.0, dt_s) / self.smoothing_tau_s)
        return old + w * (new - old)

    _EDGE_SMOOTHED = (
        "t_exec_local_s",
        "t_encode_s",
        "frame_bytes_offload",
        "fragment_bytes_per_frame",
        "link_rate_bps",
        "rtt_s",
    )
    _TARGET_SMOOTHED = ("t_exec_s_per_frame", "capacity_fps", "link_rate_bps")

    def update_edge(self, obs: EdgeObservation) -> bool:
        """Store ``obs`` (its measurements smoothed into the held ones) unless an observation of
        that edge more recent is held."""
        if not isinstance(obs, EdgeObservation):
            raise PolicyError(f"update_edge takes an EdgeObservation, got {type(obs).__name__}")
        held = self._edges.get(obs.edge_id)
        if held is not None and held.unix_s > obs.unix_s:
            return False
        if held is not None:
            dt = obs.unix_s - held.unix_s
            changes = {f: self._smooth(getattr(held, f), getattr(obs, f), dt) for f in self._EDGE_SMOOTHED}
            if obs.lan_rate_bps is not None and held.lan_rate_bps is not None:
                changes["lan_rate_bps"] = self._smooth(held.lan_rate_bps, obs.lan_rate_bps, dt)
            obs = dataclasses.replace(obs, **changes)
        self._edges[obs.edge_id] = obs
        return True

    def update_target(self, obs: TargetObservation) -> bool:
        """Store ``obs`` (smoothed like :meth:`update_edge`) unless a more recent one is held."""
        if not isinstance(obs, TargetObservation):
            raise PolicyError(f"update_target takes a TargetObservation, got {type(obs).__name__}")
        held = self._targets.get(obs.target_id)
        if held is not None and held.unix_s > obs.unix_s:
            return False
        if held is not None and held.kind == obs.kind:
            dt = obs.unix_s - held.unix_s
            changes = {f: self._smooth(getattr(held, f), getattr(obs, f), dt) for f in self._TARGET_SMOOTHED}
            if obs.uplink_bps is not None and held.uplink_bps is not None:
                changes["uplink_bps"] = self._smooth(held.uplink_bps, obs.uplink_bps, dt)
            obs = dataclasses.replace(obs, **changes)
        self._targets[obs.target_id] = obs
        return True

    def remove_edge(self, edge_id: str) -> None:
        """Forget an edge (e.g. its liveliness token went away) and its placement history."""
        self._edges.pop(edge_id, None)
        self._placement.pop(edge_id, None)
        self._held_since_s.pop(edge_id, None)
        self._left.pop(edge_id, None)
        self._dwell_s.pop(edge_id, None)
        for key in [k for k in self._better_since if k[0] == edge_id]:
            del self._better_since[key]

    def remove_target(self, target_id: str) -> None:
        """Forget a target; edges placed on it switch at the next decision."""
        self._targets.pop(target_id, None)

    @property
    def edges(self) -> dict[str, EdgeObservation]:
        """The (smoothed) edge observations held now (a copy)."""
        return dict(self._edges)

    @property
    def targets(self) -> dict[str, TargetObservation]:
        """The (smoothed) target observations held now (a copy)."""
        return dict(self._targets)

    def current_placement(self, edge_id: str) -> str | None:
        """The placement last decided for ``edge_id``, if any."""
        return self._placement.get(edge_id)

    def dwell_s(self, edge_id: str) -> float:
        """The dwell time ``edge_id`` must now hold a placement for (grows with switch-backs)."""
        return self._dwell_s.get(edge_id, self.min_dwell_s)

    def _drop_stale(self, now_s: float) -> None:
        oldest_s = now_s - self.stale_after_s
        for edge_id in [k for k, o in self._edges.items() if o.unix_s < oldest_s]:
            self.remove_edge(edge_id)
        for target_id in [k for k, o in self._targets.items() if o.unix_s < oldest_s]:
            self.remove_target(target_id)

    def _usable_targets(self) -> list[TargetObservation]:
        clouds = [t for t in self._targets.values() if t.kind == "cloud"]
        peers = [t for t in self._targets.values() if t.kind == "peer"]
        if len(clouds) > 1:
            clouds = [max(clouds, key=lambda t: (t.unix_s, t.target_id))]
        return clouds + peers

    # -- deciding ----------------------------------------------------------------------------
    def decide(self, now_s: float) -> dict[str, Decision]:
        """Drop stale observations, then decide every held edge's placement at time ``now_s``."""
        _finite("now_s", now_s, minimum=-math.inf)
        self._drop_stale(now_s)
        targets = self._usable_targets()
        edges: list[EdgeObservation] = []
        options: list[list[OptionCost]] = []
        self.unpriced = {}
        for e in sorted(self._edges.values(), key=lambda e: e.edge_id):
            try:
                opts = options_for(
                    e, targets, self.weights, max_latency_s=self.max_latency_s, relays=self.relays
                )
            except ValueError as exc:  # (CostModelError) a value too extreme to price: not the others
                self.unpriced[e.edge_id] = str(exc)
                continue
            edges.append(e)
            options.append(opts)
        gates = [self._gate(e, opts, now_s) for e, opts in zip(edges, options, strict=True)]
        cands = [self._candidates(e, opts, gate) for e, opts, gate in zip(edges, options, gates, strict=True)]
        spare = {t.target_id: t.spare_fps for t in targets}
        chosen = _solve(
            cands,
            spare,
            exact_max_edges=self.exact_max_edges,
            exact_max_combinations=self.exact_max_combinations,
            roles=_Roles.of([e.edge_id for e in edges], options),
        )
        chosen = self._overloaded_offloads(edges, options, list(chosen), targets, gates)
        held = [
            next((j for j, o in enumerate(opts) if o.placement == gate.current), None)
            for opts, gate in zip(options, gates, strict=True)
        ]
        chosen = _no_offload_chains(
            edges, options, chosen, held, spare, [{c[2]: c[3] for c in cs} for cs in cands]
        )
        decisions: dict[str, Decision] = {}
        for edge, opts, j, gate in zip(edges, options, chosen, gates, strict=True):
            decisions[edge.edge_id] = self._decision(edge, opts, opts[j], now_s, gate)
        return decisions

    def _holds_up(self, current: OptionCost, period_s: float) -> bool:
        """The held placement still counts as keeping up: within the hysteresis band."""
        if current.feasible:
            return True
        h = self.hysteresis
        if current.effective_period_s > period_s * (1.0 + h) * (1 + _REL_EPS):
            return False  # too slow, or its target has less than 1/(1 + h) of the rate spare
        # The bottleneck is within the band; only a latency limit can still rule it out.
        limit_s = self.max_latency_s
        return limit_s is None or current.latency_s <= limit_s * (1.0 + h)

    def _better(self, o: OptionCost, current: OptionCost, current_ok: bool) -> bool:
        """``o`` beats the current option by more than the hysteresis margin."""
        h = self.hysteresis
        if o.feasible and not current_ok:
            return True
        if o.feasible and current_ok:
            return o.cost < current.cost * (1.0 - h)
        if not current_ok:
            # Nothing keeps up: compare the frame periods they would deliver (a target short of
            # capacity delivers only its spare rate).
            return o.effective_period_s < current.effective_period_s * (1.0 - h)
        return False

    def _decisive(self, o: OptionCost, current: OptionCost, period_s: float) -> bool:
        """A change too large to be noise: act on it at once, dwell and sustain aside."""
        f = self.decisive_factor
        current_s = current.effective_period_s
        if o.feasible:
            return current_s > f * period_s
        return current_s > f * max(o.effective_period_s, period_s)

    def _gate(self, edge: EdgeObservation, opts: Sequence[OptionCost], now_s: float) -> _Gate:
        """Which options the edge may switch to now, and why the others are held back."""
        current = self._current_option(edge.edge_id, opts)
        if current is None:
            return _Gate(None, True, frozenset(o.placement for o in opts), "")
        period_s = edge.frame_period_s
        current_ok = self._holds_up(current, period_s)
        held_s = now_s - self._held_since_s[edge.edge_id]
        dwell_s = self.dwell_s(edge.edge_id)
        allowed = {current.placement}
        why = ""
        for o in opts:
            if o.placement == current.placement:
                continue
            key = (edge.edge_id, o.placement)
            if not self._better(o, current, current_ok):
                self._better_since.pop(key, None)
                continue
            since = self._better_since.setdefault(key, now_s)
            if self._decisive(o, current, period_s):
                allowed.add(o.placement)
            elif held_s < dwell_s:
                why = why or f"held {held_s:.3g} s < dwell {dwell_s:.3g} s"
            elif o.feasible and not current_ok:
                allowed.add(o.placement)  # smoothed, past the band: a real violation, no wait
            elif now_s - since < self.sustain_s:
                lasted_s = now_s - since
                why = why or (
                    f"{o.placement}'s advantage not sustained yet ({lasted_s:.3g} s < {self.sustain_s:.3g} s)"
                )
            else:
                allowed.add(o.placement)
        for key in [k for k in self._better_since if k[0] == edge.edge_id]:
            if key[1] not in {o.placement for o in opts}:
                del self._better_since[key]
        return _Gate(current.placement, current_ok, frozenset(allowed), why)

    def _candidates(self, edge: EdgeObservation, opts: Sequence[OptionCost], gate: _Gate) -> list[_Candidate]:
        # Key per option: (switch not allowed yet, infeasibility, cost with the current placement
        # discounted by the hysteresis margin). Infeasibility is 0 for an option that keeps up
        # (the held one within its band), else 1 + its bottleneck in frame periods: when nothing
        # keeps up the option closest to keeping up is taken rather than always local. An offload
        # that lacks target capacity is still refused by the capacity constraint.
        period_s = edge.frame_period_s
        h = self.hysteresis

        def infeasibility(o: OptionCost) -> float:
            return 0.0 if o.feasible else 1.0 + min(o.bottleneck_s / period_s, 1e6)

        keys: list[Key] = []
        demands: list[float] = []
        for o in opts:
            if o.placement == gate.current:
                held = 0.0 if gate.current_ok else infeasibility(o) * (1.0 - h)
                keys.append((0.0, held, o.cost * (1.0 - h)))
                # Within the band the held target keeps it with 1/(1 + h) of the rate spare
                # (``_holds_up``): the capacity constraint asks no more of it.
                demands.append(edge.fps_target / (1.0 + h) if gate.current_ok else edge.fps_target)
            else:
                keys.append((0.0 if o.placement in gate.allowed else 1.0, infeasibility(o), o.cost))
                demands.append(edge.fps_target)
        return [
            (key, o.target_id, i, fps)
            for i, (o, key, fps) in enumerate(zip(opts, keys, demands, strict=True))
        ]

    def _overloaded_offloads(
        self,
        edges: Sequence[EdgeObservation],
        options: Sequence[Sequence[OptionCost]],
        chosen: list[int],
        targets: Sequence[TargetObservation],
        gates: Sequence[_Gate],
    ) -> list[int]:
        """For an edge left with no placement that keeps up, allow a target without enough spare
        capacity when it is still closer to keeping up: it then delivers ``spare_fps``, i.e.
        one frame per ``1/spare_fps``, against the chosen option's bottleneck (the current
        placement's discounted by the hysteresis margin). Targets' spare shrinks as they are
        used, so capacity is still shared out, and a full target (no spare) is never taken.
        Only switches the gate allows are considered. Edges that hold an offload now go first,
        so that the spare capacity they use stays theirs (hysteresis across edges: an edge that
        reports later does not take a session that is open, and a not-yet-open one is not
        taken from the edge that was just told to open it)."""
        used: dict[str, float] = {}
        for edge, opts, j in zip(edges, options, chosen, strict=True):
            if opts[j].target_id is not None:
                used[opts[j].target_id] = used.get(opts[j].target_id, 0.0) + edge.fps_target
        spare = {t.target_id: t.spare_fps for t in targets}

        def holds_offload(k: int) -> bool:
            cur = gates[k].current
            return cur is not None and any(o.placement == cur and o.target_id is not None for o in options[k])

        for k in sorted(range(len(edges)), key=lambda k: not holds_offload(k)):
            edge, opts = edges[k], options[k]
            picked = opts[chosen[k]]
            if picked.feasible or (picked.placement == gates[k].current and gates[k].current_ok):
                continue
            margin = (1.0 - self.hysteresis) if picked.placement == gates[k].current else 1.0
            best_j, best_s = chosen[k], picked.bottleneck_s * margin
            for j, o in enumerate(opts):
                if o.target_id is None or j == chosen[k] or o.placement not in gates[k].allowed:
                    continue
                left = spare.get(o.target_id, 0.0) - used.get(o.target_id, 0.0)
                if left <= 0:
                    continue
                effective_s = max(o.bottleneck_s, 1.0 / left)
                if o.placement == gates[k].current:
                    effective_s *= 1.0 - self.hysteresis
                if effective_s < best_s:
                    best_j, best_s = j, effective_s
            if best_j != chosen[k]:
                if picked.target_id is not None:
                    used[picked.target_id] -= edge.fps_target
                tid = opts[best_j].target_id
                assert tid is not None
                used[tid] = used.get(tid, 0.0) + edge.fps_target
                chosen[k] = best_j
        return chosen

    def _current_option(self, edge_id: str, opts: Sequence[OptionCost]) -> OptionCost | None:
        placement = self._placement.get(edge_id)
        return next((o for o in opts if o.placement == placement), None)

    def _record_switch(self, edge_id: str, previous: str | None, new: str, now_s: float) -> None:
        """Back-off: a switch back to the placement left less than ``flap_window_s`` ago doubles
        the dwell time; a placement held for ``flap_window_s`` resets it."""
        dwell = self.dwell_s(edge_id)
        if previous is not None:
            held_s = now_s - self._held_since_s.get(edge_id, now_s)
            left = self._left.get(edge_id)
            # The window stretches with the dwell, so that a backed-off edge still counts its
            # switch-backs; each full window held halves the dwell again (forgets slowly).
            window_s = max(self.flap_window_s, 2.0 * dwell)
            if left is not None and left[0] == new and now_s - left[1] < window_s:
                dwell = min(self.max_dwell_s, max(dwell, self.min_dwell_s, 0.5) * 2.0)
                self.switch_backs += 1
            else:
                dwell = max(self.min_dwell_s, dwell / 2.0 ** int(held_s // window_s))
            self._left[edge_id] = (previous, now_s)
            self.switches += 1
        self._dwell_s[edge_id] = dwell
        self._placement[edge_id] = new
        self._held_since_s[edge_id] = now_s
        for key in [k for k in self._better_since if k[0] == edge_id]:
            del self._better_since[key]

    def _decision(
        self, edge: EdgeObservation, opts: Sequence[OptionCost], chosen: OptionCost, now_s: float, gate: _Gate
    ) -> Decision:
        previous = self._placement.get(edge.edge_id)
        current = self._current_option(edge.edge_id, opts)
        changed = previous != chosen.placement
        if changed:
            self._record_switch(edge.edge_id, previous, chosen.placement, now_s)
        held_since_s = self._held_since_s[edge.edge_id]

        feasible = [o for o in opts if o.feasible]
        best = min(feasible, key=lambda o: o.cost) if feasible else opts[0]
        if not chosen.feasible and not (chosen.placement == gate.current and gate.current_ok):
            reason = (
                f"no feasible placement, local fallback: {chosen.reason}"
                if chosen.placement == LOCAL
                else f"no feasible placement, {chosen.placement} is closest to keeping up: {chosen.reason}"
            )
            if not changed and gate.why:
                reason += f" (held: {gate.why})"
        elif previous is None:
            reason = f"first decision: {chosen.placement} at cost {chosen.cost:.4g}"
            if best.placement != chosen.placement:
                reason += f" ({best.placement} at {best.cost:.4g} lacks capacity)"
        elif changed:
            if current is None:
                reason = f"switched from {previous}: its target is gone"
            elif not gate.current_ok:
                reason = f"switched from {previous}: it became infeasible ({current.reason})"
            elif chosen.cost < current.cost:
                saving = 1.0 - chosen.cost / current.cost
                reason = (
                    f"switched from {previous}: {chosen.cost:.4g} is {saving:.0%} cheaper "
                    f"than {current.cost:.4g}"
                )
            else:
                reason = f"switched from {previous}: its target's capacity went to other edges"
        elif best.placement != chosen.placement and best.cost < chosen.cost:
            if gate.why and best.placement not in gate.allowed:
                reason = (
                    f"held {chosen.placement}: {gate.why} ({best.placement} costs {best.cost:.4g} "
                    f"vs {chosen.cost:.4g})"
                )
            elif best.cost >= chosen.cost * (1.0 - self.hysteresis):
                reason = (
                    f"held {chosen.placement}: {best.placement} at {best.cost:.4g} is not more than "
                    f"{self.hysteresis:.0%} cheaper than {chosen.cost:.4g}"
                )
            else:
                reason = f"held {chosen.placement}: {best.placement} lacks capacity"
        else:
            reason = f"kept {chosen.placement}: cheapest feasible at {chosen.cost:.4g}"

        dvfs = None
        if chosen.placement == LOCAL:
            profile = edge.profile
            t_exec_top_s = edge.t_exec_local_s * edge.current_frequency_hz / profile.top_level.frequency_hz
            # Local work's latency is its execution: with a latency limit, that is a deadline too.
            deadline_s = edge.frame_period_s
            if self.max_latency_s is not None:
                deadline_s = min(deadline_s, self.max_latency_s)
            dvfs = choose_dvfs_level(profile, t_exec_top_s, deadline_s)
        return Decision(
            edge_id=edge.edge_id,
            placement=chosen.placement,
            cost=chosen.cost,
            option=chosen,
            costs_by_option={o.placement: o.cost for o in opts},
            reason=reason,
            dvfs=dvfs,
            changed=changed,
            held_since_s=held_since_s,
            options=tuple(opts),
        )


@dataclass(frozen=True)
class _Gate:
    """One edge's switching gate for one decision: its current placement (None at first), whether
    that still counts as keeping up (within the hysteresis band), the placements it may take now,
    and why a better one is held back (empty when none is)."""

    current: str | None
    current_ok: bool
    allowed: frozenset[str]
    why: str
