"""Place recognition over fragments: a bag of binary words with TF-IDF weights.

Every fragment carries the ORB descriptors of its keyframes. Comparing two fragments by matching
their descriptors costs milliseconds per pair, so asking "which earlier fragment shows this
place?" against hundreds of fragments needs a global descriptor: each ORB descriptor is quantised
to its nearest *word* of a small vocabulary, a fragment becomes a histogram of words, words are
weighted by TF-IDF (a word seen in every fragment — floor texture, a wall's edge — says little)
and fragments are ranked by the cosine of their weighted histograms, one matrix-vector product
for the whole index.

The vocabulary is learnt by k-majority clustering (k-means for binary vectors: Hamming distance
to assign, a per-bit majority vote to update, k-means++ seeding) from the descriptors of the
first fragments the index sees, once ``train_min_descriptors`` have arrived (or at the first
query, from what is there): the cloud has no offline training set for a new site. After that the
vocabulary is fixed, so stored histograms stay comparable. A trained vocabulary can be kept
(:attr:`Vocabulary.words`) and handed to the next run.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Hashable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

DESCRIPTOR_BYTES = 32


class PlaceRecognitionError(ValueError):
    """Bad input to the place index (descriptor shape or dtype, duplicate or unknown key)."""


class PlaceParams(BaseModel):
    """Settings of the place index (``cloud.place_recognition``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a misspelt option is an error

    n_words: int = Field(500, ge=2, le=65536, description="vocabulary size")
    train_min_descriptors: int = Field(4000, ge=2, description="train once this many have arrived")
    train_max_descriptors: int = Field(20000, ge=2, description="subsample for training beyond this")
    kmajority_iterations: int = Field(
        8, ge=1, description="most k-majority clustering rounds when learning the vocabulary"
    )
    min_words_per_fragment: int = Field(10, ge=1, description="fragments with fewer are not indexed")
    seed: int = Field(0, description="random seed of vocabulary training and its subsampling")


def _check_descriptors(descriptors: np.ndarray, what: str) -> np.ndarray:
    d = np.asarray(descriptors)
    if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
        raise PlaceRecognitionError(
            f"{what} must be (K, {DESCRIPTOR_BYTES}) uint8 ORB descriptors, got {d.shape} {d.dtype}"
        )
    return np.ascontiguousarray(d)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,32) × (m,32) uint8 -> (n,m) Hamming distances (for small sets; cv2 is used in bulk)."""
    return np.bitwise_count(a[:, None, :] ^ b[None, :, :]).sum(axis=-1, dtype=np.int32)


class Vocabulary:
    """Binary visual words (``words``: (W, 32) uint8) and nearest-word quantisation."""

    def __init__(self, words: np.ndarray) -> None:
        self.words = _check_descriptors(words, "words")
        if len(self.words) < 2:
            raise PlaceRecognitionError(f"a vocabulary needs at least 2 words, got {len(self.words)}")
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)

    def __len__(self) -> int:
        return int(self.words.shape[0])

    def quantise(self, descriptors: np.ndarray) -> np.ndarray:
        """Index of the nearest word for each descriptor, (K,) int64."""
        d = _check_descriptors(descriptors, "descriptors")
        if len(d) == 0:
            return np.zeros(0, np.int64)
        matches = self._matcher.match(d, self.words)
        out = np.empty(len(d), np.int64)
        for m in matches:
            out[m.queryIdx] = m.trainIdx
        return out

    @classmethod
    def train(cls, descriptors: np.ndarray, n_words: int, iterations: int = 8, seed: int = 0) -> Vocabulary:
        """k-majority clustering of ``descriptors`` into at most ``n_words`` words."""
        d = _check_descriptors(descriptors, "training descriptors")
        uniq = np.unique(d, axis=0)
        k = min(int(n_words), len(uniq))
        if k < 2:
            raise PlaceRecognitionError(
                f"need at least 2 distinct descriptors to train a vocabulary, got {len(uniq)}"
            )
        rng = np.random.default_rng(seed)
        # k-means++ seeding under Hamming distance: spread-out seeds, fewer empty clusters.
        centres = np.empty((k, DESCRIPTOR_BYTES), np.uint8)
        centres[0] = uniq[rng.integers(len(uniq))]
        dist = np.bitwise_count(uniq ^ centres[0]).sum(axis=1, dtype=np.int64)
        for i in range(1, k):
            p = dist.astype(np.float64) ** 2
            total = p.sum()
            j = int(rng.choice(len(uniq), p=p / total)) if total > 0 else int(rng.integers(len(uniq)))
            centres[i] = uniq[j]
            dist = np.minimum(dist, np.bitwise_count(uniq ^ centres[i]).sum(axis=1, dtype=np.int64))
        bits = np.unpackbits(d, axis=1).astype(np.int32)  # (N, 256)
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
        labels = np.full(len(d), -1, np.int64)
        for _ in range(iterations):
            new = np.empty(len(d), np.int64)
            dists = np.empty(len(d), np.int64)
            for m in matcher.match(d, centres):
                new[m.queryIdx] = m.trainIdx
                dists[m.queryIdx] = int(m.distance)
            if np.array_equal(new, labels):
                break
            labels = new
            counts = np.bincount(labels, minlength=k)
            # Per-cluster bit counts by sorting and segment sums (np.add.at is 50× slower).
            order = np.argsort(labels, kind="stable")
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            sums = np.zeros((k, bits.shape[1]), np.int64)
            nz = counts > 0
            sums[nz] = np.add.reduceat(bits[order], starts[nz], axis=0)
            filled = counts > 0
            centres[filled] = np.packbits((2 * sums[filled] > counts[filled, None]).astype(np.uint8), axis=1)
            # An empty cluster takes over the descriptor that is worst served now.
            empty = np.flatnonzero(~filled)
            if len(empty):
                worst = np.argsort(-dists)[: len(empty)]
                centres[empty[: len(worst)]] = d[worst]
        return cls(centres)


class PlaceIndex:
    """TF-IDF bag-of-words index of fragments; :meth:`query` ranks them by cosine similarity."""

    def __init__(self, params: PlaceParams | None = None, vocabulary: Vocabulary | None = None) -> None:
        self.params = params or PlaceParams()
        self.vocabulary = vocabulary
        self._keys: list[Hashable] = []
        self._row: dict[Hashable, int] = {}
        self._pending: dict[Hashable, np.ndarray] = {}  # raw descriptors until the vocabulary exists
        self._pending_count = 0
        self._tf = np.zeros((0, 0), np.float32)  # (capacity, W) term frequencies
        self._alive = np.zeros(0, bool)
        self._df = np.zeros(0, np.int64)  # fragments containing each word
        self._weighted: np.ndarray | None = None  # cached L2-normalised TF-IDF rows
        self._idf: np.ndarray | None = None
        self._last_histogram: tuple[np.ndarray, Vocabulary, np.ndarray] | None = None
        # The vocabulary is learnt on demand (the default: tests, offline replays) or, with
        # ``defer_training`` (the cloud service), by the caller: :attr:`training_due` says it can
        # be, from :meth:`training_set`, and :meth:`install` puts it in. Until then the fragments
        # wait unindexed and queries find nothing.
        self.defer_training = False

    # -- content ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._row) + len(self._pending)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._row or key in self._pending

    @property
    def trained(self) -> bool:
        return self.vocabulary is not None

    def add(self, fragment_key: Hashable, descriptors: np.ndarray) -> bool:
        """Index a fragment's descriptors; False (not indexed) when it has too few of them."""
        d = _check_descriptors(descriptors, f"descriptors of {fragment_key!r}")
        if fragment_key in self:
            raise PlaceRecognitionError(f"fragment {fragment_key!r} is already indexed")
        if len(d) < self.params.min_words_per_fragment:
            return False
        if self.vocabulary is None:
            self._pending[fragment_key] = d
            self._pending_count += len(d)
            if self.training_due and not self.defer_training:
                self.train()
            return True
        self._insert(fragment_key, self._histogram(d))
        return True

    def remove(self, fragment_key: Hashable) -> None:
        """Forget a fragment (e.g. one the cloud dropped)."""
        if fragment_key in self._pending:
            self._pending_count -= len(self._pending.pop(fragment_key))
            return
        row = self._row.pop(fragment_key, None)
        if row is None:
            raise PlaceRecognitionError(f"fragment {fragment_key!r} is not indexed")
        self._df -= (self._tf[row] > 0).astype(np.int64)
        self._alive[row] = False
        self._tf[row] = 0.0
        self._keys[row] = None
        self._weighted = None

    @property
    def pending_descriptors(self) -> int:
        """Descriptors of the fragments waiting for the vocabulary."""
        return self._pending_count

    @property
    def training_due(self) -> bool:
        """No vocabulary yet, and enough descriptors have arrived to learn one."""
        return self.vocabulary is None and self._pending_count >= self.params.train_min_descriptors

    def training_set(self) -> tuple[np.ndarray, int]:
        """The descriptors to learn the vocabulary from (the fragments' so far, subsampled
        beyond ``train_max_descriptors``; a copy) and the vocabulary size for them."""
        if not self._pending:
            raise PlaceRecognitionError("no descriptors to train a vocabulary from")
        alld = np.concatenate(list(self._pending.values()))
        cap = self.params.train_max_descriptors
        if len(alld) > cap:
            rng = np.random.default_rng(self.params.seed)
            alld = alld[rng.choice(len(alld), cap, replace=False)]
        # A vocabulary much larger than a tenth of the training set would mostly hold singletons.
        return alld, max(2, min(self.params.n_words, len(alld) // 10))

    def install(self, vocabulary: Vocabulary) -> list[Hashable]:
        """Use ``vocabulary`` (learnt from :meth:`training_set`, perhaps on another thread) and
        index the fragments that waited for it; returns their keys, in the order they came."""
        if self.vocabulary is not None:
            raise PlaceRecognitionError("the index has a vocabulary already")
        self.vocabulary = vocabulary
        pending, self._pending, self._pending_count = self._pending, {}, 0
        for key, d in pending.items():
            self._insert(key, self._histogram(d))
        return list(pending)

    def train(self) -> None:
        """Learn the vocabulary from the fragments seen so far and index them with it."""
        if self.vocabulary is not None:
            return
        d, n_words = self.training_set()
        self.install(Vocabulary.train(d, n_words, self.params.kmajority_iterations, self.params.seed))

    # -- queries ---------------------------------------------------------------------------
    def query(
        self,
        descriptors: np.ndarray,
        k: int = 5,
        exclude: Collection[Hashable] | Callable[[Hashable], bool] | None = None,
        min_score: float = 0.0,
    ) -> list[tuple[Hashable, float]]:
        """The ``k`` indexed fragments most similar to ``descriptors``, best first.

        ``exclude`` holds keys (or is a predicate on keys) never to return, e.g. the query
        fragment itself and its temporal neighbours on the same edge. Scores are cosines of
        TF-IDF vectors in [0, 1].
        """
        d = _check_descriptors(descriptors, "query descriptors")
        if k < 1:
            raise PlaceRecognitionError(f"k must be at least 1, got {k}")
        if self.vocabulary is None:
            if not self._pending or self.defer_training:
                return []
            self.train()
        if not self._row or len(d) == 0:
            return []
        D, idf = self._matrix()
        q = self._histogram(d) * idf
        norm = float(np.linalg.norm(q))
        if norm == 0.0:
            return []
        scores = D @ (q / norm)
        scores[~self._alive[: len(scores)]] = -1.0
        if exclude is not None:
            skip = exclude if callable(exclude) else (lambda key, s=set(exclude): key in s)
            for key, row in self._row.items():
                if skip(key):
                    scores[row] = -1.0
        order = np.argsort(-scores, kind="stable")
        out: list[tuple[Hashable, float]] = []
        for row in order:
            s = float(scores[row])
            if s < min_score or s < 0.0:
                break
            out.append((self._keys[row], s))
            if len(out) == k:
                break
        return out

    def score(self, descriptors_a: np.ndarray, descriptors_b: np.ndarray) -> float:
        """Similarity of two descriptor sets under the index's current weights (for diagnostics)."""
        if self.vocabulary is None:
            self.train()
        _, idf = self._matrix() if self._row else (None, np.ones(len(self.vocabulary)))
        a = self._histogram(_check_descriptors(descriptors_a, "descriptors_a")) * idf
        b = self._histogram(_check_descriptors(descriptors_b, "descriptors_b")) * idf
        na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        return 0.0 if na == 0.0 or nb == 0.0 else float(a @ b / (na * nb))

    # -- internals -------------------------------------------------------------------------
    def _histogram(self, d: np.ndarray) -> np.ndarray:
        assert self.vocabulary is not None
        # The cloud asks about one fragment's descriptors up to three times in a row (query for
        # loops, add, query for joins): quantising them once saves most of the index's time.
        last = self._last_histogram
        if last is not None and last[0] is d and last[1] is self.vocabulary:
            return last[2]
        W = len(self.vocabulary)
        words = self.vocabulary.quantise(d)
        h = np.bincount(words, minlength=W).astype(np.float32)
        h /= max(1.0, float(h.sum()))
        h.flags.writeable = False  # shared by the calls that hit the cache
        self._last_histogram = (d, self.vocabulary, h)
        return h

    def _insert(self, key: Hashable, tf: np.ndarray) -> None:
        W = len(tf)
        n = len(self._keys)
        if self._tf.shape[1] != W:
            self._tf = np.zeros((max(16, n), W), np.float32)
            self._alive = np.zeros(max(16, n), bool)
            self._df = np.zeros(W, np.int64)
        if n >= self._tf.shape[0]:
            grow = self._tf.shape[0]
            self._tf = np.vstack([self._tf, np.zeros((grow, W), np.float32)])
            self._alive = np.concatenate([self._alive, np.zeros(grow, bool)])
        self._tf[n] = tf
        self._alive[n] = True
        self._df += (tf > 0).astype(np.int64)
        self._keys.append(key)
        self._row[key] = n
        self._weighted = None

    def _matrix(self) -> tuple[np.ndarray, np.ndarray]:
        if self._weighted is None:
            n_docs = max(1, len(self._row))
            idf = np.log((n_docs + 1.0) / (self._df + 1.0)).astype(np.float32) + np.float32(1e-3)
            D = self._tf[: len(self._keys)] * idf
            norms = np.linalg.norm(D, axis=1, keepdims=True)
            self._weighted = D / np.maximum(norms, 1e-12)
            self._idf = idf
        assert self._idf is not None
        return self._weighted, self._idf
