"""The inverted file: postings segments, per-image state, document frequencies; votes queries.

Per-image state (number of features, alive flag, weight norms) and the document frequency of
every term are kept in flat arrays, so idf and the normalisation follow every add and remove
(local idf), unless the idf is fixed at construction (as DBoW2 and the loop detector use it).
"""

from __future__ import annotations

import numpy as np

from .. import kernels
from ..config import IndexConfig
from ..errors import ParameterError
from . import weights
from .merge import Allocate, in_memory, merge_streamed
from .postings import CHUNK, Segment
from .scores import SCORES

#: Votes of one block (or dense rows times images) below which a query votes on its own thread:
#: a loop detector's frame reads a few thousand, and starting the threads cost more than that.
SERIAL_VOTES = 50_000
#: Past this many segments the newest are merged (:meth:`InvertedFile.maybe_compact`).
MAX_SEGMENTS = 8


class InvertedFile:
    """Postings, per-image state and document frequencies; votes queries into scores.

    Image ids are dense slots 0..n_slots-1; a removed image's slot stays dead.
    """

    def __init__(
        self,
        n_words: int,
        weighting: str = "tf-idf",
        segments: list[Segment] | None = None,
        n_features: np.ndarray | None = None,
        alive: np.ndarray | None = None,
        df: np.ndarray | None = None,
        norms: tuple[np.ndarray, np.ndarray] | None = None,
        idf: np.ndarray | None = None,
    ) -> None:
        IndexConfig(weighting=weighting)  # validates the name
        #: idf given once (as DBoW2 takes it from its training images) instead of recomputed from
        #: the indexed images: then adding an image changes no other image's norms.
        self.fixed_idf = None if idf is None else np.asarray(idf, np.float64)
        self.n_words = int(n_words)
        if self.fixed_idf is not None and self.fixed_idf.shape != (self.n_words,):
            raise ParameterError(f"idf has shape {self.fixed_idf.shape}, not ({self.n_words},)")
        self.weighting = weighting
        self.segments = list(segments or [])
        self.n_features = np.zeros(0, np.uint32) if n_features is None else n_features
        self.alive = np.zeros(0, bool) if alive is None else alive.astype(bool)
        self.df = np.zeros(self.n_words, np.int32) if df is None else df
        self._stop: dict[int, np.ndarray] = {}
        self.norm1 = np.zeros(0, np.float32)  # set by refresh (or from the stored state)
        self.norm2 = np.zeros(0, np.float32)
        if norms is None:
            self.refresh()
        else:  # stored with the state: opening does not read the postings
            self._set_weights(*norms)

    # ------------------------------------------------------------------ state

    @property
    def n_slots(self) -> int:
        return int(len(self.alive))

    @property
    def n_images(self) -> int:
        return int(self.alive.sum())

    @property
    def n_postings(self) -> int:
        return sum(s.n_postings for s in self.segments)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The per-image and per-word arrays (what a commit writes besides new segments)."""
        return {
            "n_features": self.n_features, "alive": self.alive.astype(np.uint8), "df": self.df,
            "norm1": self.norm1, "norm2": self.norm2,
        }

    def _current_idf(self) -> np.ndarray:
        return self.fixed_idf if self.fixed_idf is not None else weights.idf(self.df, self.n_images)

    def refresh(self) -> None:
        """Recompute idf and every image's weight norms (after adds and removes). With a fixed
        idf the norms never change: :meth:`add` computed the new images', nothing is read."""
        if self.fixed_idf is not None and len(self.norm1) == self.n_slots:
            self._set_weights(self.norm1, self.norm2)
            return
        g = weights.word_factor(self.weighting, self._current_idf())
        norm1 = np.zeros(self.n_slots, np.float64)
        norm2 = np.zeros(self.n_slots, np.float64)
        use_count = weights.uses_count(self.weighting)
        for s in self.segments:
            for b in s.blocks():
                kernels.accumulate_norms(b.offsets, b.ids, b.counts, b.base, self.n_words, CHUNK, g,
                                         use_count, norm1, norm2)
            if s.dense is not None:
                kernels.accumulate_norms_dense(s.dense_words, s.dense, s.base, g, use_count, norm1,
                                               norm2)
        self._set_weights(norm1.astype(np.float32), norm2.astype(np.float32))

    def _set_weights(self, norm1: np.ndarray, norm2: np.ndarray) -> None:
        self.idf = self._current_idf()
        self.g = weights.word_factor(self.weighting, self.idf)
        self.norm1, self.norm2 = norm1, norm2
        self._scale: dict[str, np.ndarray] = {}
        self._stop = {}

    def scale(self, score: str) -> np.ndarray:
        if score not in self._scale:
            self._scale[score] = SCORES[score].image_scale(
                self.norm1, self.norm2, self.n_features, weights.uses_count(self.weighting))
        return self._scale[score]

    # ------------------------------------------------------------------ changes

    def add(self, bows: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Index images given as bags ``(distinct words, counts)``; returns their new ids.

        The new postings form one segment; call :meth:`refresh` (or :meth:`maybe_compact`) after.
        """
        first = self.n_slots
        seg = Segment.build(bows, first, self.n_words)
        self.segments.append(seg)
        nf = np.array([int(c.sum()) for _, c in bows], dtype=np.uint32)
        self.n_features = np.concatenate([self.n_features, nf])
        self.alive = np.concatenate([self.alive, np.ones(len(bows), bool)])
        df = self.df.astype(np.int64)
        for w, _ in bows:
            df[w] += 1
        self.df = df.astype(np.int32)
        if self.fixed_idf is not None:  # the new images' norms, the others' do not change
            use_count = weights.uses_count(self.weighting)
            vals = [self.g[w] * (c if use_count else 1) for w, c in bows]
            self.norm1 = np.concatenate([self.norm1, [v.sum() for v in vals]]).astype(np.float32)
            self.norm2 = np.concatenate([self.norm2, [(v * v).sum() for v in vals]]).astype(np.float32)
        return np.arange(first, first + len(bows), dtype=np.int64)

    def remove(self, ids: np.ndarray, bows: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Mark images dead; ``bows`` are their bags (to take them out of the document counts)."""
        ids = np.asarray(ids, dtype=np.int64)
        if np.any(ids < 0) or np.any(ids >= self.n_slots) or not self.alive[ids].all():
            raise ParameterError("remove: unknown or already removed image id")
        alive = self.alive.copy()
        alive[ids] = False
        self.alive = alive
        df = self.df.astype(np.int64)
        for w, _ in bows:
            df[w] -= 1
        self.df = df.astype(np.int32)

    def maybe_compact(self, force: bool = False, allocate: Allocate = in_memory) -> int | None:
        """Merge segments when there are more than :data:`MAX_SEGMENTS` (all of them with
        ``force``), in bounded memory, the arrays made by ``allocate`` (:mod:`.merge`); returns
        the merged segment's position, or None when nothing was merged.

        A tiered merge, as log-structured stores do: the newest segments are merged, back to
        the first one that is larger than all those after it together. Segment sizes then fall
        geometrically from the oldest, a posting is merged about log2(n) times in all, and an
        index grown one image at a time (a loop detector's) does not merge everything it holds
        every few images."""
        n = len(self.segments)
        if n <= MAX_SEGMENTS and not force:
            return None
        k = 0 if force else _tier(self.segments)
        self.segments = [*self.segments[:k],
                         merge_streamed(self.segments[k:], self.alive, self.n_words, allocate)]
        return k

    # ------------------------------------------------------------------ queries

    def stop_mask(self, n_stop: int) -> np.ndarray:
        """Boolean mask of the ``n_stop`` words with the highest document frequency."""
        if n_stop not in self._stop:
            mask = np.zeros(self.n_words, bool)
            if n_stop > 0:
                top = np.argpartition(-self.df, min(n_stop, self.n_words) - 1)[:n_stop]
                mask[top] = True
            self._stop[n_stop] = mask
        return self._stop[n_stop]

    def scores(self, words: np.ndarray, counts: np.ndarray, score: str = "l1", stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """Similarity of a query bag to every slot (float32, ``-inf`` for dead slots and, given
        ``max_id``, for the slots after it). ``unmatched``, when given, is the value of the images
        that share no (non-stop) term with the query.

        Only the postings of the query's words of non-zero weight are read (a fixed idf, such as
        DBoW2's, can be 0: such a word's votes are all zero, and chi2/KL would make them NaN).
        ``stop_words`` ignores that many of the most frequent words (faster, no longer exact).
        """
        sc = SCORES[score]
        words = np.asarray(words, dtype=np.int32)
        g = self.g[words]
        counting = weights.uses_count(self.weighting)
        q = sc.query_weights(np.asarray(counts), g, counting)
        keep = g > 0
        if stop_words:
            keep &= ~self.stop_mask(stop_words)[words]
        # float64 sums: a score is the same to 1e-12 whatever the order of its votes (shards, segments)
        raw = np.zeros(self.n_slots, np.float64)
        vw, vq, vg, img_scale = words[keep], q[keep], g[keep], self.scale(score)
        for s in self.segments:
            voted(raw, s, self.n_words, vw, vq, vg, img_scale, counting, sc.kernel)
        out = sc.finish(raw, q).astype(np.float32)
        # copyto with a mask writes in one pass (indexing by a mask gathered the indices first:
        # 2.3 ms at 10⁶ images, most of them unmatched)
        if unmatched is not None:
            np.copyto(out, np.float32(unmatched), where=raw == 0)  # every shared term adds a non-zero vote
        np.copyto(out, np.float32(-np.inf), where=~self.alive)
        if max_id is not None:
            out[max(int(max_id) + 1, 0):] = -np.inf
        return out


def voted(raw: np.ndarray, s: Segment, n_words: int, vw: np.ndarray, vq: np.ndarray, vg: np.ndarray,
          img_scale: np.ndarray, counting: bool, kind: int) -> None:
    """Add one segment's votes of a query's terms ``vw`` (weights ``vq``, word factors ``vg``) to
    ``raw``: its sparse blocks' postings, then its dense rows. One part a thread, each a stretch
    of every chunk's image ids: every image's votes are summed in term order, so the scores are
    the same bit for bit on every machine and layout, whatever the number of cores; small work
    on one thread."""
    parts = kernels.threads()
    for b in s.blocks():
        starts, ends, firsts, i = b.ranges(vw, n_words)
        if parts == 1 or int((ends - starts).sum()) < SERIAL_VOTES:
            kernels.vote_serial(raw, starts, ends, firsts, vq[i], vg[i], b.ids, b.counts, img_scale,
                                counting, kind)
        else:
            kernels.vote(raw, starts, ends, firsts, vq[i], vg[i], b.ids, b.counts, img_scale,
                         counting, kind, parts, CHUNK, max(len(vw), 1))
    rows, i = s.dense_rows(vw)
    if not len(rows):
        return
    if parts == 1 or len(rows) * (s.dense.shape[1] if s.dense is not None else 0) < SERIAL_VOTES:
        kernels.vote_dense_serial(raw, rows, vq[i], vg[i], s.dense, s.base, img_scale, counting, kind)
    else:
        kernels.vote_dense(raw, rows, vq[i], vg[i], s.dense, s.base, img_scale, counting, kind, parts)


def _tier(segments: list[Segment]) -> int:
    """Where a tiered merge starts: at least the two newest segments, and each older one no
    larger than all those after it together."""
    sizes = [s.n_postings for s in segments]
    k, tail = len(sizes) - 2, sizes[-1] + sizes[-2]
    while k > 0 and sizes[k - 1] <= tail:
        k -= 1
        tail += sizes[k]
    return k


#: Up to this many results, top_k scans once keeping the best in order (``kernels.top_k_small``);
#: beyond, it partitions (NumPy).
TOP_K_SCAN = 256


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` highest finite scores, best first (ties: lower index first)."""
    if 0 < k <= TOP_K_SCAN:
        return kernels.top_k_small(scores, int(k))
    finite = np.isfinite(scores)
    k = min(k, int(finite.sum()))
    if k <= 0:
        return np.empty(0, dtype=np.int64)
    part = np.argpartition(-scores, k - 1)[:k] if k < len(scores) else np.arange(len(scores))
    # include every index tied with the k-th score, then order by (-score, index)
    kth = scores[part].min()
    cand = np.nonzero(scores >= kth)[0]
    order = np.lexsort((cand, -scores[cand]))
    return cand[order][:k].astype(np.int64)
