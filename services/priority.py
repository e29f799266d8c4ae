"""Raising a service's CPU share while it has latency-bound work, on a host it shares.

Why this exists: with Linux's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``
is 1 on most desktop and many server kernels, and on this bench host) the CPU is shared between
*sessions* first, and a thread's nice only counts against the other threads of its own session.
The bench's orchestrator starts every node in a session of its own, so the cloud's fast path at
nice -10 still got one session's share, the same as each edge's: measured with four realtime edges
on two cores, a fragment's resampling took 660 ms of wall time for 234 ms of the thread's CPU,
and the edge's first fragment 2.2 s for 0.73 s.

:class:`SessionBoost` gives the session a lower nice (a larger weight) only while some thread is
inside it (the fast path storing, fusing or meshing a fragment), and puts the old value back when
the last one leaves, so that the cloud's background work (loop verification, offloaded frames)
still competes with the edges at an equal share. The cloud uses it only with
``cloud.session_boost``: measured with those four edges, the fragment-to-mesh p95 fell from
3.9-4.7 s to 1.8-3.5 s, but the edges that fuse their own frames kept 15-26 of their 240 frames
instead of 25-40, and the maps suffered (F-score 0.15-0.86 in five runs, 0.55-0.98 without).

Where autogroup is off, the process does not lead its own session (raising the weight would raise
its whole terminal session), or the kernel refuses (no CAP_SYS_NICE, inside most containers, where
cgroups share the CPU instead), it does nothing.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from types import TracebackType

log = logging.getLogger(__name__)

AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")
AUTOGROUP_SELF = Path("/proc/self/autogroup")


def _read_nice(path: Path) -> int:
    """The nice of an autogroup file's line, ``/autogroup-42 nice 0``."""
    parts = path.read_text().split()
    if len(parts) < 3 or parts[-2] != "nice":
        raise ValueError(f"{path}: unexpected content {' '.join(parts)!r}")
    return int(parts[-1])


class SessionBoost:
    """A re-entrant, thread-safe context that holds this session's autogroup nice at ``nice``
    (``wanted`` False: it does nothing).

    ``with boost: ...`` from any number of threads at once: the first to enter writes ``nice``,
    the last to leave writes back what was there. ``active`` says whether it can do anything
    here; ``writes`` counts the changes made (for stats and tests).
    """

    def __init__(
        self,
        nice: int,
        *,
        autogroup: Path = AUTOGROUP_SELF,
        enabled_flag: Path = AUTOGROUP_ENABLED,
        own_session: bool | None = None,
        wanted: bool = True,
    ) -> None:
        if not -20 <= nice <= 19:
            raise ValueError(f"nice must be in -20..19, got {nice}")
        self.nice = int(nice)
        self._path = autogroup
        self._lock = threading.Lock()
        self._depth = 0
        self._base: int | None = None
        self.writes = 0
        self.reason = ""
        if own_session is None:
            own_session = os.getsid(0) == os.getpid()
        try:
            if not wanted:
                self.reason = "not asked for"
            elif enabled_flag.read_text().strip() != "1":
                self.reason = "autogroup scheduling is off"
            elif not own_session:
                self.reason = "the process does not lead its own session"
            else:
                self._base = _read_nice(autogroup)
                if self._base <= self.nice:
                    self.reason = f"the session's nice is {self._base} already"
                    self._base = None
        except (OSError, ValueError) as e:
            self.reason = f"no autogroup here ({e})"
            self._base = None

    @property
    def active(self) -> bool:
        return self._base is not None

    def _write(self, value: int) -> None:
        try:
            self._path.write_text(f"{value}\n")
        except OSError as e:  # not permitted: give up for good, quietly after one line
            log.info("session priority left alone: %s", e)
            self.reason = f"not permitted ({e})"
            self._base = None
            return
        self.writes += 1

    def __enter__(self) -> SessionBoost:
        with self._lock:
            self._depth += 1
            if self._depth == 1 and self._base is not None:
                self._write(self.nice)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        with self._lock:
            self._depth -= 1
            if self._depth == 0 and self._base is not None:
                self._write(self._base)
