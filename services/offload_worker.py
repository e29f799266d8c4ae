"""Fusing frames that another edge offloaded, with that edge's own pipeline code.

Shared by the cloud (placement ``cloud``) and by a peer edge (placement ``peer:<id>``): both
receive the same ``FramePacket`` / ``OffloadEnd`` protocol and run one :class:`EdgePipeline` per
offloading edge, numbering fragments in the origin edge's sequence so that the cloud sees one
unbroken stream whichever node fused each part of it. What happens to a fragment (stored and
fused in the cloud, relayed to the cloud by a peer) is the caller's ``on_fragment`` callback.

Handover: after each fragment it hands on, the worker answers the packet with an
:class:`OffloadProgress` (the caller publishes it where it publishes ``OffloadDone``: the
origin's ack key, or the peer-done key), saying which of the session's packets that fragment
covers and the pose of its last frame. The origin keeps every packet sent since the last such
point that is durable (the cloud stores a fragment before ``on_fragment`` returns; a peer's
relayed fragment is durable once the cloud acks it), so that when this node goes away it can
re-process exactly the packets that are in no stored fragment, from that pose, numbering its
fragments on from there: no frame lost, none fused twice.

Execution time for the energy model is this thread's CPU time (``time.thread_time``, plus the
fragment closes the pipeline runs on its worker thread), not wall
time: on a shared host the emulated nodes (edges, peer, cloud) take the same cores in turn, and
a frame's wall time grows with whatever else runs, not with its own work (measured here: 40
frames of the 160×120 room, 1.2 s of thread CPU alone and with two busy-loop processes beside
it, while the wall time went from 1.7 s to 4.0 s). Open3D's TBB helper threads are not in it
(about 0.3 of the pipeline's CPU here), the same share for every node that runs this code.
``wall_busy_s`` keeps the wall time.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_node.offload import FrameDecodeError, decode_frame
from edge_node.pipeline import EdgeParams, EdgePipeline
from proto import Fragment, FramePacket, OffloadDone, OffloadEnd, OffloadProgress
from services.samples import Samples

WARMUP_PACKETS = 2  # a session's first packets, left out of the frame time a node reports


@dataclass
class OffloadSession:
    """One origin edge's open offload session on this node."""

    session: int
    pipeline: EdgePipeline | None  # None: the session's first packet never arrived here
    next_packet: int = 0  # packets 0 .. next_packet - 1 were taken in, in order
    gaps: int = 0
    # A packet went missing (a router outage, a start never seen): nothing after it is taken
    # in, and the end's answer says how far the session got, so that the origin re-processes
    # the rest itself instead of the map having a hole.
    broken: bool = False
    packets_refused: int = 0
    # The last point the origin holds as durable: (packets before it, the next fragment's seq,
    # the pose of the frame before it), from the last OffloadProgress sent; None before one.
    durable: tuple[int, int, np.ndarray] | None = None
    # A fragment could not be handed on (the store failed, it did not encode): the session
    # takes in nothing more and its end sends the origin back to ``durable``, to re-make it.
    failed: bool = False
    start_seq: int = 0  # the session's first fragment number


