"""The edge cache: delta updates for fragments, so a voxel block already sent is not sent again.

Why content, not keys: an edge's fragments are independent submaps. Each fragment has its own
TSDF in its own frame (anchored at its first camera pose, ``T_edge_frag``) and is fused from its
own frames only, so key ``k`` of fragment 7 and key ``k`` of fragment 8 are, in general, different
pieces of space holding different observations. "The same block" can therefore only honestly
mean the same *content*: the quantised bytes (``tsdf_q``, ``weight_q``, ``color_q``) the wire
would carry. Each block of a closing fragment is looked up (one *access*) by a 128-bit BLAKE2b
digest of those bytes among the blocks this edge sent in its last ``window_fragments``
fragments. A *hit* is sent as a reference instead of voxels: its key here plus the ``seq`` and
key of the earlier fragment that carried the bytes. The cloud rebuilds it exactly
(:func:`resolve_cached_blocks`): the content is byte-identical by construction.

Where hits come from, so the ratio is read correctly:

* a camera standing still: consecutive fragments are re-anchored at (nearly) the same pose and
  fused from (nearly) the same view; on exact depth (the synthetic renderer) their blocks are
  identical key by key and the whole fragment collapses to references;
* blocks that quantise to the same bytes anywhere: free-space blocks seen by every integrated
  frame of a fragment (``tsdf_q = 127`` everywhere, the same weight, colour cleared outside the
  colour band). Such blocks compress to a few bytes under zstd anyway, so the bytes saved on the
  wire are far fewer than ``hits x block size``; ``bytes_saved_raw`` counts the uncompressed
  quantised bytes not sent, and only a before/after of the encoded size says what the wire saved.

A moving camera on real (noisy) depth gets few hits: every observation changes a block.

Only earlier fragments are referenced (never the fragment itself), and only the copy that
carried the voxels (a reference never points at a reference), so the cloud resolves each
reference with one lookup. Entries of fragments older than the window are forgotten, which
bounds the edge's memory and tells the cloud how long it must keep an edge's recent fragments'
blocks: ``window_fragments`` fragments. A referenced fragment that the cloud does not hold (yet:
a resend may arrive out of order) makes :func:`resolve_cached_blocks` raise
:class:`CacheMissError`, so the cloud can hold the fragment back until the earlier one arrives.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_node.blocks import QuantisedBlocks, encode_keys


class CacheMissError(ValueError):
    """A fragment references a block of an earlier fragment that the resolver does not hold."""


@dataclass
class CacheSplit:
    """A quantised fragment split into blocks to send and blocks sent before (references)."""

    send: QuantisedBlocks
    ref_keys: np.ndarray  # (M,3) int32 keys in this fragment
    ref_src_seq: np.ndarray  # (M,) int32 seq of the fragment that carried the voxels
    ref_src_keys: np.ndarray  # (M,3) int32 keys there
    bytes_saved_raw: int
    hits: int  # blocks found in the cache (sent as references only when references are on)


def block_digests(q: QuantisedBlocks) -> list[bytes]:
    """One 128-bit digest per block of its quantised tsdf, weight and colour bytes."""
    n = q.keys.shape[0]
    if n == 0:  # a fragment that touched no block (every frame lost or skipped)
        return []
    t = q.tsdf_q.reshape(n, -1)
    w = q.weight_q.reshape(n, -1)
    c = q.color_q.reshape(n, -1)
    out = []
    for i in range(n):
        h = hashlib.blake2b(digest_size=16)
        h.update(t[i].data)
        h.update(w[i].data)
        h.update(c[i].data)
        out.append(h.digest())
    return out


class BlockCache:
    """What this edge sent in its last ``window_fragments`` fragments, by block content.

    ``window_fragments == 0`` disables references (every block is sent) but still counts what
    would have hit, so the ratio can be measured before the cloud decodes references.
    """

    def __init__(self, window_fragments: int = 8, send_references: bool = True) -> None:
        if window_fragments < 0:
            raise ValueError(f"window_fragments must be >= 0, got {window_fragments}")
        self.window_fragments = int(window_fragments)
        self.send_references = bool(send_references)
        self._where: dict[bytes, tuple[int, tuple[int, int, int]]] = {}
        self._by_seq: deque[tuple[int, list[bytes]]] = deque()
        self.accesses = 0
        self.hits = 0
        self.bytes_saved_raw = 0

    @property
    def hit_ratio(self) -> float:
        """``hits / accesses`` over every block this cache has seen (0 before any access)."""
        return self.hits / self.accesses if self.accesses else 0.0

    def __len__(self) -> int:
        return len(self._where)

    def _evict_before(self, first_seq: int) -> None:
        """Forget the blocks of every fragment before ``first_seq``."""
        while self._by_seq and self._by_seq[0][0] < first_seq:
            _, old = self._by_seq.popleft()
            for d in old:
                self._where.pop(d, None)

    def split(self, seq: int, q: QuantisedBlocks) -> CacheSplit:
        """Look every block of fragment ``seq`` up, record the ones it sends, return the split."""
        if self._by_seq and seq <= self._by_seq[-1][0]:
            raise ValueError(f"fragment seq {seq} is not after the last cached seq {self._by_seq[-1][0]}")
        # Forget what is out of the window before looking up, not only after: where the seqs
        # jump (an offload session made the fragments between), a block must not be referenced
        # in a fragment that left the window, which the cloud keeps no longer.
        self._evict_before(seq - self.window_fragments)
        digests = block_digests(q)
        n = len(digests)
        hit = np.zeros(n, bool)
        src_seq = np.zeros(n, np.int32)
        src_key = np.zeros((n, 3), np.int32)
        for i, d in enumerate(digests):
            w = self._where.get(d)
            if w is not None:
                hit[i] = True
                src_seq[i] = w[0]
                src_key[i] = w[1]
        self.accesses += n
        self.hits += int(hit.sum())
        refs = self.send_references and self.window_fragments > 0
        send_mask = ~hit if refs else np.ones(n, bool)
        per_block = q.nbytes // n if n else 0
        saved = (per_block - 3 * 4) * int((~send_mask).sum())
        if refs:
            self.bytes_saved_raw += saved
        sent: list[bytes] = []
        for i in np.flatnonzero(send_mask):
            d = digests[i]
            if d not in self._where:
                k = q.keys[i]
                self._where[d] = (int(seq), (int(k[0]), int(k[1]), int(k[2])))
                sent.append(d)
        self._by_seq.append((int(seq), sent))
        self._evict_before(seq + 1 - self.window_fragments)  # memory bounded by the window
        keep = np.flatnonzero(send_mask)
        rm = np.flatnonzero(~send_mask)
        return CacheSplit(
            send=QuantisedBlocks(q.keys[keep], q.tsdf_q[keep], q.weight_q[keep], q.color_q[keep]),
            ref_keys=q.keys[rm].astype(np.int32),
            ref_src_seq=src_seq[rm],
            ref_src_keys=src_key[rm],
            bytes_saved_raw=saved if refs else 0,
            hits=int(hit.sum()),
        )


def fragment_blocks(frag: object) -> QuantisedBlocks:
    """The blocks a ``proto.Fragment`` carries itself (its voxels, not its references)."""
    return QuantisedBlocks(
        np.asarray(frag.block_keys, np.int32),  # type: ignore[attr-defined]
        np.asarray(frag.tsdf_q),  # type: ignore[attr-defined]
        np.asarray(frag.weight_q),  # type: ignore[attr-defined]
        np.asarray(frag.color_q),  # type: ignore[attr-defined]
    )


def resolve_cached_blocks(frag: object, lookup: Callable[[int], QuantisedBlocks | None]) -> QuantisedBlocks:
    """All blocks of a ``proto.Fragment``: its own plus its references, rebuilt from earlier ones.

    ``lookup(seq)`` returns the blocks the same edge's fragment ``seq`` carried (what this
    function returned for it, or just its own voxels), or ``None`` if that fragment is not held.
    Raises :class:`CacheMissError` naming the missing fragment or block.
    """
    own = fragment_blocks(frag)
    ref_keys = getattr(frag, "cached_block_keys", None)
    if ref_keys is None or len(ref_keys) == 0:
        return own
    src_seq = np.asarray(frag.cached_block_src_seq, np.int64)  # type: ignore[attr-defined]
    src_keys = np.asarray(frag.cached_block_src_keys, np.int32)  # type: ignore[attr-defined]
    n = src_seq.shape[0]
    R = own.block_resolution
    tsdf = np.empty((n, R, R, R), np.int8)
    weight = np.empty((n, R, R, R), np.uint8)
    color = np.empty((n, R, R, R, 3), np.uint8)
    for s in np.unique(src_seq):
        src = lookup(int(s))
        if src is None:
            raise CacheMissError(
                f"fragment {frag.seq} references fragment {int(s)}, which is not held"  # type: ignore[attr-defined]
            )
        if src.keys.shape[0] and src.block_resolution != R:
            raise CacheMissError(
                f"fragment {int(s)} has block resolution {src.block_resolution}, expected {R}"
            )
        rows = np.flatnonzero(src_seq == s)
        codes = encode_keys(src.keys)
        order = np.argsort(codes)
        want = encode_keys(src_keys[rows])
        j = np.minimum(np.searchsorted(codes[order], want), max(codes.size - 1, 0))
        found = codes.size > 0 and np.array_equal(codes[order][j], want)
        if not found:
            bad = rows[0] if codes.size == 0 else rows[np.flatnonzero(codes[order][j] != want)[0]]
            raise CacheMissError(f"fragment {int(s)} holds no block at key {src_keys[bad].tolist()}")
        at = order[j]
        tsdf[rows], weight[rows], color[rows] = src.tsdf_q[at], src.weight_q[at], src.color_q[at]
    return QuantisedBlocks(
        np.concatenate([own.keys, np.asarray(ref_keys, np.int32)]),
        np.concatenate([own.tsdf_q, tsdf]),
        np.concatenate([own.weight_q, weight]),
        np.concatenate([own.color_q, color]),
    )


def expand_fragment(frag: object, lookup: Callable[[int], QuantisedBlocks | None]) -> object:
    """A self-contained copy of a ``proto.Fragment``: references replaced by the blocks they name.

    What a cloud that fuses plain fragments calls first (see :func:`resolve_cached_blocks`).
    """
    if getattr(frag, "cached_block_keys", None) is None:
        return frag
    return with_blocks(frag, resolve_cached_blocks(frag, lookup))


def with_blocks(frag: object, q: QuantisedBlocks) -> object:
    """A copy of a ``proto.Fragment`` that carries the blocks ``q`` and no references."""
    return frag.model_copy(  # type: ignore[attr-defined]
        update={
            "block_keys": q.keys,
            "tsdf_q": q.tsdf_q,
            "weight_q": q.weight_q,
            "color_q": q.color_q,
            "cached_block_keys": None,
            "cached_block_src_seq": None,
            "cached_block_src_keys": None,
        }
    )


class FragmentResolver:
    """The cloud side of the cache for one edge: the last ``window_fragments`` fragments' blocks.

    ``expand(frag)`` returns the self-contained fragment and remembers its blocks; fragments must
    come in ``seq`` order per edge (hold back one that raises :class:`CacheMissError`).
    """

    def __init__(self, window_fragments: int = 8) -> None:
        self.window_fragments = int(window_fragments)
        self._held: dict[tuple[str, int], QuantisedBlocks] = {}

    def expand(self, frag: object) -> object:
        edge = str(frag.edge_id)  # type: ignore[attr-defined]
        seq = int(frag.seq)  # type: ignore[attr-defined]
        full = expand_fragment(frag, lambda s: self._held.get((edge, s)))
        self._held[(edge, seq)] = fragment_blocks(full)
        for key in [k for k in self._held if k[0] == edge and k[1] <= seq - self.window_fragments]:
            del self._held[key]
        return full
