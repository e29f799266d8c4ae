"""The edge service: reads its camera (or a dataset), runs the edge pipeline, ships fragments.

Fragments are published with congestion control BLOCK (never dropped by Zenoh), kept in an
outbox until the cloud acknowledges them, and re-sent when no ack arrives within
``ack_timeout_s``. The edge follows the scheduler's decision for its key (``local``, ``cloud``,
``peer:<edge>`` or ``cloud-via:<edge>``) and reports telemetry every ``telemetry_interval_s``.

As a peer, an edge also fuses frames that other edges offload to it (``services.offload_worker``,
the cloud's code) and publishes the fragments under its own relay key for the origin's stream,
and forwards to the cloud, over its own uplink, the frames of an edge placed ``cloud-via:<it>``.

Handovers that lose nothing:

* The last frame of the stream is always fused here (the edge switches to local for it), so
  the stream's ``final`` fragment comes from this edge's own outbox and reaches the cloud
  exactly once (re-sent until acknowledged) whatever the placement was at the end.
* While offloading, every packet sent since the last durable fragment of the session is kept
  (an :class:`Outbox`, spilled to disk past its memory bound). The target reports each fragment
  it hands on (``OffloadProgress``: which packets it holds, the pose of its last frame); a
  fragment is durable once the cloud stored it (the cloud's own, at once; a peer's, when the
  cloud acks the relayed fragment). When the target goes away (its liveliness token is lost,
  or it does not answer the session's end in ``offload_done_timeout_s``, or answers that it does
  not know the session) the edge falls back to local: it resumes from the last durable point
  and re-processes the kept packets itself, numbering fragments on from there, so that the
  cloud gets every frame once; the session's partial fragment, which died with the target, is
  rebuilt here. No end is sent for an abandoned session (the target must not flush its part).
  An edge cut off from its router (a client hears of no liveliness change then) treats its
  target as gone the same way, and offloads again once the router is back.
  A target that is still there but missed packets (sent into a router outage) takes in none
  after the first one missing and answers the end with how many it took in
  (``OffloadDone.packets_processed``); the edge re-processes the rest from there the same way.

Emulated conditions (benchmarks and tests): ``link_rate_limit_bps`` / ``link_rate_schedule`` put
every payload through a token bucket (:class:`LinkShaper`), so the measured link rate is the
emulated one; ``cpu_share`` stretches every stretch of compute by a sleep of
``busy·(1 − share)/share`` (a duty-cycle throttle: the process computes at full speed for a
``share`` of the wall time), and ``cpu_affinity`` pins the process with ``os.sched_setaffinity``.
The energy model's execution time is the compute thread's CPU time divided by ``share`` (what
the slower device would be busy), not the wall time, which on a shared host also counts the
other processes that held the cores meanwhile.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from edge_node.offload import FrameDecodeError, decode_frame, encode_frame
from edge_node.pipeline import EdgePipeline
from edge_node.sources import SourceError, open_source
from edge_node.sources.live import is_live_spec, open_live
from proto import (
    Ack,
    Decision,
    Fragment,
    FramePacket,
    OffloadDone,
    OffloadEnd,
    OffloadProgress,
    ProtoError,
    RelayGrant,
    StreamHead,
    Telemetry,
    decode,
    encode,
)
from proto.keys import edge_id_from_key, node_id_from_key, parse_peer_done_key
from proto.sealing import load_key, open_sealed, seal
from scheduler.policy import is_step, rate_window
from scheduler.profiles import load_profile
from services.config import Settings
from services.offload_worker import OffloadWorkers
from services.outbox import Outbox
from services.runtime import BLOCK, Node, cpu_load
from services.samples import Samples
from services.tcpinfo import DeliveryRate, endpoint_ports, is_loopback_endpoint

# Size of the link probes an edge sends once at start (large enough to be timed).
PROBE_BYTES = 32 * 1024
# How long a stopped live edge waits for its last fragments' acks before it exits (within a
# container runtime's stop grace period, 10 s by default).
LIVE_STOP_DRAIN_S = 5.0
# After its first measurement (frame 1 tracked) an edge waits this long for the scheduler's
# first decision before frame 2, so that an edge told to offload does not fuse more frames
# itself first (on a weak device each costs several offloaded ones). Telemetry goes out at once
# and the scheduler decides on a new edge's first telemetry, so the wait is a round trip.
FIRST_DECISION_WAIT_S = 0.2
# How often an offload session's end is re-sent while the target has not answered.
END_RESEND_S = 3.0
# How long a peer session's close waits for the cloud to acknowledge the peer's fragments
# (normally well under a second); past it they are left to the peer's re-sends.
PEER_STORED_WAIT_S = 10.0
# A measured link rate this many times above or below the one last reported is a step (a link
# falling from 100 to 2 Mbit/s): it is reported before the next frame, not at the next periodic
# telemetry (the scheduler takes a step of its own ``step_ratio``, 3 by default, at once).
LINK_STEP_RATIO = 3.0
# Timed transfers in a row that step from the reported rate before the estimate drops the older
# ones (scheduler.policy.rate_window): 2, so that one delayed put is not a step; the median of
# the last 5 alone would take 3.
LINK_STEP_SAMPLES = 2
# Without an emulated uplink, how often the kernel's delivery-rate samples of the connection to
# the router are read (services/tcpinfo.py), and how long the start-up probe waits for one.
KERNEL_RATE_SAMPLE_S = 0.25
KERNEL_RATE_PROBE_WAIT_S = 1.0
# Stored seqs an edge remembers before it lets go of those below its open session's first.
ACKED_KEPT = 4096


class LinkError(ValueError):
    """A link emulation setting was invalid."""


class TokenBucket:
    """A rate limit in bits per second on a stream of payloads, like a link's serialiser.

    ``reserve(n)`` takes ``n`` bytes of tokens at once, going into debt when there are fewer:
    the caller must then wait ``debt·8/rate`` seconds, and later callers queue behind that debt,
    so back-to-back payloads leave at the configured rate on average. ``burst_bytes`` is the
    most credit an idle link accumulates (one MTU by default: no burst beyond one packet).
    """

    def __init__(
        self,
        rate_bps: float,
        burst_bytes: int = 1500,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_bps > 0:
            raise LinkError(f"rate_bps must be > 0, got {rate_bps!r}")
        if burst_bytes < 1:
            raise LinkError(f"burst_bytes must be >= 1, got {burst_bytes!r}")
        self.rate_bps = float(rate_bps)
        self.burst_bytes = float(burst_bytes)
        self._clock = clock
        self._tokens = float(burst_bytes)
        self._t = clock()
        self._lock = threading.Lock()

    def _refill(self, now: float) -> None:
        self._tokens = min(self.burst_bytes, self._tokens + (now - self._t) * self.rate_bps / 8.0)
        self._t = now

    def set_rate(self, rate_bps: float) -> None:
        """Change the rate from now on (tokens accrued so far are kept)."""
        if not rate_bps > 0:
            raise LinkError(f"rate_bps must be > 0, got {rate_bps!r}")
        with self._lock:
            self._refill(self._clock())
            self.rate_bps = float(rate_bps)

    def reserve(self, n_bytes: int) -> float:
        """Take ``n_bytes`` of tokens; return how long the caller must wait before sending."""
        if n_bytes < 0:
            raise LinkError(f"n_bytes must be >= 0, got {n_bytes!r}")
        with self._lock:
            self._refill(self._clock())
            self._tokens -= n_bytes
            return max(0.0, -self._tokens * 8.0 / self.rate_bps)

    def take(self, n_bytes: int, sleep: Callable[[float], None] = time.sleep) -> float:
        """Reserve ``n_bytes`` and sleep until they may go; returns the seconds waited."""
        wait_s = self.reserve(n_bytes)
        if wait_s > 0:
            sleep(wait_s)
        return wait_s


class LinkShaper:
    """The emulated uplink of one edge: a token bucket whose rate follows a schedule.

    ``schedule`` is ``[(t_s, bps), ...]`` with ``t_s`` measured from :meth:`start`; before the
    first entry the rate is ``rate_bps``. E.g. ``LinkShaper(100e6, [(12.0, 2e6)])``: 100 Mbit/s
    falling to 2 Mbit/s 12 s into the run.
    """

    def __init__(
        self,
        rate_bps: float,
        schedule: Sequence[tuple[float, float]] = (),
        burst_bytes: int = 1500,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for t_s, bps in schedule:
            if t_s < 0 or not bps > 0:
                raise LinkError(f"schedule entry ({t_s}, {bps}) needs t_s >= 0 and bps > 0")
        self.schedule = sorted((float(t), float(b)) for t, b in schedule)
        self.bucket = TokenBucket(rate_bps, burst_bytes, clock)
        self._clock = clock
        self._base_bps = float(rate_bps)
        self._t0 = clock()

    def start(self) -> None:
        """Start the schedule's clock now (the edge's first frame)."""
        self._t0 = self._clock()
        self.bucket.set_rate(self.rate_at(0.0))

    def rate_at(self, t_s: float) -> float:
        """The scheduled rate ``t_s`` seconds after :meth:`start`."""
        rate = self._base_bps
        for t, bps in self.schedule:
            if t_s >= t:
                rate = bps
        return rate

    def take(self, n_bytes: int) -> float:
        """Wait until ``n_bytes`` may leave at the rate scheduled now; returns seconds waited."""
        rate = self.rate_at(self._clock() - self._t0)
        if rate != self.bucket.rate_bps:
            self.bucket.set_rate(rate)
        return self.bucket.take(n_bytes)


class CpuThrottle:
    """A duty-cycle CPU limit: after ``busy_s`` of compute, stall ``busy_s·(1 − share)/share``.

    The edge then computes for a ``share`` of the wall time, as a device ``1/share`` times
    slower would; the stall counts as execution time (a slow device is busy that long).
    """

    def __init__(self, share: float) -> None:
        if not 0 < share <= 1:
            raise LinkError(f"cpu_share must be in (0, 1], got {share!r}")
        self.share = float(share)
        self.stalled_s = 0.0

    def after(self, busy_s: float) -> float:
        """Stall for the busy time's complement; returns the stall in seconds."""
        if self.share >= 1 or busy_s <= 0:
            return 0.0
        stall = busy_s * (1.0 - self.share) / self.share
        time.sleep(stall)
        self.stalled_s += stall
        return stall