class OffloadWorkers:
    """Per-origin pipelines for offloaded frames; one instance per serving node.

    ``resume_seq(edge_id)`` answers where an origin should resume when it closes a session this
    node does not know (nothing arrived, or the node restarted); ``None`` lets the origin keep
    its own count. Not thread-safe: call it from one thread.
    """

    def __init__(
        self,
        params: EdgeParams,
        on_fragment: Callable[[Fragment], None],
        log: logging.Logger,
        resume_seq: Callable[[str], int | None] | None = None,
        max_fragment_bytes: int | None = None,
    ) -> None:
        self.params = params
        self.max_fragment_bytes = max_fragment_bytes  # each fragment's block budget fits it
        self._on_fragment = on_fragment
        self._callback_s = 0.0
        self._callback_cpu_s = 0.0
        self._background_cpu_s = 0.0  # fragment closes on the pipelines' worker threads
        self.log = log
        self.resume_seq = resume_seq or (lambda _edge_id: None)
        self.sessions: dict[str, OffloadSession] = {}
        self.frames_received = 0
        self.frames_rejected = 0
        self.stale_packets = 0  # packets of a session older than the one open for their origin
        self.fragments_failed = 0  # fragments on_fragment refused (their frames go back to the origin)
        self.packets_failed = 0  # packets whose tracking or fusion raised (likewise)
        self.frame_ms = Samples()  # wall ms per tracked-and-fused frame (latency)
        # The same and the wall ms per whole packet (decoding too), leaving out each session's
        # first WARMUP_PACKETS: a session's start (its pipeline made, the first step seeded from
        # features) is not what its frames cost. What this node reports as its frame time.
        self.steady_frame_ms = Samples()
        self.steady_packet_ms = Samples()
        self.busy_s = 0.0  # thread CPU seconds of decoding, tracking and fusing (energy)
        self.last_busy_s = 0.0
        self.wall_busy_s = 0.0
        self.last_wall_busy_s = 0.0
        # Where each origin's fragment numbering stood when its last session here closed, and
        # that close itself (a re-sent end of the same session gets the same answer).
        self._last_next_seq: dict[str, int] = {}
        self._last_done: dict[str, OffloadDone] = {}

    def on_fragment(self, frag: Fragment) -> None:
        """Hand a fragment on; its time (storing, fusing into the map, relaying) is not ours."""
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            self._on_fragment(frag)
        finally:
            self._callback_s += time.perf_counter() - t0
            self._callback_cpu_s += time.thread_time() - c0

    def handle(self, msg: FramePacket | OffloadEnd) -> OffloadDone | OffloadProgress | None:
        """Process one message; returns what to send back to the origin: the ``OffloadDone`` for
        an ``OffloadEnd``, an ``OffloadProgress`` for a packet that closed a fragment, else None.

        ``busy_s`` grows by the thread CPU time spent decoding, tracking and fusing the frame
        into its fragment (``wall_busy_s`` by the wall time), not by what ``on_fragment`` does
        with a finished fragment; ``last_busy_s`` / ``last_wall_busy_s`` are those times for
        this message.
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        cb0, cbc0, bg0 = self._callback_s, self._callback_cpu_s, self._background_cpu_s
        n0 = len(self.frame_ms)
        try:
            if isinstance(msg, FramePacket):
                return self.packet(msg)
            return self.end(msg)
        finally:
            self.last_wall_busy_s = max(0.0, time.perf_counter() - t0 - (self._callback_s - cb0))
            self.last_busy_s = max(
                0.0,
                time.thread_time() - c0 - (self._callback_cpu_s - cbc0) + (self._background_cpu_s - bg0),
            )
            self.wall_busy_s += self.last_wall_busy_s
            self.busy_s += self.last_busy_s
            if isinstance(msg, FramePacket) and msg.seq >= WARMUP_PACKETS and len(self.frame_ms) > n0:
                self.steady_packet_ms.append(self.last_wall_busy_s * 1e3)

    def packet(self, pkt: FramePacket) -> OffloadProgress | None:
        """Track and fuse one offloaded frame (the first of a session only sets the reference);
        returns the progress note when the frame closed a fragment (handed on by then)."""
        edge_id = pkt.meta.edge_id
        try:
            frame = decode_frame(pkt)
        except FrameDecodeError as e:
            self.frames_rejected += 1
            self.log.warning("offloaded frame refused: %s", e)
            return None
        w = self.sessions.get(edge_id)
        starts = pkt.seq == 0 and (pkt.fragment_seq_start is not None or pkt.T_edge_cam_ref is not None)
        if starts:
            pipeline = EdgePipeline(
                edge_id, frame.intrinsics, self.params, max_fragment_bytes=self.max_fragment_bytes
            )
            w = self.sessions[edge_id] = OffloadSession(pkt.session, pipeline)
            pipeline.next_seq = w.start_seq = pkt.fragment_seq_start or 0
            if pkt.T_edge_cam_ref is not None:
                pipeline.resume(
                    frame.color, frame.depth_m, pkt.T_edge_cam_ref, pipeline.next_seq, frame.index
                )
                return None
        elif w is not None and pkt.session < w.session:
            # A packet of an older session that arrives late (held up on the way, e.g. by a peer
            # that forwarded it after its origin had moved on): it must not replace the session
            # open now. Its frames were re-processed by the origin when it closed that session.
            self.stale_packets += 1
            return None
        elif w is None or w.session != pkt.session:
            # Its start (the reference frame, or the first frame's fragment number) never came:
            # where its fragments go is unknown, so none of its packets are taken in.
            self.log.warning(
                "offload session %d of %s: packet %d arrived without the session's start; "
                "its frames are left to the origin",
                pkt.session,
                edge_id,
                pkt.seq,
            )
            w = self.sessions[edge_id] = OffloadSession(pkt.session, None, broken=True)
        assert w.pipeline is not None or w.broken
        if not w.broken and pkt.seq > w.next_packet:
            w.gaps += pkt.seq - w.next_packet
            w.broken = True
            self.log.warning(
                "offload session %d of %s: packets %d..%d missing; from packet %d on its frames "
                "are left to the origin",
                pkt.session,
                edge_id,
                w.next_packet,
                pkt.seq - 1,
                w.next_packet,
            )
        if w.broken or pkt.seq < w.next_packet:  # after a hole, or a duplicate
            w.packets_refused += 1
            return None
        assert w.pipeline is not None
        self.frames_received += 1
        w.next_packet = pkt.seq + 1
        t0 = time.perf_counter()
        bg0 = w.pipeline.stats.background_cpu_s  # a fragment closed in a worker thread
        try:
            frags = w.pipeline.process(frame)
        except Exception:  # one bad frame (say, an index not after the last): not the worker
            self._fail(w, edge_id, f"packet {pkt.seq} failed")
            self.packets_failed += 1
            return None
        self._background_cpu_s += w.pipeline.stats.background_cpu_s - bg0
        frame_ms = (time.perf_counter() - t0) * 1e3
        self.frame_ms.append(frame_ms)
        if pkt.seq >= WARMUP_PACKETS:
            self.steady_frame_ms.append(frame_ms)
        for frag in frags:
            if not self._hand_on(w, edge_id, frag):
                return None
        if not frags:
            return None
        # A fragment closes when the next frame arrives (or, over the block budget, just before
        # it is fused): it holds the packets before this one.
        last = frags[-1]
        T_last = last.T_edge_frag @ last.T_frag_cam[-1]
        w.durable = (pkt.seq, last.seq + 1, T_last)
        return OffloadProgress(
            edge_id=edge_id,
            session=w.session,
            fragment_seq=last.seq,
            packets_before=pkt.seq,
            T_edge_cam_last=T_last,
        )

    def _hand_on(self, w: OffloadSession, edge_id: str, frag: Fragment) -> bool:
        """``on_fragment``; False, with the session marked failed, when it raised: no progress
        is sent past the fragment, so the origin keeps its frames and re-makes it."""
        try:
            self.on_fragment(frag)
            return True
        except Exception:  # the store, the encoder: the frames must not be lost with it
            self._fail(w, edge_id, f"fragment {frag.seq} not handed on")
            self.fragments_failed += 1
            return False

    def _fail(self, w: OffloadSession, edge_id: str, what: str) -> None:
        """Mark ``w`` failed (in an ``except``: the traceback is logged): it takes in no more
        packets, and its end sends the origin back to the last durable point."""
        self.log.exception(
            "offload session %d of %s: %s; the origin re-processes its frames from the last durable point",
            w.session,
            edge_id,
            what,
        )
        w.failed = w.broken = True

    def end(self, end: OffloadEnd) -> OffloadDone:
        """Close a session: flush (or finish, at the end of the stream) its open fragment."""
        w = self.sessions.get(end.edge_id)
        last = self._last_done.get(end.edge_id)
        if (w is None or w.session != end.session) and last is not None and last.session == end.session:
            self.log.info("offload session %d of %s: end re-sent, answered again", end.session, end.edge_id)
            return last
        if w is None or w.session != end.session:
            known = self.resume_seq(end.edge_id)
            if known is None:
                known = self._last_next_seq.get(end.edge_id, 0)
            self.log.error("offload session %d of %s unknown here", end.session, end.edge_id)
            return OffloadDone(
                edge_id=end.edge_id,
                session=end.session,
                next_fragment_seq=known,
                frames_processed=0,
                frames_lost=end.frames_sent,
            )
        if w.pipeline is None:  # its start never came: nothing of it was taken in
            del self.sessions[end.edge_id]
            known = self.resume_seq(end.edge_id)
            return OffloadDone(
                edge_id=end.edge_id,
                session=end.session,
                next_fragment_seq=known if known is not None else self._last_next_seq.get(end.edge_id, 0),
                frames_processed=0,
                frames_lost=end.frames_sent,
                packets_processed=0,
            )
        # Packets sent that never arrived (the tail of a session cut off, or everything after
        # a hole): the origin re-processes them from where this session stops, so the stream
        # does not end here even if the origin said it does.
        missing = max(0, end.frames_sent - w.next_packet)
        if missing:
            self.log.warning(
                "offload session %d of %s: %d of its %d packets taken in; the origin re-processes the rest",
                end.session,
                end.edge_id,
                w.next_packet,
                end.frames_sent,
            )
        p = w.pipeline
        if not w.failed:
            frag = p.finish(frames_total=end.frames_total) if end.end_of_stream and not missing else p.flush()
            if frag is not None:
                self._hand_on(w, end.edge_id, frag)
        if w.failed:
            return self._failed_done(w, end)
        del self.sessions[end.edge_id]
        self._last_next_seq[end.edge_id] = p.next_seq
        done = OffloadDone(
            edge_id=end.edge_id,
            session=end.session,
            next_fragment_seq=p.next_seq,
            frames_processed=p.stats.frames,
            frames_lost=p.stats.frames_lost + missing,
            packets_processed=w.next_packet,
            T_edge_cam_last=p.T_edge_cam_last,
        )
        self._last_done[end.edge_id] = done
        return done

    def _failed_done(self, w: OffloadSession, end: OffloadEnd) -> OffloadDone:
        """The end of a session whose fragment was not handed on: the origin resumes from the
        last progress it got (with no pose, before any: from where the session started)."""
        del self.sessions[end.edge_id]
        packets, next_seq, T = w.durable if w.durable is not None else (0, w.start_seq, None)
        done = OffloadDone(
            edge_id=end.edge_id,
            session=end.session,
            next_fragment_seq=next_seq,
            frames_processed=0,
            frames_lost=max(0, end.frames_sent - packets),
            packets_processed=packets,
            T_edge_cam_last=T,
        )
        self._last_next_seq[end.edge_id] = next_seq
        self._last_done[end.edge_id] = done
        return done
