"""Place recognition across traversals with sequences (SeqSLAM, Milford & Wyeth 2012).

A robot asks with the last few seconds, not one frame. :class:`SequenceMatcher` answers each
frame of a query traversal, online, from the scores of its latest ``length`` frames against a
reference traversal held in any :class:`~vocabtree.Index` (docs/sequences.md):

1. **Scores.** The frame's bag-of-words scores against every reference frame, the best
   ``embed_top`` fused with their Hamming embedding similarity: what the frame's own query
   scored on its way (:class:`~vocabtree.search.Trace`, no second scoring), z-scored over
   the reference (a frame that resembles every place gains nothing); with ``QueryConfig.whole``
   its whole-image similarities, z-scored, instead ("only") or added ("fuse").
2. **Paths.** Straight paths over the ``length`` latest frames (newest first) ending at every
   reference frame, at every relative speed of ``speeds`` (negative: the route backwards; 0: a
   stop); a path's value is the mean z-score along it (:func:`vocabtree.kernels.sequence_paths`).
3. **Evidence** of a reference frame: ``T log mean exp(P / T)`` over the speeds of its paths, so a
   place that many plausible speeds reach beats one that a single lucky speed reaches. The match
   is the evidence-weighted centre of the frames within ``spread`` of the best (the end of a path
   is where its speed matters most; the centre of the peak is steadier than its top), the score
   the best evidence over the best more than ``window`` frames away.
   With ``hold``, a frame whose best place is barely better than where the previous answer
   leads keeps that prediction (a stop in front of a scene that does not change).
4. **Verification** of the frame against its match, as a query verifies (reported, not re-ranked).

The answer for frame t uses frames up to t only; the first frames answer from the frames so far.
A frame without features (unreadable, blank) adds a row of zeros: no evidence, the paths go on.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..config import QueryConfig, SequenceConfig
from ..database import Hit, Index
from ..errors import Error, ParameterError
from ..features import Features, extract_gray
from ..features.whole import described
from ..search import Trace
from ..search.pipeline import query_features
from ..verify import Verification
from ..vocab.embedding import Fusion


@dataclass(repr=False)
class SequenceAnswer:
    """One query frame: its 0-based position, its ``match`` (a reference image id and path; None
    when the frame could not be read), the sequence ``score`` (evidence over the best elsewhere, in
    z units), the path's ``speed``, the query frames it used, the match's verification, the
    single-image results (``hits``, best first: what ``query`` answers for the frame alone), the
    milliseconds it took, of them those of the sequence step (``step_ms``) and, for a skipped
    frame, the reason."""

    frame: int
    match: int | None
    path: str | None
    score: float | None
    speed: float | None
    frames: int
    verification: Verification | None
    hits: list[Hit]
    ms: float
    reason: str = ""
    #: the sequence step's own milliseconds: the frame's row of scores, the paths and the decision
    #: (not the single-image query, not verification)
    step_ms: float = 0.0

    @property
    def single(self) -> Hit | None:
        """The single-image answer."""
        return self.hits[0] if self.hits else None

    def __repr__(self) -> str:
        return f"SequenceAnswer({self.frame} -> {self.match}, score {self.score}, speed {self.speed})"

    def to_json(self, name: str | None = None) -> dict:
        """The JSON form ``vocabtree query --sequence`` prints, one object a frame."""
        v = self.verification
        out: dict = {"frame": self.frame}
        if name is not None:
            out["query"] = name
        out |= {"match": self.path, "id": self.match,
                "score": None if self.score is None else round(self.score, 4),
                "speed": self.speed, "frames": self.frames}
        if v is not None:
            out |= {"verified": v.verified, "inliers": v.inliers}
        s = self.single
        out["single"] = None if s is None else {
            "match": s.path, "id": s.id, "score": round(s.score, 4),
            **({} if s.verification is None else {"verified": s.verification.verified})}
        if self.reason:
            out["reason"] = self.reason
        out["ms"] = round(self.ms, 2)
        out["step_ms"] = round(self.step_ms, 3)
        return out


class SequenceMatcher:
    """Answers the frames of a query traversal, one at a time, against a reference traversal.

    ``reference``: the reference frames' image ids in traversal order (default: every image of
    ``index`` by ascending id, the order ``add`` gave a sorted folder). ``query``: how each frame
    is queried for its single-image answer and verified (its ``top`` results come with it).
    """

    def __init__(self, index: Index, config: SequenceConfig | None = None,
                 query: QueryConfig | None = None, reference: Sequence[int] | None = None) -> None:
        self.index = index
        self.config = config or SequenceConfig()
        self.query = query or QueryConfig()
        ids = [r["id"] for r in index.rows()] if reference is None else [int(i) for i in reference]
        if not ids:
            raise ParameterError("the reference traversal holds no images")
        self.ids = np.asarray(ids, np.int64)
        self.paths = index.paths(ids)
        if len(self.paths) != len(ids):
            missing = sorted(set(ids) - set(self.paths))[:5]
            raise ParameterError(f"reference ids not in the database: {missing}")
        self._slot = {int(i): k for k, i in enumerate(ids)}
        self._speeds = np.asarray(self.config.speeds, np.float64)
        self._history: deque[np.ndarray] = deque(maxlen=self.config.length)
        self._frame = 0
        self._last: tuple[int, float | None] | None = None  # the previous answer's match and speed

    def process(self, image: str | os.PathLike | bytes | np.ndarray | Features) -> SequenceAnswer:
        """The answer for the next query frame (a path, encoded bytes, a gray frame or features)."""
        t0 = time.perf_counter()
        try:
            feats = self._features(image)
        except Error as e:
            return self.gap(str(e), t0)
        frame = self._frame
        self._frame += 1
        trace = Trace(every_score=True)
        hits = self.index.query(feats, self.query, trace=trace)
        assert trace.words is not None and trace.shortlist is not None
        step = time.perf_counter()
        row = None if trace.scores is None else self._zscores(trace.scores, trace.shortlist, trace.fusion)
        if trace.whole is not None:
            whole = self._whole_zscores(*trace.whole)
            row = whole if row is None else row + whole
        assert row is not None
        self._history.appendleft(row)
        return self._decide(frame, feats, trace.words, hits, t0, step)

    def gap(self, reason: str, t0: float | None = None) -> SequenceAnswer:
        """A frame that cannot be read (or has no features): no evidence for any place, no answer;
        the frame still counts, so the paths of the frames after it keep their speed."""
        self._history.appendleft(np.zeros(len(self.ids)))
        frame = self._frame
        self._frame += 1
        ms = 0.0 if t0 is None else (time.perf_counter() - t0) * 1e3
        return SequenceAnswer(frame, None, None, None, None, len(self._history), None, [], ms,
                              f"skipped: {reason}")

    def _features(self, image: str | os.PathLike | bytes | np.ndarray | Features) -> Features:
        if isinstance(image, np.ndarray):
            whole = self.index.whole if self.query.whole != "off" else None
            return described(extract_gray(image, self.index.vocabulary.feature, f"frame {self._frame}"),
                             image, whole)
        return query_features(self.index.vocabulary, image, self.query, self.index.whole)

    def _zscores(self, scores: np.ndarray, shortlist: dict[int, float], fusion: Fusion | None) -> np.ndarray:
        """The frame's scores against the reference as its query ranked them (its shortlist's after
        the embedding, the others' as the embedding stage scores them), z-scored over the reference."""
        row = scores[self.ids].astype(np.float64)
        row[~np.isfinite(row)] = 0.0  # no term shared, or removed since the matcher was made
        if fusion is not None:
            row = fusion(0.0, row)  # what the embedding stage gives the images it did not score
        for i, s in shortlist.items():
            if i in self._slot:  # a shortlisted image of the reference
                row[self._slot[i]] = s
        return zscored(row)

    def _predicted(self) -> int:
        """Where the previous answer's match moves on to at its speed."""
        assert self._last is not None
        match, speed = self._last
        return int(np.clip(np.floor(match + (speed or 0.0) + 0.5), 0, len(self.ids) - 1))

    def _held(self, evidence: np.ndarray, best: int) -> int:
        """``best``, or the predicted place when its evidence is within ``hold`` of the best's."""
        if not self.config.hold or self._last is None:
            return best
        p = self._predicted()
        return p if evidence[best] - evidence[p] < self.config.hold else best

    def _whole_zscores(self, ids: np.ndarray, sims: np.ndarray) -> np.ndarray:
        """The frame's whole-image similarities to the reference frames, z-scored over them."""
        row = np.zeros(len(self.ids))
        slots = np.array([self._slot.get(int(i), -1) for i in ids], np.int64)
        keep = slots >= 0
        row[slots[keep]] = sims[keep]
        return zscored(row)

    def _decide(self, frame: int, feats: Features, words: np.ndarray, hits: list[Hit],
                t0: float, step: float) -> SequenceAnswer:
        cfg = self.config
        paths = kernels.sequence_paths(np.stack(self._history), self._speeds)
        top = paths.max(axis=0)
        evidence = top + cfg.temperature * np.log(np.exp((paths - top) / cfg.temperature).mean(axis=0))
        best = int(np.argmax(evidence))
        best = self._held(evidence, best)
        match = centre(evidence, best, cfg.spread)
        away = np.ones(len(evidence), bool)
        away[max(best - cfg.window, 0): best + cfg.window + 1] = False
        score = float(evidence[best] - (evidence[away].max() if away.any() else 0.0))
        # one frame has no speed
        speed = float(self._speeds[int(np.argmax(paths[:, best]))]) if len(self._history) > 1 else None
        if cfg.hold and self._last is not None and best == self._predicted():
            speed = self._last[1]  # held: the route goes on at the speed it was followed at
        self._last = (match, speed)
        ref = int(self.ids[match])
        step_ms = (time.perf_counter() - step) * 1e3
        verification = self._verified(feats, words, ref, hits) if self.query.verify else None
        ms = (time.perf_counter() - t0) * 1e3
        return SequenceAnswer(frame, ref, self.paths[ref], score, speed, len(self._history),
                              verification, hits, ms, step_ms=step_ms)

    def _verified(self, feats: Features, words: np.ndarray, ref: int, hits: list[Hit]
                  ) -> Verification | None:
        """The match's verification: the single-image query's when it tried the match."""
        for h in hits:
            if h.id == ref and h.verification is not None:
                return h.verification
        return self.index.verify(feats, words, [ref], self.query.verify_config).get(ref)


def zscored(row: np.ndarray) -> np.ndarray:
    """``row`` less its mean over its spread (zeros when it has none)."""
    spread = row.std()
    return (row - row.mean()) / spread if spread > 0 else np.zeros_like(row)


def centre(evidence: np.ndarray, best: int, spread: int) -> int:
    """The reference frame at the evidence-weighted centre of those within ``spread`` of ``best``,
    each weighted by how far it rises above the median evidence (or the lowest of them)."""
    lo, hi = max(best - spread, 0), min(best + spread + 1, len(evidence))
    seg = evidence[lo:hi]
    weight = np.maximum(seg - max(float(np.median(evidence)), float(seg.min())), 0.0)
    if weight.sum() <= 0:
        return best
    return int(np.floor((np.arange(lo, hi) * weight).sum() / weight.sum() + 0.5))
