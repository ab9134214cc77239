"""Loop-closure detection on an image sequence: "has the robot been here before?"

:class:`LoopDetector` processes frames in order, online, as a client of an in-memory
:class:`~vocabtree.Database`: each frame queries the frames seen so far with the candidate filter
``max_id`` (the ``exclude_recent`` latest frames never match), then is added. A loop
``frame -> match`` is accepted in five stages:

1. **Similarity.** The frame's bag-of-words scores against every old frame are z-scored (mean and
   spread over the old frames), so that a frame that resembles everything, as corridor frames
   do, gains nothing.
2. **Candidates.** Sequence evidence (SeqSLAM): the score of a candidate ``j`` is the mean z-score
   along the path of the last ``sequence`` frames that ends at ``j`` (:mod:`.sequence`); it must
   reach ``min_score``. A single-frame decision (``sequence=1``) is DBoW2's normalised score
   instead: the score over the score against the previous frame, at least ``min_ratio``.
   Qualifying candidates are grouped into islands (DBoW2); the best island's best frame is the match.
3. **Temporal consistency** (DBoW2). The matches of the last ``consistency`` frames must advance
   together: each within ``island_gap`` frames of its predecessor's match plus one.
4. **Continuity.** For ``continuity`` frames after an accepted loop, a new loop must continue
   it: its match within ``island_gap`` plus half the frames since of where the last loop's match,
   advancing at one of the ``velocities``, would be. A robot that has just found where it is does
   not jump to another place of the map a few frames on: on the corridor every wrong SIFT loop
   at ``min_score`` 1.2-1.5 was such a jump, into the revisit's own earlier frames.
5. **Geometric verification** of ``frame`` against ``match``, which must yield a verified model.

With ``method="fabmap"`` (:mod:`.fabmap`) FAB-MAP's posterior replaces stages 1-3: the best
earlier place must reach ``fabmap.min_p`` (``fabmap.min_p_continued`` when it carries on the
last accepted loop: a revisit once found is followed through frames of weaker belief), and
stages 4 and 5 still gate it. Each frame's result then carries ``p_new`` (the probability of a
new place) and ``p_match`` (the best place's).
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import LOOP_VERIFY, LOOP_VERIFY_BINARY, IndexConfig, LoopConfig
from ..database import Database
from ..errors import ParameterError
from ..features import Features
from ..verify import Verification
from ..vocab import Vocabulary
from ..vocab.embedding import blend
from .fabmap import FabMap, FabMapWords
from .sequence import best_island, sequence_scores


@dataclass(frozen=True, repr=False)
class Loop:
    """An accepted loop: ``frame`` closes on the earlier frame ``match`` (both 0-based positions
    in the input sequence)."""

    frame: int
    match: int
    score: float
    verification: Verification

    def __repr__(self) -> str:
        return (f"Loop({self.frame} -> {self.match}, score {self.score:.3f}, "
                f"{self.verification.inliers} inliers)")


@dataclass(repr=False)
class FrameResult:
    """One frame: its position in the input, its loop (or None), why a candidate was turned down
    (or why the frame was skipped), the candidate's decision score, the time it took, (when kept)
    its scores against the frames processed before it (``-inf`` for frames too recent to match),
    for videos its time in seconds, and with FAB-MAP the posterior of a new place and of the best
    earlier place."""

    frame: int
    loop: Loop | None
    reason: str
    score: float | None
    ms: float
    scores: np.ndarray | None = None
    skipped: bool = False
    time_s: float | None = None
    p_new: float | None = None
    p_match: float | None = None

    def __repr__(self) -> str:
        return f"FrameResult({self.frame}, {self.reason!r}, loop={self.loop!r})"


def word_weights(vocabulary: Vocabulary, idf: np.ndarray | str | None) -> np.ndarray | None:
    """The fixed idf a detector scores with (None: it follows the frames), from its ``idf``
    argument (:class:`LoopDetector`)."""
    if isinstance(idf, str):
        if idf != "frames":
            raise ParameterError(f"idf {idf!r}: give 'frames', one weight per tree node, or None "
                                 "(the vocabulary's)")
        return None
    return vocabulary.idf if idf is None else idf


class LoopDetector:
    """Online loop-closure detection over a trained :class:`Vocabulary`."""

    def __init__(self, vocabulary: Vocabulary, config: LoopConfig | None = None, *,
                 index: IndexConfig | None = None, keep_scores: bool = False,
                 idf: np.ndarray | str | None = None, training: list[Features] | None = None) -> None:
        """``index``: weighting, score, score levels and beam of the frames' database (tf-idf
        weighting is what the similarity stage assumes). ``idf``: the word weights, fixed as
        DBoW2 fixes them from its training images, so that each frame costs the same however
        many came before: the vocabulary's own (:attr:`Vocabulary.idf`) by default, or one per
        tree node (such as :func:`~vocabtree.loops.sample_idf` of some frames); ``"frames"`` (or a
        vocabulary without weights) lets idf follow the frames seen, every frame re-reading all
        postings. ``training``: the frames FAB-MAP learns from (``method="fabmap"``)."""
        idf = word_weights(vocabulary, idf)
        self.vocabulary = vocabulary
        self.config = config or LoopConfig()
        self.verify_config = self.config.verify or (LOOP_VERIFY_BINARY if vocabulary.binary else LOOP_VERIFY)
        self.keep_scores = keep_scores
        self.db = Database.memory(vocabulary, index, idf=idf)
        self.fabmap: FabMap | None = None
        if self.config.method == "fabmap":
            if not training:
                raise ParameterError("FAB-MAP needs training frames (LoopDetector(..., training=[...]))")
            words = FabMapWords(vocabulary, self.config.fabmap.max_words)
            beam = self.db.config.beam
            self.fabmap = FabMap(words, [words.observe(vocabulary.quantize(f.descriptors, beam))
                                         for f in training], self.config.fabmap)
        # With a fixed idf a frame's scores do not depend on the frames after it, and a frame is
        # no candidate before ``exclude_recent`` more have come: frames wait in ``_pending`` and
        # join the database that many at a time (one segment, not one a frame to merge)
        self._batch = self.config.exclude_recent if idf is not None and self.config.sequence > 1 else 1
        self._pending: list[tuple[Features, str, np.ndarray]] = []
        self.positions: list[int] = []  # input position of each processed frame (database id)
        self._z: deque[np.ndarray] = deque(maxlen=self.config.sequence)  # newest first
        self._matches: deque[int | None] = deque(maxlen=self.config.consistency)
        self._last: tuple[int, int] | None = None  # (frame id, match id) of the last accepted loop

    def __len__(self) -> int:
        return len(self.db) + len(self._pending)

    def _add(self, features: Features, frame: int, words: np.ndarray) -> None:
        """Add a processed frame (:attr:`_pending` explains when it reaches the database)."""
        self._pending.append((features, str(frame), words))
        self.positions.append(frame)
        if len(self._pending) >= self._batch:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            feats, names, words = zip(*self._pending, strict=True)
            self.db.add_features(list(feats), list(names), words=list(words))
            self._pending = []

    def _needed(self, i: int) -> None:
        """Frames up to ``i - exclude_recent - 1`` (the previous one with ``sequence=1``) are in the
        database before frame ``i`` is scored."""
        last = i - 1 if self.config.sequence == 1 else i - self.config.exclude_recent - 1
        if self._pending and len(self.db) <= last:
            self._flush()

    def __repr__(self) -> str:
        c = self.config
        loops = "" if self._last is None else f", last loop {self._last[0]} -> {self._last[1]}"
        return (f"LoopDetector({len(self)} frames, {self.vocabulary.feature.kind}, {c.method}, "
                f"sequence {c.sequence}, exclude_recent {c.exclude_recent}{loops})")

    def process(self, features: Features, frame: int | None = None) -> FrameResult:
        """Query with one frame, decide, then add it; returns the frame's result. ``frame`` is its
        position in the input (default: the number of frames processed before it)."""
        t0 = time.perf_counter()
        i = len(self)
        frame = i if frame is None else int(frame)
        self._needed(i)
        words = self.vocabulary.quantize(features.descriptors, self.db.config.beam)
        if self.fabmap is not None:
            return self._fabmap_step(self.fabmap, features, words, frame, t0)
        loop, reason, value, kept = None, "first frame", None, None
        if i >= 1:
            scores = self._similarity(features, words, i)
            kept = scores.copy() if self.keep_scores else None
            match, value, reason = self._candidate(scores, i)
            if match is not None and value is not None:
                loop, reason = self._checked(features, words, (i, frame), match, value)
            self._matches.append(match)
        self._add(features, frame, words)
        return FrameResult(frame, loop, reason, value, (time.perf_counter() - t0) * 1e3, kept)

    def _checked(self, features: Features, words: np.ndarray, at: tuple[int, int], match: int,
                 score: float) -> tuple[Loop | None, str]:
        """The last stages for a candidate of the frame ``at`` = (its id, its input position):
        temporal consistency, continuity, then geometric verification."""
        i, frame = at
        if not self._consistent(match):
            return None, "not temporally consistent"
        if not self._continues(i, match):
            last = self._last[0] if self._last is not None else i
            return None, f"does not continue the loop of frame {self.positions[last]}"
        v = self.db.verify(features, words, [match], self.verify_config)[match]
        if not v.verified:
            return None, f"geometry rejected ({v.inliers} inliers)"
        self._last = (i, match)
        return Loop(frame, self.positions[match], score, v), "accepted"

    def _fabmap_step(self, fm: FabMap, features: Features, words: np.ndarray, frame: int,
                     t0: float) -> FrameResult:
        """FAB-MAP's decision for one frame, then the frame is added as a place."""
        i = len(self)
        observed = fm.words.observe(words)
        n_old = max(i - self.config.exclude_recent, 0)
        places, p_new = fm.posterior(observed, n_old)
        loop, reason, p_match, kept = None, "no place old enough", None, None
        match = None
        if n_old:
            best = int(np.argmax(places))
            p_match = float(places[best])
            lo, hi = max(best - 3, 0), min(best + 4, n_old)  # the belief's centre near its peak
            w = places[lo:hi]
            match = int(round(float((np.arange(lo, hi) * w).sum() / w.sum()))) if w.sum() > 0 else best
            fab = self.config.fabmap
            need = min(fab.min_p_continued, fab.min_p) if self._continuing(i, match) else fab.min_p
            if p_match < need:
                reason = f"p_match {p_match:.3f} below min_p (p_new {p_new:.3f})"
            else:
                loop, reason = self._checked(features, words, (i, frame), match, p_match)
        self._matches.append(match)
        if self.keep_scores and i:
            kept = np.full(i, -np.inf)
            kept[:n_old] = places
        fm.add(observed)
        self._add(features, frame, words)
        return FrameResult(frame, loop, reason, p_match, (time.perf_counter() - t0) * 1e3, kept,
                           p_new=p_new, p_match=p_match)

    def _similarity(self, features: Features, words: np.ndarray, i: int) -> np.ndarray:
        """Stage 1: scores against the candidate frames (the previous frame too with
        ``sequence=1``, whose ratio needs it), blended with their embedding similarity; the old
        frames' z-scores join the history."""
        n_old = i - self.config.exclude_recent
        last = i - 1 if self.config.sequence == 1 else n_old - 1
        raw = self.db.scores(words, max_id=last)
        if len(raw) < i:  # frames waiting to join the database: too recent to match
            raw = np.concatenate([raw, np.full(i - len(raw), -np.inf, raw.dtype)])
        scores = self._embedded(features, words, raw, last)
        old = scores[: max(n_old, 0)].astype(np.float64)
        spread = old.std() if len(old) >= 2 else 0.0
        self._z.appendleft((old - old.mean()) / spread if spread > 0 else np.zeros(len(old)))
        return scores

    def _embedded(self, features: Features, words: np.ndarray, scores: np.ndarray, last: int) -> np.ndarray:
        """``scores`` of frames ``0..last`` blended with their Hamming embedding similarity
        (float descriptors, ``embed_weight`` set), as a query's shortlist is."""
        emb, w = self.vocabulary.embedding, self.config.embed_weight
        if emb is None or w is None or last < 0:
            return scores
        ids = list(range(last + 1))
        h = self.db.embedding_scores(emb.signatures(features.descriptors, words), ids)
        mixed = blend(h, dict(zip(ids, scores[: last + 1].astype(np.float64), strict=True)), w)
        out = scores.astype(np.float64)
        out[: last + 1] = [mixed[j] for j in ids]
        return out

    def _candidate(self, scores: np.ndarray, i: int) -> tuple[int | None, float | None, str]:
        """Stage 2: the match, its decision value, and the reason when there is none."""
        cfg = self.config
        n_old = i - cfg.exclude_recent
        if n_old < max(2, cfg.sequence):
            return None, None, "no frame old enough"
        if cfg.sequence > 1:
            values = sequence_scores(self._z, n_old, cfg.sequence, cfg.velocities)
            need, what = cfg.min_score, "sequence score below min_score"
        else:  # DBoW2's normalised score: against the previous frame's
            prev = float(scores[i - 1])
            old = scores[:n_old].astype(np.float64)
            values = old / prev if prev > 0 else np.zeros(n_old)
            need, what = cfg.min_ratio, "score ratio below min_ratio"
        match, value = best_island(values, need, cfg.island_gap)
        return match, value, "" if match is not None else what

    def _continuing(self, i: int, match: int) -> bool:
        """Whether ``match`` carries on the last accepted loop, within ``continuity`` frames of it:
        FAB-MAP then needs only ``min_p_continued`` (hysteresis: a revisit once accepted is
        followed through frames of weaker belief, while a new loop needs ``min_p``)."""
        return self._last is not None and i - self._last[0] <= self.config.continuity \
            and self._continues(i, match)

    def _continues(self, i: int, match: int) -> bool:
        """Stage 4: within ``continuity`` frames of the last loop, ``match`` continues it."""
        if self._last is None or i - self._last[0] > self.config.continuity:
            return True
        d = i - self._last[0]
        expected = [self._last[1] + v * d for v in self.config.velocities]
        return min(abs(match - e) for e in expected) <= self.config.island_gap + d / 2

    def _consistent(self, match: int) -> bool:
        """Stage 3: the last ``consistency`` matches advance together."""
        chain = [m for m in [*self._matches, match] if m is not None]
        if len(chain) < self.config.consistency or len(chain) < len(self._matches) + 1:
            return False
        gap = self.config.island_gap
        return all(abs(b - (a + 1)) <= gap for a, b in itertools.pairwise(chain))
