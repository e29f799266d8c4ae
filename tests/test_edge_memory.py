"""A long run keeps the edge's memory bounded: closed fragments leave the edge.

A 24-frame synthetic sequence (80x60) is looped 5 times through one ``EdgePipeline`` (frame
indices keep increasing, as a camera's would). After a warm-up loop, neither the process's
resident memory nor the Python heap may keep growing with the frames processed.
"""

from __future__ import annotations

import dataclasses
import gc
import tracemalloc
from pathlib import Path

import numpy as np

from edge_node.pipeline import EdgeParams, EdgePipeline
from edge_node.sources import SyntheticConfig, SyntheticSource
from proto import encode

LOOPS = 5


def _rss_bytes() -> int:
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE")


def test_memory_stays_bounded_over_a_looped_sequence() -> None:
    src = SyntheticSource(SyntheticConfig.from_preset("room", width=80, height=60, frames=24, laps=0.6))
    frames = [src.frame(i) for i in range(len(src))]
    # A small block budget keeps each fragment's grid small (Open3D zero-fills it up front).
    fusion = EdgeParams().fusion.model_copy(update={"block_count": 400})
    params = EdgeParams(fragment_frames=6, orb_features=200, cache_window_fragments=4, fusion=fusion)
    pipe = EdgePipeline("e0", src.intrinsics, params)
    sent_bytes = 0
    rss, heap = [], []
    tracemalloc.start()
    try:
        for loop in range(LOOPS):
            for f in frames:
                g = dataclasses.replace(
                    f, index=loop * len(frames) + f.index, timestamp_s=f.timestamp_s + loop * 10
                )
                for frag in pipe.process(g):
                    sent_bytes += len(encode(frag))  # sent, then dropped: the edge keeps no copy
            gc.collect()
            rss.append(_rss_bytes())
            heap.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
    st = pipe.stats
    assert st.frames == LOOPS * len(frames) and st.fragments >= LOOPS * len(frames) // 6 - 1
    assert sent_bytes > 0
    # Only the open fragment is held, and the cache only remembers its window.
    assert pipe._open is None or len(pipe._open.indices) <= params.fragment_frames
    assert len(pipe.cache._by_seq) <= params.cache_window_fragments
    # Python heap: what grows per frame (frame times) is capped; after the warm-up loop the
    # heap may not grow by more than 2 MB over 4 more loops.
    growth_heap = heap[-1] - heap[0]
    assert growth_heap < 2 * 2**20, [h // 1024 for h in heap]
    # Resident memory (Open3D's grids are outside the Python heap): a leak of one fragment's
    # grid per fragment would add >80 MB per fragment here; allow 60 MB of allocator noise.
    growth_rss = max(rss[1:]) - rss[1]
    assert growth_rss < 60 * 2**20, [r // 2**20 for r in rss]
    assert np.isfinite(st.cache_hit_ratio)