def parse_peer(placement: str) -> str | None:
    """The peer id of a ``peer:<id>`` placement, else ``None``."""
    return placement[len("peer:") :] if placement.startswith("peer:") else None


def parse_via(placement: str) -> str | None:
    """The relaying peer's id of a ``cloud-via:<id>`` placement, else ``None``."""
    return placement[len("cloud-via:") :] if placement.startswith("cloud-via:") else None


@dataclass(frozen=True)
class _Forward:
    """A frame message another edge handed us to forward to the cloud (``cloud-via:<us>``):
    opened (unsealed), checked, and sent on under our relay key by the forwarding thread."""

    origin: str
    data: bytes
    is_frame: bool  # a FramePacket (else the session's OffloadEnd)


class EdgeNode(Node):
    role = "edge"

    def __init__(self, settings: Settings) -> None:
        es = settings.edge
        super().__init__(settings, es.id, es.profile)
        if es.cpu_affinity:
            os.sched_setaffinity(0, set(es.cpu_affinity))
        # A live source (a camera, or a recording replayed like one) delivers frames in real time
        # and drops those the edge is too slow for; it has no length: its stream ends when the
        # device stops or this node is stopped.
        self.live = is_live_spec(es.dataset)
        part = {"start": es.start, "stop": es.stop, "stride": es.stride}
        self.source: Any
        if self.live:
            self.source = open_live(es.dataset, source_kwargs=part)
            if not self.source.has_depth:
                self.source.close()
                raise SourceError(
                    f"{es.dataset} delivers colour only: the edge tracks and fuses depth "
                    "(use an RGB-D device: realsense, k4a, or replay:PATH of an RGB-D recording)"
                )
        else:
            self.source = open_source(es.dataset, **part)
        self.pipeline = EdgePipeline(
            es.id, self.source.intrinsics, es.params, max_fragment_bytes=settings.fragment_bytes_limit()
        )
        self.device = load_profile(es.profile)
        self.limits = settings.limits()
        sl = settings.sealing
        self.seal_key = load_key(sl.key_file) if sl.enabled and sl.key_file is not None else None
        self.seal_s = 0.0  # time spent sealing and opening payloads (E_security = P_active * T)
        # Thread CPU seconds of this device's compute (local frames, encoding, frames served as a
        # peer, sealing), each divided by cpu_share: T_exec of the energy model (see stats()).
        self.exec_cpu_s = 0.0
        self.bytes_sealed = 0
        self._lock = threading.Lock()
        self.outbox = Outbox(es.outbox_memory_bytes, es.spill_dir / es.id)
        # The seqs the cloud has stored, from _acked_floor on (those below are let go: no session
        # asks for them again); _acked_below counts the ones let go.
        self.acked: set[int] = set()
        self._acked_floor = 0
        self._acked_below = 0
        self._acked_prune_at = ACKED_KEPT
        self.bytes_sent = 0
        self.fragment_bytes = 0
        self.resends = 0
        self.ack_rtt_ms = Samples()
        self.link_rate_bps: float | None = None
        self._rate_samples: list[float] = []
        rate = es.link_rate_limit_bps or (es.link_rate_schedule[0][1] if es.link_rate_schedule else None)
        self.shaper = (
            LinkShaper(rate, es.link_rate_schedule, es.link_burst_bytes) if rate is not None else None
        )
        self.lan_shaper = (
            LinkShaper(es.lan_rate_limit_bps, (), es.link_burst_bytes) if es.lan_rate_limit_bps else None
        )
        self.lan_rate_bps: float | None = None
        self._lan_samples: list[float] = []
        # A real uplink (no emulation here): timed puts see Zenoh's queues and the socket's send
        # buffer, not the link (a 2 Mbit/s tc limit timed as about 1 Gbit/s); the kernel's own
        # delivery-rate samples of the connection to the router measure it instead, once it has
        # been busy (``link_rate_source``: "puts" until then, "kernel" after). Not to a router on
        # this host: no network to measure (processes on one host share memory for payloads).
        ports = endpoint_ports([e for e in self.settings.zenoh.connect if not is_loopback_endpoint(e)])
        self.link_monitor: DeliveryRate | None = (
            DeliveryRate(ports) if self.shaper is None and ports else None
        )
        self.link_rate_source = "puts"
        self.router_rtt_ms: float | None = None
        # The rates the last telemetry carried, and whether a measured one has stepped since.
        self._told_rates: tuple[float | None, float | None] = (None, None)
        self._link_stepped = False
        self.throttle = CpuThrottle(es.cpu_share)
        self.placement = "local"
        self.decision_seq = -1
        self.decisions_received = 0
        self.last_decision_unix_s: float | None = None
        self._first_decision = threading.Event()
        self.fallbacks = 0
        # None: not known ahead (a live stream).
        self.frames_total: int | None = 0 if es.serve_only else (None if self.live else len(self.source))
        self.frames_done = 0
        self.frames_seen = 0
        self.frames_resumed = 0  # frames skipped at start: the cloud had them stored
        self.stream_continued = False  # a camera's stream went on after the stored fragments
        self.frames_dropped = 0
        # Acks and offload answers refused: on a key not naming this edge, or from a peer this
        # edge does not offload to (see _on_peer_done).
        self.answers_refused = 0
        self._peers_offloaded_to: set[str] = set()  # (their late answers are not refusals)
        # Frames the cloud or a peer could not track, from its answers to this edge's sessions.
        self.frames_lost_remote = 0
        self.raw_rgbd_bytes = 0
        self.t_run_start = time.time()
        self.t_run_end: float | None = None
        self._pace_offset_s = 0.0
        self.offload_frame_bytes: float | None = None
        self.offload_encode_ms: float | None = None
        # Where the work runs now ("local", "cloud", "peer:<id>" or "cloud-via:<id>"); the scheduler's wish is
        # ``placement``.
        self.mode = "local"
        self.offload_session = 0
        self._offload_seq = 0
        self._pending_seq_start: int | None = None
        self._last_frame: Any = None
        self._done = threading.Event()
        self._done_msg: OffloadDone | None = None
        self.frames_offloaded = 0
        self.frames_to_peer = 0
        # The handover state of the open offload session (see the module docstring).
        self.replay = Outbox(es.outbox_memory_bytes, es.spill_dir / f"{es.id}-replay")
        self._session_ref: tuple[Any, np.ndarray, int] | None = None  # (frame or None, T, seq start)
        self._progress: dict[int, tuple[int, np.ndarray]] = {}  # fragment seq -> (packets before, T)
        self._durable: tuple[int, int, np.ndarray] | None = None  # (packets before, next seq, T)
        self._targets_down: set[str] = set()
        self._down_at: dict[str, float] = {}  # when each node's liveliness token last went
        self._target_lost = threading.Event()
        # cloud-via:<peer>: the relaying peer went away (the cloud did not); from then on the
        # session's messages go to the cloud directly, over our own uplink (``_relayed``).
        self._relay_lost = threading.Event()
        # What this edge last granted a peer to relay (RelayGrant; see _relay_wanted), and the
        # part of an ended peer session still granted until stored: (peer, kind, start, end).
        self._granted: tuple[str, str, int, int | None] | None = None
        self._closing_grant: tuple[str, str, int, int | None] | None = None
        self._grant_lock = threading.Lock()
        self._warned_no_depth = False
        self.frames_replayed = 0
        self.offload_fallbacks = 0
        self.last_offload_fallback = ""  # why the last offload session was taken back here
        self.fragments_remote = 0
        # Per-event times (services.samples: the count and sum of all, the latest ones kept).
        self.local_ms = Samples()  # per local frame, throttle stall included
        self.offload_ms = Samples()  # per offloaded frame: encoding (compute) only
        self.frame_latency_ms = Samples()  # per frame: local work, or encode + uplink
        self.switches = 0
        self.offload_errors = 0
        # As a peer: frames other edges offload here, fused with the cloud's worker code.
        self.peer_inbox: queue.Queue[FramePacket | OffloadEnd] = queue.Queue(maxsize=256)
        self.peer_workers = OffloadWorkers(
            es.params, self._relay, self.log, max_fragment_bytes=settings.fragment_bytes_limit()
        )
        self.peer_ms = Samples()  # per served message, throttle stall included
        self.relay_outboxes: dict[str, Outbox] = {}
        self.relayed_fragments = 0
        self.relay_bytes = 0
        # As a relay (cloud-via:<us>): frames other edges hand us for the cloud, sent on over our
        # uplink by a thread of their own (forwarding is I/O; it must not wait behind fusion).
        self.forward_inbox: queue.Queue[_Forward] = queue.Queue(maxsize=256)
        self.frames_forwarded = 0
        self.forward_bytes = 0
        self.forward_cpu_s = 0.0  # thread CPU of forwarding / cpu_share (part of T_exec)
        self.frames_via_peer = 0

    # -- transport ---------------------------------------------------------------------------
    def _seal(self, key: str, payload: bytes) -> bytes:
        """The payload sealed for ``key`` when sealing is on (bound to the key expression)."""
        if self.seal_key is None:
            return payload
        t0, c0 = time.perf_counter(), time.thread_time()
        out = seal(payload, self.seal_key, key.encode())
        with self._lock:  # sealed on the main thread and the forwarding thread
            self.seal_s += time.perf_counter() - t0
            self.exec_cpu_s += (time.thread_time() - c0) / self.throttle.share
            self.bytes_sealed += len(payload)
        return out

    def _unseal(self, key: str, data: bytes) -> bytes:
        """Inverse of :meth:`_seal`; raises ``SealingError`` (a ProtoError) for what does not open."""
        if self.seal_key is None:
            return data
        t0, c0 = time.perf_counter(), time.thread_time()
        out = open_sealed(data, self.seal_key, key.encode())
        with self._lock:  # opened on Zenoh's callback threads
            self.seal_s += time.perf_counter() - t0
            self.exec_cpu_s += (time.thread_time() - c0) / self.throttle.share
        return out

    def _put(self, key: str, payload: bytes, *, lan: bool = False) -> float:
        """Put one payload through the (emulated) link; returns the seconds it took.

        ``lan``: a frame for a peer edge, over the local network's shaper when one is set (and
        measured as the local network's rate), else over the uplink's.
        """
        assert self.session is not None
        # Without a separate local-network emulation, frames for a peer share the uplink.
        lan = lan and self.lan_shaper is not None
        shaper = self.lan_shaper if lan else self.shaper
        t0 = time.perf_counter()
        if shaper is not None:
            before_bps = shaper.bucket.rate_bps
            shaper.take(len(payload))
            if shaper.bucket.rate_bps != before_bps:  # a scheduled step of the emulated link
                self.log.info(
                    "emulated %s rate now %.3g Mbit/s",
                    "local network" if lan else "uplink",
                    shaper.bucket.rate_bps / 1e6,
                )
        self.session.put(key, payload, congestion_control=BLOCK)
        dt = time.perf_counter() - t0
        with self._lock:  # the forwarding thread puts too
            self.bytes_sent += len(payload)
        kernel = not lan and self.link_rate_source == "kernel"
        if dt > 0 and len(payload) >= 8 * 1024 and not kernel:
            # BLOCK returns once the bytes are handed to the link (after the token bucket's wait):
            # a measured rate from a real transfer, the median of the last few.
            # After a step (LINK_STEP_SAMPLES in a row off the reported rate) only those count.
            rate = 8 * len(payload) / dt
            with self._lock:
                told = self._told_rates[1 if lan else 0]
                held = self._lan_samples if lan else self._rate_samples
                window = rate_window([*held[-4:], rate], told, LINK_STEP_RATIO, run=LINK_STEP_SAMPLES)
                est = float(np.median(window))
                if lan:
                    self._lan_samples, self.lan_rate_bps = window, est
                else:
                    self._rate_samples, self.link_rate_bps = window, est
                if is_step(told, est, LINK_STEP_RATIO):
                    self._link_stepped = True
        return dt

    def _probe_links(self) -> None:
        """One probe over each link: the uplink, and the local network when it is emulated apart.

        Sent before the first telemetry, so that the scheduler's first decision uses measured
        rates, not a default: an edge that starts local behind a slow uplink it has not measured
        would fuse a whole fragment before its first transfer told anyone otherwise; a peer, so
        that the scheduler knows the uplink it could forward other edges' frames over.
        """
        self._put(self.keys.peer_probe(self.node_id), bytes(PROBE_BYTES))
        if self.link_monitor is not None:  # a real uplink: the kernel's sample of the probe
            deadline = time.monotonic() + KERNEL_RATE_PROBE_WAIT_S
            while not self._sample_link() and time.monotonic() < deadline:
                time.sleep(0.05)
        if self.lan_shaper is not None:
            self._put(self.keys.peer_probe(self.node_id), bytes(PROBE_BYTES), lan=True)

    def _sample_link(self) -> bool:
        """Read the kernel's delivery-rate samples of the connection to the router (no emulated
        uplink): the uplink's rate is theirs once there is one (the largest busy sample of the
        last few seconds, or of the last two after a step; kept while the link is idle). True
        when a rate was read."""
        mon = self.link_monitor
        if mon is None:
            return False
        mon.sample()
        with self._lock:
            told = self._told_rates[0]
        rate = mon.rate_bps(told, LINK_STEP_RATIO, run=LINK_STEP_SAMPLES)
        with self._lock:
            self.router_rtt_ms = mon.rtt_ms()
            if rate is None:
                return False
            self.link_rate_source = "kernel"
            self.link_rate_bps = rate
            if is_step(self._told_rates[0], rate, LINK_STEP_RATIO):
                self._link_stepped = True
        return True

    # -- messages in -------------------------------------------------------------------------
    def _on_ack(self, sample: zenoh.Sample) -> None:
        """The cloud's answers on ``ack/<edge>``: the key must name the edge the answer is for."""
        key = str(sample.key_expr)
        try:
            ack = decode(sample.payload.to_bytes(), (Ack, OffloadDone, OffloadProgress), limits=self.limits)
            if edge_id_from_key(key) != ack.edge_id:
                raise ProtoError(f"it answers for {ack.edge_id}")
        except ProtoError as e:
            self._refuse_answer(key, e)
            return
        self._on_answer(ack)

    def _on_peer_done(self, sample: zenoh.Sample) -> None:
        """A peer's answers to this edge's offload session, on ``edge/<peer>/peer/<me>/done``:
        only its session's progress and close, only from the peer that session offloads to
        (any edge may put under its own keys: an Ack there, or another peer's answer, would
        let it drop this edge's unstored fragments or close its session)."""
        key = str(sample.key_expr)
        try:
            _site, peer_id, origin_id = parse_peer_done_key(key)
            msg = decode(sample.payload.to_bytes(), (OffloadDone, OffloadProgress), limits=self.limits)
            if origin_id != self.node_id or msg.edge_id != self.node_id:
                raise ProtoError(f"it answers for {msg.edge_id}")
            with self._lock:
                current = parse_peer(self.mode)
            if peer_id != current:
                if peer_id in self._peers_offloaded_to:
                    # A late answer of a session that ended (a re-sent end draws a second close).
                    self.log.debug("late answer of %s's ended session on %s: not used", peer_id, key)
                    return
                raise ProtoError(f"this edge offloads to {current or 'no peer'} now")
        except ProtoError as e:
            self._refuse_answer(key, e)
            return
        self._on_answer(msg)

    def _refuse_answer(self, key: str, e: ProtoError) -> None:
        self.answers_refused += 1
        self.log.warning("refused answer on %s: %s", key, e)

    def _on_answer(self, ack: Ack | OffloadDone | OffloadProgress) -> None:
        if isinstance(ack, OffloadProgress):
            if ack.edge_id == self.node_id:
                with self._lock:
                    if ack.session == self.offload_session and self.mode != "local":
                        self._progress[ack.fragment_seq] = (ack.packets_before, ack.T_edge_cam_last)
                        self._advance_durable_locked()
            return
        if isinstance(ack, OffloadDone):
            # The first answer for this session counts (a re-sent end can draw a second one).
            if (
                ack.edge_id == self.node_id
                and ack.session == self.offload_session
                and not self._done.is_set()
            ):
                self._done_msg = ack
                self._done.set()
            return
        if ack.edge_id != self.node_id:
            relay = self.relay_outboxes.get(ack.edge_id)
            if relay is not None:  # a fragment we fused and relayed for that edge
                relay.ack(ack.seq)
            return
        if ack.status == "rejected":
            self.log.error("cloud rejected fragment %d: %s", ack.seq, ack.reason)
        item = self.outbox.ack(ack.seq)
        if item is not None and item.last_sent > self._down_at.get(self.settings.cloud.id, 0.0):
            # It answered a fragment sent after its token went: it is up (its token's return may
            # go unheard). A late ack of one sent before does not revive a cloud that went.
            self._targets_down.discard(self.settings.cloud.id)
        with self._lock:
            if item is not None:
                self.ack_rtt_ms.append((time.time() - item.last_sent) * 1e3)
            if ack.status != "rejected" and ack.seq >= self._acked_floor:
                self.acked.add(ack.seq)  # (a refused fragment is not durable: see _wait_stored)
                if len(self.acked) > self._acked_prune_at:
                    self._prune_acked_locked()
            if item is None and ack.seq in self._progress:
                self._advance_durable_locked()  # a peer's relayed fragment is now stored
            self._end_closing_grant_locked()

    def _end_closing_grant_locked(self) -> None:
        """Let an ended peer session's grant go once the cloud has stored all its seqs (the next
        ``_sync_grant`` then revokes it)."""
        closing = self._closing_grant
        if closing is not None and all(s in self.acked for s in range(closing[2], closing[3] or 0)):
            self._closing_grant = None

    def _prune_acked_locked(self) -> None:
        """Let go of the stored seqs below the open session's first (or, with none open, below
        the next fragment's) and below every fragment still awaiting its ack: only a session's
        own seqs are asked about again, and an ack below them all is a repeated one."""
        floor = self._session_ref[2] if self._session_ref is not None else self.pipeline.next_seq
        floor = min(floor, min(self.outbox.seqs(), default=floor))
        if self._closing_grant is not None:  # (its seqs are asked about until all stored)
            floor = min(floor, self._closing_grant[2])
        old = [s for s in self.acked if s < floor]
        self.acked.difference_update(old)
        self._acked_below += len(old)
        self._acked_floor = max(self._acked_floor, floor)
        self._acked_prune_at = len(self.acked) + ACKED_KEPT

    def _advance_durable_locked(self) -> None:
        """Move the session's durable point to its latest fragment that the cloud holds, and let
        go of the kept packets it covers (but the last one: the frame to resume from)."""
        peer = self.mode.startswith("peer:")
        for seq in sorted(self._progress, reverse=True):
            if peer and seq not in self.acked:
                continue
            before, T = self._progress[seq]
            if self._durable is None or before > self._durable[0]:
                self._durable = (before, seq + 1, T)
                for old in [k for k in self.replay.seqs() if k < before - 1]:
                    self.replay.ack(old)
            break

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        """Watch the nodes we offload to: a lost token means that target is gone."""
        try:
            node_id = node_id_from_key(str(sample.key_expr))
        except ProtoError:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            self._down_at[node_id] = time.time()
            self._targets_down.add(node_id)
            if node_id == self.settings.scheduler.id:
                self.decision_seq = -1  # the next scheduler's numbers start from its own clock
            if node_id == self._target_node(self.mode):
                self.log.warning("offload target %s lost its liveliness", node_id)
                self._target_lost.set()
            elif node_id == parse_via(self.mode):
                self.log.warning("relaying peer %s lost its liveliness", node_id)
                self._relay_lost.set()
        else:
            self._targets_down.discard(node_id)

    def _target_node(self, mode: str) -> str | None:
        """The node id that executes a placement's work (None for local): the cloud also for
        ``cloud-via:<peer>``, whose frames only pass through the peer."""
        if mode == "cloud" or parse_via(mode) is not None:
            return self.settings.cloud.id
        return parse_peer(mode)

    def _on_decision(self, sample: zenoh.Sample) -> None:
        try:
            d = decode(sample.payload.to_bytes(), Decision, limits=self.limits)
        except ProtoError as e:
            self.log.warning("refused decision on %s: %s", sample.key_expr, e)
            return
        if d.edge_id != self.node_id or d.seq <= self.decision_seq:
            return
        self.decision_seq = d.seq
        self.decisions_received += 1
        self.last_decision_unix_s = time.time()
        self._first_decision.set()
        if d.placement != self.placement:
            self.log.info("scheduler decision: %s (%s)", d.placement, d.reason)
        self.placement = d.placement

    def _origin_message(
        self, sample: zenoh.Sample, key_of: Callable[[str], str], what: str
    ) -> tuple[FramePacket | OffloadEnd, bytes, str] | None:
        """An offload message another edge sent us, opened and checked: it must be on the key
        ``key_of(origin)`` of the origin it names, and not from us. (message, bytes, origin)."""
        key = str(sample.key_expr)
        try:
            data = self._unseal(key, sample.payload.to_bytes())
            msg = decode(data, (FramePacket, OffloadEnd), limits=self.limits)
        except ProtoError as e:
            self.log.warning("refused %s on %s: %s", what, key, e)
            return None
        origin = msg.meta.edge_id if isinstance(msg, FramePacket) else msg.edge_id
        if key != key_of(origin) or origin == self.node_id:
            self.log.warning("refused %s on %s: it says it is from %s", what, key, origin)
            return None
        return msg, data, origin

    def _on_peer_frames(self, sample: zenoh.Sample) -> None:
        got = self._origin_message(sample, lambda o: self.keys.peer_frames(o, self.node_id), "peer frame")
        if got is None:
            return
        while not self.stop.is_set():  # blocks while full (back-pressure), but not past a stop
            try:
                self.peer_inbox.put(got[0], timeout=0.2)
                return
            except queue.Full:
                continue
        # (the origin keeps its frames until their fragments are stored, and falls back)
        self.log.warning("stopping: a frame offloaded here by %s is dropped", got[2])

    def _on_peer_forward(self, sample: zenoh.Sample) -> None:
        """A frame (or a session's end) another edge sends to the cloud through us."""
        got = self._origin_message(
            sample, lambda o: self.keys.peer_forward(o, self.node_id), "frame to forward"
        )
        if got is None:
            return
        msg, data, origin = got
        item = _Forward(origin, data, isinstance(msg, FramePacket))
        while not self.stop.is_set():  # blocks while full (back-pressure), but not past a stop
            try:
                self.forward_inbox.put(item, timeout=0.2)
                return
            except queue.Full:
                continue
        self.log.warning("stopping: a frame of %s to forward is dropped", origin)

    def _forward_loop(self) -> None:
        """The forwarding thread: every frame handed to us goes on to the cloud, in order, over
        our (emulated) uplink, under our own relay key. Nothing is kept: the origin keeps its
        frames until the cloud's fragments cover them, and falls back if we die."""
        while not self.stop.is_set():
            try:
                item = self.forward_inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            key = self.keys.relay_frames(self.node_id, item.origin)
            payload = self._seal(key, item.data)  # (its CPU time is counted by _seal)
            c0 = time.thread_time()
            try:
                self._put(key, payload)
            except Exception:  # (the session closing under us at shutdown): one frame, not the thread
                self.log.exception("could not forward a frame of %s", item.origin)
                continue
            with self._lock:
                self.forward_cpu_s += (time.thread_time() - c0) / self.throttle.share
                self.frames_forwarded += item.is_frame
                self.forward_bytes += len(payload)

    # -- serving as a peer -------------------------------------------------------------------
    def _relay(self, frag: Fragment) -> None:
        """A fragment fused here for another edge: to the cloud under our relay key, kept until acked."""
        key = self.keys.relay_fragment(self.node_id, frag.edge_id, frag.seq)
        payload = self._seal(key, encode(frag, limits=self.limits))
        box = self.relay_outboxes.get(frag.edge_id)
        if box is None:
            es = self.settings.edge
            box = self.relay_outboxes[frag.edge_id] = Outbox(
                es.outbox_memory_bytes, es.spill_dir / f"{self.node_id}-relay-{frag.edge_id}"
            )
        box.add(frag.seq, key, payload, time.time())
        self._restart_ack_timer(box, frag.seq, self._put(key, payload))
        self.relayed_fragments += 1
        self.relay_bytes += len(payload)

    def _serve_peers(self, until_s: float | None = None, wait_s: float = 0.0) -> bool:
        """Fuse frames other edges offloaded here.

        With ``until_s`` (a ``time.time()``), serve until then; otherwise wait up to ``wait_s``
        for a first message and then drain what is queued. True if anything was served.
        """
        served = False
        while not self.stop.is_set():  # (an origin that keeps sending never empties the inbox)
            if until_s is not None:
                timeout = until_s - time.time()
                if timeout <= 0:
                    return served
            else:
                timeout = 0.0 if served else wait_s
            try:
                msg = self.peer_inbox.get(timeout=timeout) if timeout > 0 else self.peer_inbox.get_nowait()
            except queue.Empty:
                return served
            served = True
            try:
                done = self.peer_workers.handle(msg)
            except Exception:  # one bad message must not end this edge (its own stream too)
                self.log.exception("a message offloaded here failed")
                continue
            busy_s = self.peer_workers.last_wall_busy_s  # compute only: relaying is radio time
            stall_s = self.throttle.after(busy_s)
            self.peer_ms.append((busy_s + stall_s) * 1e3)
            self.exec_cpu_s += self.peer_workers.last_busy_s / self.throttle.share
            if done is not None:
                assert self.session is not None
                try:
                    self.session.put(
                        self.keys.peer_done(self.node_id, done.edge_id),
                        encode(done),
                        congestion_control=BLOCK,
                    )
                except zenoh.ZError as e:  # the origin re-sends its end (or its progress comes later)
                    self.log.warning("answer to %s not sent: %s", done.edge_id, e)
        return served

    # -- messages out ------------------------------------------------------------------------
    def _send(self, frag: Fragment) -> None:
        key = self.keys.fragment(self.node_id, frag.seq)
        # Sealed once: the outbox (and its spill files) hold sealed bytes, resends re-send them.
        payload = self._seal(key, encode(frag, limits=self.limits))
        self.outbox.add(frag.seq, key, payload, time.time())
        self._restart_ack_timer(self.outbox, frag.seq, self._put(key, payload))
        self.fragment_bytes += len(payload)
        self.log.debug("fragment %d: %d blocks, %d bytes", frag.seq, len(frag.block_keys), len(payload))

    def _restart_ack_timer(self, box: Outbox, seq: int, put_s: float) -> None:
        """A put that took a while (a slow link) starts its ack timeout when it ends, so that a
        fragment still on the wire is not re-sent behind itself."""
        if put_s > 0.25 * self.settings.edge.ack_timeout_s:
            box.mark_sent(seq, time.time())

    def _cut_off(self) -> bool:
        """A client with no router (or peer) connected: every offload target is out of reach.

        A Zenoh client cut off from its router hears of no liveliness change (measured here:
        its session's routers go within 0.1 s, no token's DELETE ever comes), so an edge that
        went on offloading would send its frames into the outage.
        """
        if self.settings.zenoh.mode != "client" or self.session is None:
            return False
        try:
            info = self.session.info
            return not list(info.routers_zid()) and not list(info.peers_zid())
        except AttributeError:  # a stand-in session (tests)
            return False

    def _target_gone(self) -> str | None:
        """Why the offload target can no longer be reached (None: it can)."""
        if self._target_lost.is_set():
            return "lost its liveliness"
        return "out of reach (router lost)" if self._cut_off() else None

    def _wanted_mode(self) -> str:
        if not self.settings.edge.follow_scheduler or self._cut_off():
            return "local"
        p = self.placement
        target = self._target_node(p)
        if target is None or target == self.node_id or target in self._targets_down:
            return "local"  # never offload to a node known to be gone
        via = parse_via(p)
        if via is not None and (via == self.node_id or via in self._targets_down):
            return "local"
        if (via is not None or parse_peer(p) is not None) and self._closing_grant is not None:
            # The last peer session's fragments are not all stored yet: their grant would be
            # replaced, and the peer's re-sends (their only copy) refused. Local meanwhile.
            return "local"
        return p

    def _relayed(self) -> bool:
        """The session's messages go through the relaying peer (``cloud-via:<peer>``, the peer
        not lost); once it is lost they go to the cloud directly."""
        return parse_via(self.mode) is not None and not self._relay_lost.is_set()

    def _relay_wanted(self) -> tuple[str, str, int, int | None] | None:
        """What a peer may relay of this edge's stream now, as (peer, kind, first seq, end seq or
        None): ``peer:<p>`` fuses and relays its fragments, ``cloud-via:<p>`` forwards its frames
        until it is lost; a peer session that ended leaves the seqs the peer made granted until
        the cloud has stored them all (its re-sends are their only copy)."""
        with self._lock:
            start = self._session_ref[2] if self._session_ref is not None else self.pipeline.next_seq
            peer = parse_peer(self.mode)
            if peer is not None:
                return peer, "fragments", start, None
            via = parse_via(self.mode)
            if via is not None and not self._relay_lost.is_set():
                return via, "frames", start, None
            return self._closing_grant

    def _sync_grant(self, *, refresh: bool = False, force: bool = False) -> None:
        """Tell the cloud which peer may relay this edge's stream (``RelayGrant``; the cloud
        takes relayed samples from that peer only): when it changes, with ``force``, and with
        ``refresh`` again while a peer relays (a restarted cloud has no grant)."""
        if self.session is None:
            return
        with self._grant_lock:  # (the main thread and the telemetry thread): the latest wins
            want = self._relay_wanted()
            if not force and want == self._granted and not (refresh and want is not None):
                return
            peer, kind, start, end = want or (None, "fragments", self.pipeline.next_seq, None)
            grant = RelayGrant(
                edge_id=self.node_id,
                relay=peer,
                session=self.offload_session,
                seq_start=start,
                seq_end=end,
                kind=kind,  # type: ignore[arg-type]
            )
            key = self.keys.relay_grant(self.node_id)
            payload = self._seal(key, encode(grant, limits=self.limits))
            try:
                self.session.put(key, payload, congestion_control=BLOCK)
            except zenoh.ZError as e:  # (re-sent by the next refresh while a peer relays)
                self.log.warning("relay grant (%s) not sent: %s", grant.relay or "none", e)
                return
            with self._lock:
                self.bytes_sent += len(payload)
            self._granted = want

    def _frames_key(self) -> str:
        peer, via = parse_peer(self.mode), parse_via(self.mode)
        if via is not None and self._relayed():
            return self.keys.peer_forward(self.node_id, via)
        return self.keys.frames(self.node_id) if peer is None else self.keys.peer_frames(self.node_id, peer)

    def _switch(self, want: str) -> None:
        """Change where the work runs, through local (a remote session is closed first): one
        placement switch, cloud -> peer included (a fall-back on the way is counted apart)."""
        t0 = time.time()
        if want != self.mode:
            self.switches += 1
        if self.mode != "local":
            self._end_offload(end_of_stream=False)
        if want != "local":
            self._start_offload(want)
        # The handover wait is not the camera's fault: pacing resumes from here, nothing dropped.
        self._pace_offset_s += time.time() - t0

    def _start_offload(self, target: str) -> None:
        """local -> cloud or peer: close the open fragment, hand the target our last frame and pose."""
        frag = self.pipeline.flush()
        if frag is not None:
            self._send(frag)
        start = self.pipeline.next_seq
        T_ref = self.pipeline.T_edge_cam_last.copy()
        with self._lock:
            self.offload_session += 1
            self._offload_seq = 0
            self._done.clear()
            self._done_msg = None
            self._progress.clear()
            self._durable = None
            self._session_ref = (self._last_frame, T_ref, start)
            self._target_lost.clear()
            self._relay_lost.clear()
            self.mode = target
            peer = parse_peer(target)
            if peer is not None:
                self._peers_offloaded_to.add(peer)
        if self._target_node(target) in self._targets_down:
            self._target_lost.set()
        if parse_via(target) in self._targets_down:
            self._relay_lost.set()
        self._sync_grant()  # before the first frame: the cloud takes its relay from that peer only
        if self._last_frame is not None:
            ref = encode_frame(
                self._last_frame,
                self.node_id,
                0,
                session=self.offload_session,
                fragment_seq_start=start,
                T_edge_cam_ref=self.pipeline.T_edge_cam_last,
            )
            self._put_frame(encode(ref, limits=self.limits))
            self._pending_seq_start = None
        else:
            self._pending_seq_start = start
        self.log.info(
            "offloading frames to %s (session %d, fragments from %d)", target, self.offload_session, start
        )

    def _end_offload(self, end_of_stream: bool) -> None:
        """cloud/peer -> local (or the end of the stream): wait until the target says where we
        resume; if it is gone, or does not answer in time, or lost the session, fall back."""
        end = OffloadEnd(
            edge_id=self.node_id,
            session=self.offload_session,
            frames_sent=self._offload_seq,
            end_of_stream=end_of_stream,
            frames_total=self.frames_done if end_of_stream else None,
        )
        if self._target_lost.is_set():
            self._fall_back(f"{self.mode} lost its liveliness")  # no end: it must not flush
            return
        payload = encode(end, limits=self.limits)
        self._put_frame(payload)
        timeout = self.settings.edge.offload_done_timeout_s
        deadline = time.time() + timeout
        next_resend = time.time() + END_RESEND_S
        relayed = self._relayed()
        # Re-sent every few seconds: an end lost on the way (a router blip) must not leave the
        # stream hanging; a target that already closed the session answers a duplicate with
        # the same reply (or as an unknown session, which is ignored here).
        while not self._done.wait(0.1):
            why = self._target_gone()
            if why is not None:
                self._fall_back(f"{self.mode} {why} while closing session {end.session}")
                return
            if time.time() >= deadline or self.stop.is_set():
                break
            if relayed and not self._relayed():
                relayed = False  # the relay died with our end: re-sent straight to the cloud now
                next_resend = 0.0
            if time.time() >= next_resend:
                self._put_frame(payload)
                next_resend = time.time() + END_RESEND_S
        done = self._done_msg
        if not self._done.is_set() or done is None:
            if self.stop.is_set():
                return  # shutting down: the stream is left open and replayed on restart
            self.offload_errors += 1
            self._fall_back(f"{self.mode} did not close offload session {end.session} within {timeout:.0f} s")
            return
        if done.T_edge_cam_last is None and end.frames_sent > 0:
            # A target that restarted (it has no session, its part of it died with it), or one
            # that kept nothing of the session (its start never came, or its first fragment could
            # not be stored): every frame of it is processed here again.
            if done.packets_processed is None:
                why = f"does not know offload session {end.session}"
            else:
                why = f"kept none of the {end.frames_sent} frames of offload session {end.session}"
            self._fall_back(f"{self.mode} {why}")
            return
        # Tracking lost on the target: its count includes the packets it never took in (and, for
        # a failed session, those after its last progress), which this edge processes again.
        taken = done.packets_processed if done.packets_processed is not None else end.frames_sent
        self.frames_lost_remote += max(0, done.frames_lost - max(0, end.frames_sent - taken))
        # Never behind our own count: a target that lost the session must not reuse numbers.
        next_seq = max(done.next_fragment_seq, self.pipeline.next_seq)
        T = done.T_edge_cam_last if done.T_edge_cam_last is not None else self.pipeline.T_edge_cam_last
        taken = done.packets_processed
        if taken is not None and taken < end.frames_sent:
            # Some of the session's frames never reached it (sent into a router outage): its
            # fragments hold packets 0 .. taken - 1; the rest are re-processed here from there.
            with self._lock:
                self._durable = (taken, next_seq, T) if taken else None
            self._fall_back(
                f"{self.mode} took in {taken} of the {end.frames_sent} frames of session {end.session}"
            )
            return
        if self.mode.startswith("peer:"):
            # A peer's fragments are durable once the cloud has stored them, not when the peer
            # says the session is closed: the kept frames go only then (a peer stopped meanwhile
            # took the fragments its relay had not delivered with it, and those frames were lost).
            why = self._wait_stored(
                range(self._session_start_seq(), next_seq), min(timeout, PEER_STORED_WAIT_S)
            )
            if why == "stopped":
                return  # shutting down: the stream is left open and replayed on restart
            if why is not None:
                self._fall_back(
                    f"{self.mode} {why} before the cloud stored its fragments of session {end.session}"
                )
                return
        peer, start = parse_peer(self.mode), self._session_start_seq()
        if peer is not None and next_seq > start:
            with self._lock:  # its fragments stay granted until stored (see _relay_wanted)
                self._closing_grant = (peer, "fragments", start, next_seq)
                self._end_closing_grant_locked()  # (all may be stored already)
        self.fragments_remote += next_seq - self.pipeline.next_seq
        if not end_of_stream and self._last_frame is not None:
            self.pipeline.resume(
                self._last_frame.color, self._last_frame.depth_m, T, next_seq, self._last_frame.index
            )
        else:
            self.pipeline.next_seq = next_seq
        self.log.info("%s closed session %d (fragments from %d)", self.mode, self.offload_session, next_seq)
        self._close_session()

    def _session_start_seq(self) -> int:
        with self._lock:
            assert self._session_ref is not None
            return self._session_ref[2]

    def _wait_stored(self, seqs: range, timeout_s: float) -> str | None:
        """Wait until the cloud has acknowledged every fragment in ``seqs`` (a peer relays them):
        None then, and after ``timeout_s`` (the peer, still there, keeps re-sending them until
        they are stored: the edge does not stall on a cloud that is down); "stopped" on a stop;
        else why the peer is gone (it went first)."""
        deadline = time.time() + timeout_s
        while True:
            with self._lock:
                missing = [s for s in seqs if s not in self.acked]
            if not missing:
                return None
            why = self._target_gone()
            if why is not None:
                return why
            if self.stop.is_set():
                return "stopped"
            if time.time() >= deadline:
                self.log.warning(
                    "%s closed the session, but the cloud has not acknowledged its fragments %s yet: "
                    "left to the peer's re-sends",
                    self.mode,
                    missing[:8],
                )
                return None
            time.sleep(0.05)

    def _stored_head(self) -> StreamHead | None:
        """Where this edge's stream stands in the cloud's store (``edge.resume_from_cloud``):
        None to start from frame 0 (nothing stored, or no answer in time). A recording (or a
        replay) skips the stored frames; a camera goes on after them (``_continue_live``)."""
        es = self.settings.edge
        if es.serve_only or not es.resume_from_cloud or self.session is None:
            return None
        head: StreamHead | None = None
        try:
            for rep in self.session.get(self.keys.stream_head(self.node_id), timeout=es.resume_timeout_s):
                if rep.ok is not None:
                    head = decode(rep.ok.payload.to_bytes(), StreamHead, limits=self.limits)
                    break
        except (ProtoError, zenoh.ZError) as e:
            self.log.warning("the cloud's stream head unreadable (%s): starting from frame 0", e)
            return None
        if head is None or head.edge_id != self.node_id:
            return None
        if self.live and not self.source.repeats_on_restart:
            return head if head.max_seq is not None else None  # a camera's new frames: _continue_live
        if head.next_seq == 0:
            return None
        if head.final:
            self.log.info("stream already complete in the cloud's store (%d fragments)", head.next_seq)
        else:
            self.log.info(
                "resuming after frame %d: %d fragments already stored", head.last_frame_index, head.next_seq
            )
        return head

    def _continue_live(self, head: StreamHead) -> tuple[int, float | None]:
        """A camera's edge started again while the cloud holds fragments of its stream: go on
        after the newest of them instead of numbering from 0 again (the cloud would take the
        new fragments for re-sent copies of the stored ones, and drop them). Nothing links the
        new frames to the stored ones, so the first is posed where the newest stored one was:
        right for a camera that did not move while its edge was down, off by the motion if it
        did. Frame indices and timestamps go on after the stored ones' (a camera numbers and
        clocks its frames from its own start). A stream that had ended is opened again (the
        cloud counts it complete again at its next final fragment). Returns the index the first
        new frame takes and the stored timestamp it follows (None: unknown)."""
        assert head.max_seq is not None and head.max_frame_index is not None
        assert head.T_edge_cam_max is not None
        self.pipeline.start_at(head.T_edge_cam_max, head.max_seq + 1)
        self.stream_continued = True
        self.log.warning(
            "the cloud holds fragments of this camera's stream up to %d%s: going on with fragment %d "
            "and frame %d, the first frame posed where frame %d was (assumed: the camera did not "
            "move while this edge was down)",
            head.max_seq,
            ", where it had ended (opened again)" if head.final else "",
            head.max_seq + 1,
            head.max_frame_index + 1,
            head.max_frame_index,
        )
        return head.max_frame_index + 1, head.max_timestamp_s

    def _finish_stream(self) -> None:
        """The stream's last frame was fused here, so a fragment is open to close the stream."""
        last_frag = self.pipeline.finish(frames_total=self.frames_done + self.frames_resumed)
        if last_frag is not None:
            self._send(last_frag)
        else:
            self.log.error("the source ended early, after a handover: the stream's end is not marked")

    def _close_session(self) -> None:
        with self._lock:
            self.mode = "local"
            self._progress.clear()
            self._durable = None
            self._session_ref = None
        self._sync_grant()
        for seq in self.replay.seqs():
            self.replay.ack(seq)

    def _fall_back(self, why: str) -> None:
        """The target is gone: resume locally from the session's last durable point and
        re-process every kept packet after it, numbering fragments on from there."""
        with self._lock:
            durable = self._durable
            ref = self._session_ref
            session = self.offload_session
            peer = parse_peer(self.mode)
            if peer is not None and ref is not None and durable is not None and durable[1] > ref[2]:
                # The peer's fragments up to the durable point stand (those after it are made
                # again here): they stay granted until stored (see _relay_wanted).
                self._closing_grant = (peer, "fragments", ref[2], durable[1])
                self._end_closing_grant_locked()
            # From here on that session's progress is ignored: nothing kept is let go under us.
            self.mode = "local"
        self._sync_grant()  # the peer's late relays of the session are refused from now on
        assert ref is not None
        kept = sorted(self.replay.seqs())
        if durable is not None:
            before, next_seq, T = durable
            remote = next_seq - ref[2]
            ref_pkt = self.replay.payload(before - 1)
            start_frame = self._decode_kept(ref_pkt) if ref_pkt is not None else None
            if start_frame is None:
                raise RuntimeError(f"offload session {session}: the frame to resume from is not kept")
            self.pipeline.resume(start_frame.color, start_frame.depth_m, T, next_seq, start_frame.index)
        else:
            before, remote = 0, 0
            frame, T, next_seq = ref
            if frame is not None:
                self.pipeline.resume(frame.color, frame.depth_m, T, next_seq, frame.index)
            else:
                self.pipeline.next_seq = next_seq  # the session began the stream
        self.fragments_remote += remote
        self.offload_fallbacks += 1
        self.last_offload_fallback = why
        self.log.warning(
            "%s: falling back to local, re-processing %d frames of session %d from fragment %d",
            why,
            sum(1 for k in kept if k >= before),
            session,
            next_seq,
        )
        for seq in kept:
            if seq < before:
                continue
            frame = self._decode_kept(self.replay.payload(seq))
            if frame is None:
                self.log.error("kept frame %d of session %d unreadable: lost", seq, session)
                continue
            self._local(frame)
            self.frames_replayed += 1
        self._close_session()

    def _decode_kept(self, payload: bytes | None) -> Any:
        if payload is None:
            return None
        try:
            return decode_frame(decode(payload, FramePacket, limits=self.limits))
        except (ProtoError, FrameDecodeError) as e:
            self.log.error("kept frame unreadable: %s", e)
            return None

    def _put_frame(self, payload: bytes) -> float:
        key = self._frames_key()
        lan = parse_peer(self.mode) is not None or self._relayed()
        return self._put(key, self._seal(key, payload), lan=lan)

    def _close_via_direct(self) -> None:
        """The peer relaying our frames to the cloud is gone, the cloud is not: its session
        there is closed over our own uplink, like any switch back to local. The cloud answers
        with how many packets it took in (those the peer forwarded before it died), and the
        rest are re-processed here (``_end_offload``): the cloud's open fragment is flushed
        first, so nothing it still fuses can clash with the fragments numbered on here."""
        self.log.warning(
            "relaying peer %s lost: closing offload session %d with the cloud directly",
            parse_via(self.mode),
            self.offload_session,
        )
        self._switch("local")

    def _offload(self, frame: Any) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        pkt = encode_frame(
            frame,
            self.node_id,
            self._offload_seq,
            session=self.offload_session,
            fragment_seq_start=self._pending_seq_start,
        )
        payload = encode(pkt, limits=self.limits)
        self.exec_cpu_s += (time.thread_time() - c0) / self.throttle.share
        self.throttle.after(time.perf_counter() - t0)
        t_encode_ms = (time.perf_counter() - t0) * 1e3
        self._pending_seq_start = None
        # Kept (unsealed) until a durable fragment covers it, to re-process if the target dies.
        self.replay.add(self._offload_seq, self._frames_key(), payload, time.time())
        t_tx_ms = self._put_frame(payload) * 1e3
        self.offload_frame_bytes = float(len(payload))  # measured on the wire, not estimated
        self._offload_seq += 1
        self.frames_offloaded += 1
        if parse_peer(self.mode) is not None:
            self.frames_to_peer += 1
        elif parse_via(self.mode) is not None:
            self.frames_via_peer += 1
        self.offload_ms.append(t_encode_ms)
        self.offload_encode_ms = t_encode_ms
        self.frame_latency_ms.append(t_encode_ms + t_tx_ms)

    def _local(self, frame: Any) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        bg0 = self.pipeline.stats.background_cpu_s  # a fragment closed in a worker thread
        frags = self.pipeline.process(frame)
        cpu_s = time.thread_time() - c0 + self.pipeline.stats.background_cpu_s - bg0
        self.exec_cpu_s += cpu_s / self.throttle.share
        self.throttle.after(time.perf_counter() - t0)
        dt_ms = (time.perf_counter() - t0) * 1e3
        self.local_ms.append(dt_ms)
        for frag in frags:
            self._send(frag)
        self.frame_latency_ms.append((time.perf_counter() - t0) * 1e3)
        if self.pipeline.stats.frames_no_depth and not self._warned_no_depth:
            self._warned_no_depth = True
            fz = self.settings.edge.params.fusion
            self.log.warning(
                "frame %d has no depth within 0-%.3g m: nothing of it is fused (a covered lens, "
                "nothing in range, or depth in other units: check the dataset's depth_scale)",
                frame.index,
                fz.depth_max_m,
            )

    def _measure_offload_size(self, frame: Any) -> None:
        """What offloading this frame would cost on the wire: its packet, encoded as sent."""
        t0 = time.perf_counter()
        pkt = encode_frame(frame, self.node_id, 0)
        self.offload_frame_bytes = float(len(encode(pkt, limits=self.limits)))
        if self.offload_encode_ms is None:
            # The encoding cost as this (possibly throttled) device would see it.
            self.offload_encode_ms = (time.perf_counter() - t0) * 1e3 / self.throttle.share

    def _resend_due(self) -> None:
        now = time.time()
        timeout = self.settings.edge.ack_timeout_s
        cap = self.settings.edge.ack_backoff_max_s
        for box in [self.outbox, *list(self.relay_outboxes.values())]:
            for seq, key in box.due(now, timeout, cap):
                payload = box.payload(seq)
                if payload is None:
                    continue
                box.mark_sent(seq, time.time())
                self.resends += 1
                self._restart_ack_timer(box, seq, self._put(key, payload))

    def _check_scheduler(self) -> None:
        """No decision for ``decision_timeout_s``: the scheduler is gone, fuse locally. Once the
        stream has ended that is expected (the scheduler forgets a camera with no frames left):
        no warning then, nor once every frame has been read (the edge may still be closing its
        offload session, but it reported no frames left, so the scheduler has forgotten it)."""
        last = self.last_decision_unix_s
        timeout = self.settings.edge.decision_timeout_s
        if last is not None and time.time() - last > timeout and self.decision_seq >= 0:
            # A scheduler started again numbers its decisions from its own clock, which may be
            # behind its predecessor's: its next decision is taken whatever its number.
            self.decision_seq = -1
        if self.placement != "local" and last is not None and time.time() - last > timeout:
            ended = self.t_run_end is not None or (
                self.frames_total is not None and self.frames_seen >= self.frames_total
            )
            (self.log.debug if ended else self.log.warning)(
                "no decision for %.0f s: scheduler silent, falling back to local", timeout
            )
            self.placement = "local"
            self.fallbacks += 1

    def _frames_behind(self) -> int:
        if not self.settings.edge.realtime or self.t_run_end is not None or self.frames_total is None:
            return 0  # (a live source drops what we miss itself: nothing queues behind)
        due = (time.time() - self.t_run_start - self._pace_offset_s) * self.source.fps_hz
        return max(0, min(self.frames_total, int(due)) - self.frames_seen)

    def _telemetry(self) -> None:
        self._check_scheduler()
        self._sync_grant(refresh=True)
        # The first frame (no tracking, lazy initialisation) is not a measure of the others.
        n_local = len(self.local_ms)
        recent = self.local_ms.last(min(30, n_local - 1) if n_local > 1 else n_local)
        served = self.peer_workers.steady_frame_ms.last(30)
        exec_ms: dict[str, float] = {}
        if recent:
            exec_ms["frame"] = float(np.mean(recent))
        elif served:  # an idle peer: how long the frames it fused for others took
            exec_ms["frame"] = float(np.mean(served)) / self.throttle.share
        if self.offload_ms:
            exec_ms["offload_frame"] = float(np.mean(self.offload_ms.last(30)))
        if self.offload_encode_ms is not None:
            exec_ms["encode"] = self.offload_encode_ms
        tel = Telemetry(
            node_id=self.node_id,
            role="edge",
            profile=self.profile,
            unix_s=time.time(),
            cpu_load=min(64.0, cpu_load()),
            queue_depth=len(self.outbox) + self.peer_inbox.qsize() + self.forward_inbox.qsize(),
            frames_behind=self._frames_behind(),
            exec_ms=exec_ms,
            link_rate_bps=self.link_rate_bps,
            rtt_ms=float(np.median(self.ack_rtt_ms.last(10))) if self.ack_rtt_ms else None,
            router_rtt_ms=self.router_rtt_ms,
            battery_pct=self.settings.edge.battery_pct,
            bytes_sent=self.bytes_sent,
            frames_done=self.frames_done,
            placement=self.mode,
            fps_target=self.source.fps_hz,
            offload_frame_bytes=self.offload_frame_bytes,
            fragment_bytes_per_frame=self.fragment_bytes / n_local
            if n_local >= 10 and self.fragment_bytes
            else None,
            frames_left=None if self.frames_total is None else max(0, self.frames_total - self.frames_seen),
            lan_rate_bps=self.lan_rate_bps,
            frame_px=self.source.intrinsics.width * self.source.intrinsics.height,
        )
        with self._lock:
            self._told_rates = (self.link_rate_bps, self.lan_rate_bps)
            self._link_stepped = False
        self.publish_telemetry(tel)

    # -- main --------------------------------------------------------------------------------
    def _pace(self, period_s: float) -> bool:
        """Wait for the next frame's capture time (serving peers meanwhile); False: drop it."""
        if not period_s:
            self._serve_peers()
            return True
        t_due = self.t_run_start + self._pace_offset_s + self.frames_seen * period_s
        now = time.time()
        if now < t_due:
            self._serve_peers(until_s=t_due)
            if time.time() < t_due:
                time.sleep(t_due - time.time())
            return True
        self._serve_peers()  # never starve an origin that offloaded to us
        drop_s = self.settings.edge.drop_behind_s
        return drop_s is None or time.time() - t_due <= drop_s

    def main_loop(self) -> None:
        assert self.session is not None
        s = self.session
        subs = [
            s.declare_subscriber(self.keys.acks_all(), self._on_ack),
            s.declare_subscriber(self.keys.peer_done_for(self.node_id), self._on_peer_done),
            s.declare_subscriber(self.keys.decision(self.node_id), self._on_decision),
            s.declare_subscriber(self.keys.peer_frames_for(self.node_id), self._on_peer_frames),
            s.declare_subscriber(self.keys.peer_forward_for(self.node_id), self._on_peer_forward),
            s.liveliness().declare_subscriber(self.keys.alive_all(), self._on_liveliness),
        ]
        forwarder = threading.Thread(target=self._forward_loop, daemon=True, name=f"{self.node_id}-forward")
        forwarder.start()
        self.t_run_start = time.time()
        for shaper in (self.shaper, self.lan_shaper):
            if shaper is not None:
                shaper.start()
        # No peer relays this edge's stream yet (one its last run named is refused from now on).
        self._sync_grant(force=True)
        # A peer that only serves measures its uplink too: it may forward frames to the cloud.
        self._probe_links()
        head = self._stored_head()
        # A camera's stream that goes on after the stored fragments: its frames renumbered and
        # re-timed from the first one on (offsets set then).
        next_index: int | None = None
        after_s: float | None = None
        shift: tuple[int, float] | None = None
        if head is not None and self.live and not self.source.repeats_on_restart:
            (next_index, after_s), head = self._continue_live(head), None
        self.every(self.settings.telemetry_interval_s, self._telemetry)
        if self.link_monitor is not None:
            self.every(KERNEL_RATE_SAMPLE_S, self._sample_link)
        self.every(min(0.5, self.settings.edge.ack_timeout_s / 2), self._resend_due)
        # A live source paces itself (and drops late frames); a recording is paced here.
        period = 1.0 / self.source.fps_hz if self.settings.edge.realtime and not self.live else 0.0
        for frame in [] if self.settings.edge.serve_only else self.source:
            if self.stop.is_set():
                break
            if next_index is not None:
                if shift is None:  # one camera period after the newest stored frame
                    dt = 0.0 if after_s is None else after_s + 1.0 / self.source.fps_hz - frame.timestamp_s
                    shift = (next_index - frame.index, dt)
                frame.index += shift[0]
                frame.timestamp_s += shift[1]
            if head is not None:  # already in the cloud's store: only the last one is read
                self.frames_seen += 1
                self.frames_resumed += 1
                self._pace_offset_s -= period  # no capture time waited for
                if head.final or frame.index < head.last_frame_index:
                    continue
                assert head.T_edge_cam_last is not None
                self.pipeline.resume(
                    frame.color, frame.depth_m, head.T_edge_cam_last, head.next_seq, frame.index
                )
                self._last_frame = frame
                head = None
                continue
            keep = self._pace(period)
            self.frames_seen += 1
            last = self.frames_total is not None and self.frames_seen >= self.frames_total
            if not keep and not last:  # the last frame is never dropped: it closes the stream
                self.frames_dropped += 1
                continue
            self.raw_rgbd_bytes += frame.color.nbytes + frame.depth_m.size * 2  # 16-bit depth
            if self.frames_done % 30 == 0 and self.mode == "local":  # offloading: each packet's size
                self._measure_offload_size(frame)
            if self.frames_done in (2, 10):
                self._telemetry()  # a first measurement for the scheduler, before the periodic one
                if self.frames_done == 2 and self.settings.edge.follow_scheduler:
                    self._first_decision.wait(FIRST_DECISION_WAIT_S)
            if parse_via(self.mode) is not None and self._relay_lost.is_set():
                self._close_via_direct()
            why = self._target_gone() if self.mode != "local" else None
            if why is not None:
                t0 = time.time()
                self._fall_back(f"{self.mode} {why}")
                self.switches += 1  # (also in offload_fallbacks)
                self._pace_offset_s += time.time() - t0
            # The stream's last frame is fused here, so that its final fragment is ours.
            # A camera's stream that goes on after a restart is posed here first: an offload
            # target would start it from the identity (there is no frame yet to hand over).
            first_continued = self.stream_continued and self._last_frame is None
            want = "local" if last or first_continued else self._wanted_mode()
            if want != self.mode:
                self._switch(want)
            if self.mode != "local":
                self._offload(frame)
            else:
                self._local(frame)
            self._last_frame = frame
            self.frames_done += 1
            if self._link_stepped:  # the link's rate stepped: the scheduler hears it now
                self._telemetry()
        # A live stream ends when it is stopped; a recording stopped short is left open.
        stopped_early = (
            self.stop.is_set() and self.frames_total is not None and self.frames_seen < self.frames_total
        )
        if stopped_early:
            # A short stream must not be closed as if complete: it is replayed when we restart.
            self.log.warning(
                "stopped at frame %d of %d: stream left open", self.frames_done, self.frames_total
            )
        elif self.mode != "local":
            fallbacks = self.offload_fallbacks
            self._end_offload(end_of_stream=True)  # only if the last frame never came
            if self.offload_fallbacks > fallbacks:  # the rest was re-processed here: ours to end
                self._finish_stream()
        elif self.frames_done:
            self._finish_stream()
        self.t_run_end = time.time()
        if self.live:
            self.source.close()  # release the device
        self.state = "draining"
        drain_s = self.settings.edge.drain_timeout_s
        stopped_live = self.live and self.stop.is_set()
        if stopped_live:  # a camera stopped: its last fragments get a short while to be acked
            drain_s = min(drain_s, LIVE_STOP_DRAIN_S)
        deadline = time.time() + drain_s
        while (stopped_live or not self.stop.is_set()) and time.time() < deadline:
            if not len(self.outbox):
                break
            if not self._serve_peers(wait_s=0.1) and self.stop.is_set():
                time.sleep(0.05)  # (stopped, _serve_peers returns at once: no busy wait)
        missing = self.outbox.seqs()
        if missing:
            self.log.error("fragments never acknowledged: %s", missing)
            self.state = "error"
        else:
            self.state = "done"
            stopped = self.stop.is_set()  # (SIGTERM mid-stream: no more frames, no peers served)
            self.log.info(
                "%s: %d frames (%d dropped), %d fragments, %d bytes sent; %s",
                "stopped" if stopped else "done",
                self.frames_done,
                self.frames_dropped,
                self.pipeline.stats.fragments,
                self.bytes_sent,
                "every fragment made is stored"
                if stopped
                else "still serving peers until stopped (SIGTERM or Ctrl-C)",
            )
        self._telemetry()
        while not self.stop.is_set():  # still a peer for edges that offload here
            self._serve_peers(wait_s=0.1)
        for sub in subs:
            sub.undeclare()
        forwarder.join(2.0)

    def stats(self) -> dict[str, Any]:
        st = self.pipeline.stats
        end = self.t_run_end or time.time()
        wall_s = max(1e-9, end - self.t_run_start)
        # T_exec is CPU time, not wall time: several emulated devices share this host's cores, and
        # a stretch of compute's wall time grows with whatever else runs at the same moment (see
        # services.offload_worker). The wall figure (throttle stalls included) is kept beside.
        t_exec_wall_s = (self.local_ms.total + self.offload_ms.total + self.peer_ms.total) / 1e3 + self.seal_s
        # (Not capped at wall_s: an idle peer's own run ends at once, its serving goes on after.)
        t_exec_s = self.exec_cpu_s + self.forward_cpu_s
        t_idle_s = max(0.0, wall_s - t_exec_s)
        d = self.device
        energy_j = d.p_idle_w * t_idle_s + d.p_active_w * t_exec_s + d.radio_j_per_byte * self.bytes_sent
        lat = self.frame_latency_ms.values()  # (the latest SAMPLES_KEPT frames')
        ms = np.asarray(lat) if lat else np.zeros(1)
        unacked = len(self.outbox)
        with self._lock:
            acked = len(self.acked) + self._acked_below
        return {
            "frames_total": self.frames_total,
            "frames_done": self.frames_done,
            "frames_dropped": self.frames_dropped,
            # Dropped by a live source while the edge was busy (a camera does not wait).
            "frames_dropped_source": self.source.frames_dropped if self.live else 0,
            "frames_resumed": self.frames_resumed,
            "stream_continued": self.stream_continued,
            "frames_integrated": st.frames_integrated,
            "frames_skipped": st.frames_skipped,
            # The edge cache (delta updates): H = hits / accesses over the blocks of closed fragments.
            "cache_accesses": st.cache_accesses,
            "cache_hits": st.cache_hits,
            "cache_hit_ratio": st.cache_hits / st.cache_accesses if st.cache_accesses else None,
            "cache_bytes_saved_raw": st.cache_bytes_saved_raw,
            "frames_lost": st.frames_lost + self.frames_lost_remote,
            "frames_lost_remote": self.frames_lost_remote,
            "frames_no_depth": st.frames_no_depth,
            "frames_recovered": st.frames_recovered,
            "keyframes": st.keyframes,
            "fragments": st.fragments + self.fragments_remote,
            "fragments_local": st.fragments,
            "fragments_remote": self.fragments_remote,
            "frames_offloaded": self.frames_offloaded,
            "frames_to_peer": self.frames_to_peer,
            "frames_via_peer": self.frames_via_peer,
            "frames_forwarded": self.frames_forwarded,
            "forward_bytes": self.forward_bytes,
            "mode": self.mode,
            "placement_switches": self.switches,
            "offload_errors": self.offload_errors,
            "offload_fallbacks": self.offload_fallbacks,
            "last_offload_fallback": self.last_offload_fallback,
            "answers_refused": self.answers_refused,
            "frames_replayed": self.frames_replayed,
            "replay_kept": len(self.replay),
            "fragments_acked": acked,
            "fragments_unacked": unacked,
            "resends": self.resends,
            "outbox_spilled_total": self.outbox.spilled_total,
            "outbox_spilled_now": self.outbox.spilled(),
            "outbox_peak_memory_bytes": self.outbox.peak_memory_bytes,
            "seconds": wall_s,
            "fps": self.frames_done / wall_s,
            "frame_ms_p50": float(np.percentile(ms, 50)),
            "frame_ms_p95": float(np.percentile(ms, 95)),
            "stage_ms_total": st.stage_ms,
            "bytes_sent": self.bytes_sent,
            "sealing": self.seal_key is not None,
            "seal_ms_total": self.seal_s * 1e3,
            "bytes_sealed": self.bytes_sealed,
            "energy_security_j": self.device.p_active_w * self.seal_s,
            "fragment_bytes": self.fragment_bytes,
            "raw_rgbd_bytes": self.raw_rgbd_bytes,
            "offload_frame_bytes": self.offload_frame_bytes,
            "link_rate_bps": self.link_rate_bps,
            "link_rate_source": self.link_rate_source,
            "router_rtt_ms": self.router_rtt_ms,
            "link_rate_limit_bps": self.shaper.bucket.rate_bps if self.shaper is not None else None,
            "lan_rate_bps": self.lan_rate_bps,
            "cpu_share": self.throttle.share,
            "cpu_stalled_s": self.throttle.stalled_s,
            "ack_rtt_ms_p50": float(np.median(self.ack_rtt_ms.values())) if self.ack_rtt_ms else None,
            "placement": self.placement,
            "decisions_received": self.decisions_received,
            "scheduler_fallbacks": self.fallbacks,
            "profile": self.profile,
            "peer_frames_served": self.peer_workers.frames_received,
            "peer_sessions_open": len(self.peer_workers.sessions),
            "relayed_fragments": self.relayed_fragments,
            "relay_bytes": self.relay_bytes,
            "relay_unacked": sum(len(b) for b in self.relay_outboxes.values()),
            "energy_j": energy_j,
            "energy_source": "modelled",
            "energy_model": {
                "p_idle_w": d.p_idle_w,
                "p_active_w": d.p_active_w,
                "radio_j_per_byte": d.radio_j_per_byte,
                "t_exec_s": t_exec_s,
                "t_exec_clock": "thread CPU time / cpu_share",
                "t_exec_wall_s": t_exec_wall_s,
                "t_idle_s": t_idle_s,
            },
            "T_edge_cam_last": self.pipeline.T_edge_cam_last.tolist(),
        }
