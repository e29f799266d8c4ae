"""The scheduler service: telemetry in, one placement decision per edge out.

It turns each node's telemetry into the policy's observations (``scheduler.policy``), decides
every ``decide_interval_s`` and publishes a ``Decision`` on ``…/decision/<edge_id>`` whenever the
placement changes, and as a heartbeat every few seconds otherwise, so that a restarted edge
learns its placement quickly. A node whose liveliness token goes away (killed, cut off) is
forgotten at once and the placements are decided again then, not when its telemetry goes stale.

Every change is logged with the cost terms of every option (latency, energy, cost, bottleneck,
feasibility) and the smoothed measurements they came from, so that a placement can be explained
from the log alone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import zenoh

from proto import Decision, ProtoError, Telemetry, decode, encode
from proto.keys import node_id_from_key
from scheduler.policy import Decision as PolicyDecision
from scheduler.policy import EdgeObservation, Scheduler, TargetObservation, Weights, is_step
from scheduler.profiles import DeviceProfile, ProfileError, load_profile
from services.config import Settings
from services.runtime import BLOCK, Node

HEARTBEAT_S = 2.0
# A node whose clock is further than this off from ours is named in the log (once while it lives).
CLOCK_WARN_S = 1.0
# Telemetry samples over which a node's clock offset is the smallest arrival - stamp.
CLOCK_WINDOW = 10
# Until an edge has measured a real transfer, assume a modest Wi-Fi link rather than none.
DEFAULT_LINK_BPS = 50e6
# Compressed bytes of one offloaded 640x480 frame (JPEG colour + PNG depth), measured on the
# 7-Scenes data; only until the edge reports its own measured size (it measures it on its first
# frame, whatever its placement).
DEFAULT_FRAME_BYTES = 400_000.0
# A frame's share of its fragment's bytes, against its compressed frame, until the edge has
# measured it: fragments carry whole TSDF blocks with colour, so at 160x120 and 2 cm they cost
# about 5x the frame's JPEG+PNG (the placement bench here: 14.7 MB of fragments for 80 frames
# against 2.3 MB of offloaded frames); a prior that favours offloading on slow links.
FRAGMENT_TO_FRAME_BYTES = 5.0
# Per-frame track + fuse time on the bench host (320x240, design notes), for unmeasured nodes.
BENCH_FRAME_S = 0.06
BENCH_FRAME_PX = 320 * 240
# How that time scales with a frame's pixels below 320x240, t ∝ px^0.45: the edge pipeline on the
# placement bench's settings took 27.2 ms a frame at 160x120 and 50.4 ms at 320x240 here (mean of
# 59 frames of the synthetic room each). Above 320x240 it does not grow: tracking and fusion run
# at most 320 px wide (``track_width_px``, ``integrate_width_px``; 52.3 ms at 640x480).
FRAME_PX_EXPONENT = 0.45
# Measured values are priced within these bounds: a rate of 1e-305 bit/s (finite, so the schema
# takes it) made one edge's transfer time infinite, and that raised out of every decision round.
MIN_RATE_BPS = 1e3
MAX_FRAME_S = 3600.0
# Telemetry of a node whose liveliness token went is ignored for this long (samples it sent
# before it went arrive after the DELETE and made a dead cloud a target again, timed as fresh);
# a node still reporting after it is alive (its token's return went unheard), as is one whose
# token comes back.
LOST_QUIET_S = 3.0
MAX_BAD_PROFILES = 64  # profile names that did not load, kept to be named once each
MAX_LOGGED_REFUSALS = 64  # telemetry refusals (key, kind) logged once each
FIXED_PEER_WARN_S = 10.0  # a fixed placement's peer unheard this long is named in the log


def _rate(value: float | None, default: float | None) -> float | None:
    """A measured rate to price with (0 or None: not measured, ``default``), at least MIN_RATE_BPS."""
    return max(MIN_RATE_BPS, value) if value else default


def _exec_s(tel: Telemetry, task: str) -> float:
    """A measured time in seconds (0: not measured), at most MAX_FRAME_S."""
    return min(MAX_FRAME_S, tel.exec_ms.get(task, 0.0) / 1e3)


def _round_trip_s(tel: Telemetry) -> float:
    """An offload's round trip: the kernel's to the edge's router where it has one (a real or
    tc-shaped uplink), else the time from a fragment's put to its acknowledgement (which also
    holds the fragment's transfer and the cloud's store), else 0."""
    if tel.router_rtt_ms is not None:
        return min(MAX_FRAME_S, tel.router_rtt_ms / 1e3)
    return min(MAX_FRAME_S, (tel.rtt_ms or 0.0) / 1e3)


def _prior_frame_s(prof: DeviceProfile, frame_px: int | None = None) -> float:
    """Per-frame time of a node that has measured nothing yet, for frames of ``frame_px`` pixels
    (unknown: 320x240): the bench host's, scaled by the profile's relative speed but never faster
    than the host the timings came from (a profile's speed is a benchmark ratio; an emulated
    device runs on this host), so that an unmeasured target is not preferred to a measured one
    on a promise."""
    scale = (min(frame_px or BENCH_FRAME_PX, BENCH_FRAME_PX) / BENCH_FRAME_PX) ** FRAME_PX_EXPONENT
    t = BENCH_FRAME_S * scale
    return max(t, prof.scaled_time_s(t))


class SchedulerNode(Node):
    role = "scheduler"

    def __init__(self, settings: Settings) -> None:
        ss = settings.scheduler
        super().__init__(settings, ss.id, "scheduler")
        self.policy = Scheduler(
            Weights(alpha=ss.alpha, beta=ss.beta),
            stale_after_s=ss.stale_after_s,
            hysteresis=ss.hysteresis,
            min_dwell_s=ss.min_dwell_s,
            relays=ss.relays,
        )
        self.limits = settings.limits()
        self._profiles: dict[str, DeviceProfile] = {}
        self._bad_profiles: dict[str, str] = {}  # profile names that did not load, and why
        self._refusals_logged: set[tuple[str, str]] = set()  # (see _on_telemetry)
        self._fixed_peer_unheard_since: float | None = None  # (see _publish_fixed)
        self._fixed_peer_warned = False
        self._lost: dict[str, float] = {}  # nodes whose token went, and when (LOST_QUIET_S)
        self.telemetry_after_lost = 0
        self._unpriced_warned: dict[str, str] = {}
        # Pixels a frame of each edge with frames left, and the targets priced by the prior
        # (no frame measured yet) with their last telemetry: see _refresh_priors.
        self._edge_px: dict[str, int] = {}
        self._unmeasured: dict[str, tuple[Telemetry, DeviceProfile]] = {}
        self._prior_px: int | None = None
        self._lock = threading.Lock()
        self._decide_now = threading.Event()  # a node lost or a new edge: decide before the interval
        # Decisions are numbered on from the wall clock's milliseconds at start: an edge takes
        # only a decision numbered above the last it took (a late or repeated one is ignored),
        # so a restarted scheduler's numbers must lie above its predecessor's (they do while it
        # sent fewer than 1000 decisions a second; it sends about one per edge every 2 s).
        self._seq = time.time_ns() // 1_000_000
        self._last_sent: dict[str, tuple[str, float]] = {}
        self.dvfs: dict[str, dict[str, Any] | None] = {}
        self.telemetry_received = 0
        self.telemetry_rejected = 0
        self.decisions_published = 0
        self.placements: dict[str, str] = {}
        self.changes = 0
        self.nodes_lost = 0
        # Per node: its last samples' arrival - stamp; our clock less its own is their minimum.
        self._clock_samples: dict[str, deque[float]] = {}
        self._last_mapped_s: dict[str, float] = {}  # each node's latest sample, on our clock
        self._clock_warned: set[str] = set()  # named in the log (again after it was lost)

    def _profile(self, name: str, node_id: str) -> DeviceProfile | None:
        """The named profile (a shipped one, or a TOML file on this scheduler's host); one that
        does not load is named in the log once, and its node is not scheduled."""
        if name in self._profiles:
            return self._profiles[name]
        if name in self._bad_profiles:
            return None
        try:
            self._profiles[name] = load_profile(name)
        except (ProfileError, OSError, ValueError) as e:  # (a file unreadable, or not text)
            if len(self._bad_profiles) >= MAX_BAD_PROFILES:
                return None  # (named in telemetry: a node sending new names each time is not kept)
            self._bad_profiles[name] = str(e)
            self.log.warning(
                "%s's device profile %r does not load here: %s (it is not scheduled; a profile file "
                "must be on the scheduler's host too, at the same path)",
                node_id,
                name,
                e,
            )
            return None
        return self._profiles[name]

    def _our_time(self, node_id: str, stamp_s: float) -> float:
        """A node's telemetry stamp on this scheduler's clock.

        The node's clock may be off from ours (another host): staleness and smoothing compare
        with our own now. Its offset is the smallest ``arrival - stamp`` of its last
        ``CLOCK_WINDOW`` samples (the one with the least transit): the samples keep the node's
        own spacing (a backlog that arrives at once is still weighted by when it was measured,
        and counts as old), and one that arrives is never timed later than its arrival. A clock
        stepped forward is followed at once; one stepped back (or a node restarted with a clock
        further behind) would map a sample before the one held, which Zenoh's in-order delivery
        rules out otherwise: the window then starts again from that sample."""
        received_s = time.time()
        window = self._clock_samples.setdefault(node_id, deque(maxlen=CLOCK_WINDOW))
        window.append(received_s - stamp_s)
        offset_s = min(window)
        last_s = self._last_mapped_s.get(node_id)
        if last_s is not None and stamp_s + offset_s < last_s:
            window.clear()
            window.append(received_s - stamp_s)
            offset_s = received_s - stamp_s
        self._last_mapped_s[node_id] = stamp_s + offset_s
        if abs(offset_s) > CLOCK_WARN_S and node_id not in self._clock_warned:
            self._clock_warned.add(node_id)
            self.log.warning(
                "%s's clock is %.1f s %s this scheduler's (its telemetry is re-timed)",
                node_id,
                abs(offset_s),
                "behind" if offset_s > 0 else "ahead of",
            )
        return stamp_s + offset_s

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            tel = decode(sample.payload.to_bytes(), Telemetry, limits=self.limits)
            # A node speaks only for itself: under access control its own key is all it may put,
            # but the payload names the node (one edge could else remove another from
            # scheduling, price the cloud out, or offer a fast peer that does not exist).
            if node_id_from_key(key) != tel.node_id:
                raise ProtoError(f"it says it is from {tel.node_id}")
            if (tel.role == "cloud") != (tel.node_id == self.settings.cloud.id):
                raise ProtoError(
                    f"role {tel.role} from {tel.node_id} (the cloud is {self.settings.cloud.id})"
                )
        except ProtoError as e:
            self.telemetry_rejected += 1
            said = (key, str(e).split(":", 1)[0])  # (once per key and kind: it comes every second)
            if said not in self._refusals_logged and len(self._refusals_logged) < MAX_LOGGED_REFUSALS:
                self._refusals_logged.add(said)
                self.log.warning("refused telemetry on %s: %s", key, e)
            return
        self.telemetry_received += 1
        prof = self._profile(tel.profile, tel.node_id)
        if prof is None:
            return
        try:
            with self._lock:  # (a node lost meanwhile is forgotten under it: not re-added after)
                lost_s = self._lost.get(tel.node_id)
                if lost_s is not None:
                    if time.time() - lost_s < LOST_QUIET_S:
                        self.telemetry_after_lost += 1  # sent before its token went
                        return
                    del self._lost[tel.node_id]  # it goes on reporting: it is alive
                tel = tel.model_copy(update={"unix_s": self._our_time(tel.node_id, tel.unix_s)})
                if tel.role == "edge":
                    # A new edge waits for its first decision (services.edge): decide at once.
                    if tel.frames_left != 0 and tel.node_id not in self.policy.edges:
                        self._decide_now.set()
                    if tel.frames_left == 0:
                        # Nothing left to place (an idle peer, a finished camera): a target only.
                        self.policy.remove_edge(tel.node_id)
                        self._edge_px.pop(tel.node_id, None)
                    else:
                        held = self.policy.edges.get(tel.node_id)
                        if held is not None and self._link_stepped(held, tel):
                            self._decide_now.set()  # a link step is acted on now, not next round
                        self.policy.update_edge(self._edge_obs(tel, prof))
                        if tel.frame_px:
                            self._edge_px[tel.node_id] = tel.frame_px
                    if self.settings.scheduler.peers:
                        self._update_target(tel, prof)
                elif tel.role == "cloud":
                    self._update_target(tel, prof)
                self._refresh_priors()
        except ValueError as e:
            self.log.warning("telemetry from %s not usable: %s", tel.node_id, e)

    def _update_target(self, tel: Telemetry, prof: DeviceProfile) -> None:
        """``tel``'s node as a target; one that has measured no frame yet is priced with the
        prior for the frames it would be sent, and remembered so that the price can follow them."""
        obs = self._target_obs(tel, prof, self._prior_px)
        if tel.exec_ms.get("frame"):
            self._unmeasured.pop(tel.node_id, None)
        else:
            self._unmeasured[tel.node_id] = (tel, prof)
        self.policy.update_target(obs)

    def _target_obs(self, tel: Telemetry, prof: DeviceProfile, prior_px: int | None) -> TargetObservation:
        """An edge's telemetry as a peer target, the cloud's as the cloud."""
        return (self._peer_obs if tel.role == "edge" else self._cloud_obs)(tel, prof, prior_px)

    def _refresh_priors(self) -> None:
        """Targets that have measured nothing are priced for the largest frames an edge with
        frames left sends (the prior scales with pixels: 160x120 frames take half the time of
        320x240). When that size changes, their held prices are replaced, not smoothed: an edge is
        decided for as soon as it first reports, before an idle peer reports again. Priced for
        320x240 (60 ms, 16.7 fps), an idle peer looked short of two 160x120 cameras' 20 fps that
        it fuses with time to spare, and one of them was sent elsewhere for the whole run
        (two-edges-one-idle-peer)."""
        px = max(self._edge_px.values(), default=None)
        if px == self._prior_px:
            return
        self._prior_px = px
        for node_id, (tel, prof) in self._unmeasured.items():
            if node_id in self.policy.targets:
                self.policy.remove_target(node_id)
                self.policy.update_target(self._target_obs(tel, prof, px))

    def _link_stepped(self, held: EdgeObservation, tel: Telemetry) -> bool:
        """The edge's measured uplink or local-network rate moved by the policy's step ratio
        or more against the one held (which the policy then takes at once, unsmoothed)."""
        pairs = ((held.link_rate_bps, tel.link_rate_bps), (held.lan_rate_bps, tel.lan_rate_bps))
        return any(is_step(old, new, self.policy.step_ratio) for old, new in pairs)

    @staticmethod
    def _edge_obs(tel: Telemetry, prof: DeviceProfile) -> EdgeObservation:
        """The policy's view of an edge from its telemetry.

        Times are the edge's own measurements on its own CPU (an emulated weak device is
        throttled, so it measures slow); only a device that has measured nothing yet gets the
        bench host's frame time scaled by its profile's relative speed.
        """
        frame_s = _exec_s(tel, "frame") or _prior_frame_s(prof, tel.frame_px)
        frame_bytes = tel.offload_frame_bytes or DEFAULT_FRAME_BYTES
        frag_bpf = tel.fragment_bytes_per_frame
        if frag_bpf is None:
            frag_bpf = FRAGMENT_TO_FRAME_BYTES * frame_bytes
        return EdgeObservation(
            edge_id=tel.node_id,
            profile=prof,
            fps_target=tel.fps_target or 30.0,
            t_exec_local_s=frame_s,
            current_frequency_hz=prof.top_level.frequency_hz,
            frame_bytes_offload=frame_bytes,
            fragment_bytes_per_frame=frag_bpf,
            link_rate_bps=_rate(tel.link_rate_bps, DEFAULT_LINK_BPS),
            rtt_s=_round_trip_s(tel),
            battery_pct=tel.battery_pct,
            unix_s=tel.unix_s,
            t_encode_s=_exec_s(tel, "encode"),
            lan_rate_bps=_rate(tel.lan_rate_bps, None),
        )

    @staticmethod
    def _peer_obs(tel: Telemetry, prof: DeviceProfile, prior_px: int | None = None) -> TargetObservation:
        """An edge as a peer target: its capacity is its measured frame rate less its own camera's
        while it has frames left, whatever its placement now: a peer that takes another edge's
        frames fuses its own frames itself (``policy._no_offload_chains``). Counting the camera
        only while it fused locally offered an edge that offloaded because it could not keep up
        as a peer, and the assignment then made it fuse its own frames and two others' (4 edges
        on this host: one of them served two while its own camera dropped 216 of 240 frames)."""
        frame_s = _exec_s(tel, "frame") or _prior_frame_s(prof, prior_px)
        own_busy = tel.frames_left != 0  # None: a live camera, which has no last frame
        return TargetObservation(
            target_id=tel.node_id,
            kind="peer",
            profile=prof,
            capacity_fps=1.0 / max(frame_s, 1e-3),
            load_fps=(tel.fps_target or 30.0) if own_busy else 0.0,
            # Frames reach a peer over the local network; the origin's side of it is measured.
            link_rate_bps=_rate(tel.lan_rate_bps, 1e9),
            t_exec_s_per_frame=frame_s,
            unix_s=tel.unix_s,
            # What it can forward frames to the cloud over (cloud-via:<id>): measured, or none.
            uplink_bps=_rate(tel.link_rate_bps, None),
        )

    @staticmethod
    def _cloud_obs(tel: Telemetry, prof: DeviceProfile, prior_px: int | None = None) -> TargetObservation:
        per_frame_s = _exec_s(tel, "frame")
        # No offloaded frame measured yet: the bench host's frame time scaled by the profile.
        if per_frame_s <= 0:
            per_frame_s = _prior_frame_s(prof, prior_px)
        return TargetObservation(
            target_id=tel.node_id,
            kind="cloud",
            profile=prof,
            capacity_fps=max(1.0, 1.0 / per_frame_s),
            load_fps=0.0,
            link_rate_bps=tel.link_rate_bps or 1e9,
            t_exec_s_per_frame=per_frame_s,
            unix_s=tel.unix_s,
        )

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        """A node's liveliness token went away: forget it now and decide again at once (and take
        no telemetry from it for LOST_QUIET_S, or until its token is back)."""
        try:
            node_id = node_id_from_key(str(sample.key_expr))
        except ProtoError:
            return
        if sample.kind != zenoh.SampleKind.DELETE:
            with self._lock:
                self._lost.pop(node_id, None)
            return
        with self._lock:
            self._lost[node_id] = time.time()
            known = node_id in self.policy.targets or node_id in self.policy.edges
            self.policy.remove_target(node_id)
            self.policy.remove_edge(node_id)
            self._edge_px.pop(node_id, None)
            self._unmeasured.pop(node_id, None)
            self._clock_samples.pop(node_id, None)  # a restarted node's clock is measured anew
            self._last_mapped_s.pop(node_id, None)
            self._clock_warned.discard(node_id)
            self._refresh_priors()
        if known:
            self.nodes_lost += 1
            self.log.warning("%s lost its liveliness: forgotten, deciding again", node_id)
            # Not from here: a put inside a liveliness callback can block Zenoh's own thread.
            self._decide_now.set()

    def _log_decision(self, d: PolicyDecision, obs: EdgeObservation | None) -> None:
        """The cost terms behind a decision: INFO when it changes the placement, else DEBUG."""
        level = logging.INFO if d.changed else logging.DEBUG
        if not self.log.isEnabledFor(level):
            return
        terms = "; ".join(
            f"{o.placement}: C={o.cost:.4g} L={o.latency_s * 1e3:.3g}ms E={o.energy_j:.4g}J "
            f"bottleneck={o.bottleneck_s * 1e3:.3g}ms {'ok' if o.feasible else 'infeasible'}"
            for o in (d.options or (d.option,))
        )
        measured = (
            f"t_exec={obs.t_exec_local_s * 1e3:.3g}ms encode={obs.t_encode_s * 1e3:.3g}ms "
            f"link={obs.link_rate_bps / 1e6:.3g}Mbit/s frame={obs.frame_bytes_offload / 1e3:.3g}kB"
            if obs is not None
            else ""
        )
        self.log.log(
            level,
            "decision %s -> %s (%s) | %s | smoothed %s | dwell %.3g s",
            d.edge_id,
            d.placement,
            d.reason,
            terms,
            measured,
            self.policy.dwell_s(d.edge_id),
        )

    def _decide_loop(self) -> None:
        """Decide every ``decide_interval_s``, or at once when a node was lost or a new edge
        reported."""
        interval = self.settings.scheduler.decide_interval_s
        while not self.stop.is_set():
            self._decide_now.wait(interval)
            self._decide_now.clear()
            if self.stop.is_set():
                return
            try:
                self._decide()
            except Exception:  # one bad decision round must not end the scheduler
                self.log.exception("decision failed")

    def _decide(self) -> None:
        assert self.session is not None
        now = time.time()
        fixed = self.settings.scheduler.fixed_placement
        if fixed is not None:
            self._publish_fixed(fixed, now)
            return
        with self._lock:
            decisions = self.policy.decide(now)
            held = self.policy.edges
            unpriced = dict(self.policy.unpriced)
        for eid, why in unpriced.items():
            if self._unpriced_warned.get(eid) != why:
                self._unpriced_warned[eid] = why
                self.log.warning("%s not decided: its telemetry cannot be priced (%s)", eid, why)
        for eid, d in decisions.items():
            self._log_decision(d, held.get(eid))
            last = self._last_sent.get(eid)
            if last is not None and last[0] == d.placement and now - last[1] < HEARTBEAT_S:
                continue
            if last is not None and last[0] != d.placement:
                self.changes += 1
            msg = Decision(
                edge_id=eid,
                placement=d.placement,
                seq=self._next_seq(),
                unix_s=now,
                reason=d.reason[:500],
                costs={k: float(v) for k, v in d.costs_by_option.items()},
                dvfs_level=d.dvfs.level_index if d.dvfs else None,
                frequency_hz=d.dvfs.frequency_hz if d.dvfs else None,
            )
            self.session.put(self.keys.decision(eid), encode(msg), congestion_control=BLOCK)
            self.dvfs[eid] = None
            if d.dvfs is not None:
                self.dvfs[eid] = {
                    "level": d.dvfs.level_index,
                    "frequency_hz": d.dvfs.frequency_hz,
                    "meets_deadline": d.dvfs.meets_deadline,
                    "energy_j_per_frame": d.dvfs.energy_j,
                    "energy_top_j_per_frame": d.dvfs.energy_top_j,
                    "saved_j_per_frame": d.dvfs.saved_j,
                }
            self._last_sent[eid] = (d.placement, now)
            self.placements[eid] = d.placement
            self.decisions_published += 1

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _publish_fixed(self, placement: str, now: float) -> None:
        """The configured placement for every edge heard from; ``peer:<id>`` (or
        ``cloud-via:<id>``) only once that peer's telemetry shows it is up (its subscriptions are
        declared before it reports), and ``local`` for the peer itself, so that no frame is sent
        to a peer not yet listening."""
        assert self.session is not None
        with self._lock:
            edges = list(self.policy.edges)
            heard = set(self.policy.targets)  # every edge that reports is a peer target
        peer = None
        for prefix in ("peer:", "cloud-via:"):
            if placement.startswith(prefix):
                peer = placement[len(prefix) :]
        if peer is not None and peer in heard:
            self._fixed_peer_unheard_since, self._fixed_peer_warned = None, False
        elif peer is not None and edges:
            # A misspelt or absent peer left every edge local without a word.
            first = self._fixed_peer_unheard_since = self._fixed_peer_unheard_since or now
            if now - first >= FIXED_PEER_WARN_S and not self._fixed_peer_warned:
                self._fixed_peer_warned = True
                self.log.warning(
                    "scheduler.fixed_placement %s: %s for %.0f s (targets: %s); every edge fuses "
                    "locally until it is one",
                    placement,
                    f"no telemetry from {peer}"
                    if self.settings.scheduler.peers
                    else "scheduler.peers is off",
                    now - first,
                    ", ".join(sorted(heard)) or "none",
                )
        for eid in edges:
            effective = placement
            if peer is not None and (peer == eid or peer not in heard):
                effective = "local"
            last = self._last_sent.get(eid)
            if last is not None and last[0] == effective and now - last[1] < HEARTBEAT_S:
                continue
            if last is not None and last[0] != effective:
                self.changes += 1
            msg = Decision(
                edge_id=eid,
                placement=effective,
                seq=self._next_seq(),
                unix_s=now,
                reason="fixed by configuration (scheduler.fixed_placement)"
                + ("" if effective == placement else f"; {placement} not usable yet or for this edge"),
                costs={},
                dvfs_level=None,
                frequency_hz=None,
            )
            self.session.put(self.keys.decision(eid), encode(msg), congestion_control=BLOCK)
            self._last_sent[eid] = (effective, now)
            self.placements[eid] = effective
            self.decisions_published += 1

    def main_loop(self) -> None:
        assert self.session is not None
        sub = self.session.declare_subscriber(self.keys.telemetry_all(), self._on_telemetry)
        alive = self.session.liveliness().declare_subscriber(self.keys.alive_all(), self._on_liveliness)
        decider = threading.Thread(target=self._decide_loop, daemon=True, name="scheduler-decide")
        decider.start()
        self.stop.wait()
        self._decide_now.set()
        decider.join(5.0)
        alive.undeclare()
        sub.undeclare()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            clock_offset_s = {node: min(w) for node, w in self._clock_samples.items() if w}
        return {
            "telemetry_received": self.telemetry_received,
            "telemetry_rejected": self.telemetry_rejected,
            "decisions_published": self.decisions_published,
            "placement_changes": self.changes,
            "placement_switch_backs": self.policy.switch_backs,
            "nodes_lost": self.nodes_lost,
            # Samples a node sent before its token went, arriving after (ignored: LOST_QUIET_S).
            "telemetry_after_lost": self.telemetry_after_lost,
            "edges_unpriced": dict(self.policy.unpriced),
            "profiles_not_loaded": dict(self._bad_profiles),
            "placements": dict(self.placements),
            # The DVFS level chosen for each edge's local work and its modelled energy per frame
            # period against the top level (None while offloading). The edges report their
            # energy at the top level: nothing here sets a CPU frequency.
            "dvfs": dict(self.dvfs),
            # Each node's clock offset: our clock less its own, the smallest arrival - stamp of
            # its last telemetry samples (so the least transit); its telemetry is re-timed by it.
            "telemetry_clock_offset_s": clock_offset_s,
        }
