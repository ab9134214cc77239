"""Loop-closure detection on an image sequence: "has the robot been here before?"

:class:`LoopDetector` processes frames in order, online. Each frame queries the frames seen so
far except the ``exclude_recent`` latest, then is added to an in-memory inverted file. A loop
``frame -> match`` is accepted in four steps:

1. **Similarity.** The frame's bag-of-words scores against every old frame are z-scored (mean and
   spread over the old frames), so that a frame that resembles everything, as corridor frames
   do, gains nothing.
2. **Sequence evidence** (SeqSLAM, Milford & Wyeth 2012). The score of a candidate ``j`` is the
   mean z-score along the path of the last ``sequence`` frames, which ends at ``j`` and steps back
   ``v`` old frames per new frame, for each speed ratio ``v`` in ``velocities``. The best
   candidate must reach ``min_score``. A single-frame decision (``sequence=1``) is the DBoW2
   normalised score instead: the best score over the score against the previous frame, at least
   ``min_ratio``.
   Candidates that qualify are grouped into *islands* of frames at most ``island_gap`` apart
   (DBoW2); the island with the largest summed score wins, and its best frame is the match.
3. **Temporal consistency** (DBoW2). The matches of the last ``consistency`` frames must advance
   together: each within ``island_gap`` frames of its predecessor's match plus one.
4. **Geometric verification** (:mod:`vocabtree.verify`) of ``frame`` against ``match``, which
   must yield a verified model.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import scoring
from .database import DEFAULT_BEAM, DEFAULT_SCORE_LEVELS
from .errors import Error, ImageError, ParameterError, describe
from .features import (
    FeatureConfig,
    Features,
    decode,
    extract_gray,
    list_images,
    read_bytes,
    to_gray8,
    work_scale,
)
from .invfile import InvertedFile
from .verify import Side, Verification, VerifyConfig, storable, verify_pair
from .vocabulary import Vocabulary

#: Verification of a loop candidate. The sequence evidence has already picked the place, so the
#: geometry only has to agree: at least 12 inliers of either model, with no share of the matches
#: required. On the 160x120 corridor frames true revisits give fundamental matrices of 11-25
#: inliers, short of what a retrieval query needs to be verified (docs/loops.md).
LOOP_VERIFY = VerifyConfig(min_inliers=12, min_inliers_fundamental=12, min_share_fundamental=0.0)


@dataclass(frozen=True)
class LoopConfig:
    """Decision settings; the defaults are measured on the corridor sequence (docs/loops.md).

    exclude_recent: the latest frames never match (a corridor still looks alike 40 frames on).
    sequence: frames of sequence evidence (1: single-frame decisions with ``min_ratio``).
    velocities: speed ratios of the revisit to the first visit that paths may follow.
    min_score: least mean z-score along the best path. min_ratio: with ``sequence=1``, least
    score against a candidate over the score against the previous frame (DBoW2). island_gap:
    most frames between members of an island, and between consecutive matches. consistency:
    frames in a row whose matches must advance together, each within ``island_gap`` frames of
    the last plus one. verify: the geometric check of the accepted pair.
    """

    exclude_recent: int = 40
    sequence: int = 20
    velocities: tuple[float, ...] = (1.0,)
    min_score: float = 1.6
    min_ratio: float = 0.5
    consistency: int = 3
    island_gap: int = 3
    verify: VerifyConfig = field(default_factory=lambda: LOOP_VERIFY)

    def __post_init__(self) -> None:
        if self.exclude_recent < 1:
            raise ParameterError(f"exclude_recent must be >= 1 (got {self.exclude_recent})")
        if self.sequence < 1 or self.consistency < 1 or self.island_gap < 0:
            raise ParameterError("need sequence >= 1, consistency >= 1 and island_gap >= 0")
        if not self.velocities or any(v <= 0 for v in self.velocities):
            raise ParameterError(f"velocities must be positive (got {self.velocities})")


@dataclass(frozen=True)
class Loop:
    """An accepted loop: ``frame`` (0-based, in processing order) closes on earlier ``match``."""

    frame: int
    match: int
    score: float
    verification: Verification


@dataclass
class FrameResult:
    """One processed frame: its loop (or None), why a candidate was turned down, the candidate's
    decision score, the time it took, and (when kept) its raw scores against earlier frames."""

    frame: int
    loop: Loop | None
    reason: str
    score: float | None
    ms: float
    scores: np.ndarray | None = None


def sample_idf(vocabulary: Vocabulary, sample: list[Features], *, beam: int = DEFAULT_BEAM,
               score_levels: int = DEFAULT_SCORE_LEVELS) -> np.ndarray:
    """idf = ln(N / N_t) of every index term over a sample of N frames (unseen terms: ln N)."""
    df = np.zeros(vocabulary.n_nodes, np.int64)
    for f in sample:
        df[np.unique(vocabulary.terms(vocabulary.quantize(f.descriptors, beam), score_levels))] += 1
    return scoring.idf(df, len(sample))


class LoopDetector:
    """Online loop-closure detection over a trained :class:`Vocabulary`."""

    def __init__(self, vocabulary: Vocabulary, config: LoopConfig | None = None, *,
                 score: str = "l1", score_levels: int = DEFAULT_SCORE_LEVELS,
                 beam: int = DEFAULT_BEAM, keep_scores: bool = False,
                 idf: np.ndarray | None = None) -> None:
        """``idf`` (one weight per tree node, see :func:`sample_idf`) fixes the word weights, as DBoW2
        does with its training images: each frame then costs the same however many came before.
        Without it idf follows the frames seen, and every frame re-reads all postings."""
        scoring.check("tf-idf", score)
        self.vocabulary = vocabulary
        self.config = config or LoopConfig()
        self.score = score
        self.score_levels = score_levels
        self.beam = beam
        self.keep_scores = keep_scores
        self.index = InvertedFile(vocabulary.n_nodes, "tf-idf", idf=idf)
        self._sides: list[Side] = []
        self._z: deque[np.ndarray] = deque(maxlen=self.config.sequence)  # newest first
        self._matches: deque[int | None] = deque(maxlen=self.config.consistency)

    def __len__(self) -> int:
        return len(self._sides)


    def _sequence_scores(self, n_old: int) -> np.ndarray:
        """Mean z-score along each speed's path ending at every old frame (-inf: path too short)."""
        cfg = self.config
        best = np.full(n_old, -np.inf)
        if len(self._z) < cfg.sequence:
            return best
        ends = np.arange(n_old)
        for v in cfg.velocities:
            total = np.zeros(n_old)
            ok = np.ones(n_old, bool)
            for t, z in enumerate(self._z):
                j = np.rint(ends - v * t).astype(np.int64)
                valid = (j >= 0) & (j < len(z))
                ok &= valid
                total[valid] += z[j[valid]]
            best = np.maximum(best, np.where(ok, total / cfg.sequence, -np.inf))
        return best

    def _island(self, values: np.ndarray, need: float) -> tuple[int | None, float | None]:
        """DBoW2's islands: the candidates reaching ``need`` are grouped into runs of frames at
        most ``island_gap`` apart; the run with the largest sum wins, and its best frame is the
        match. Returns (match, its value), or (None, best value) when no candidate qualifies."""
        ok = np.nonzero(values >= need)[0]
        if not len(ok):
            best = float(values.max()) if len(values) and np.isfinite(values.max()) else None
            return None, best
        breaks = np.nonzero(np.diff(ok) > self.config.island_gap + 1)[0] + 1
        runs = np.split(ok, breaks)
        run = max(runs, key=lambda r: (float(values[r].sum()), -int(r[0])))
        match = int(run[np.argmax(values[run])])
        return match, float(values[match])

    def _consistent(self, match: int) -> bool:
        chain = [*self._matches, match]
        if len(chain) < self.config.consistency or any(m is None for m in chain):
            return False
        gap = self.config.island_gap
        return all(abs(b - (a + 1)) <= gap for a, b in itertools.pairwise(chain))

    def process(self, features: Features) -> FrameResult:
        """Query with one frame, decide, then add it; returns the frame's result."""
        t0 = time.perf_counter()
        cfg, voc = self.config, self.vocabulary
        i = len(self._sides)
        words = voc.quantize(features.descriptors, self.beam)
        bag = scoring.bag_of_words(voc.terms(words, self.score_levels))
        side = Side(features.xy, storable(features.descriptors, voc.feature.kind),
                    voc.nodes_at(words, cfg.verify.match_levels),
                    work_scale(features.width, features.height, voc.feature))
        loop, reason, value, kept = None, "first frame", None, None
        if i >= 1:
            scores = self.index.scores(*bag, score=self.score)
            kept = scores.copy() if self.keep_scores else None
            n_old = i - cfg.exclude_recent
            old = scores[: max(n_old, 0)].astype(np.float64)
            spread = old.std() if len(old) >= 2 else 0.0
            self._z.appendleft((old - old.mean()) / spread if spread > 0 else np.zeros(len(old)))
            match = None
            if n_old < max(2, cfg.sequence):
                reason = "no frame old enough"
            else:
                if cfg.sequence > 1:
                    values, need, what = self._sequence_scores(n_old), cfg.min_score, "sequence score"
                else:  # DBoW2's normalised score: against the previous frame's
                    prev = float(scores[i - 1])
                    values = old / prev if prev > 0 else np.zeros(n_old)
                    need, what = cfg.min_ratio, "score ratio"
                match, value = self._island(values, need)
                if match is None:
                    reason = f"{what} below {'min_score' if cfg.sequence > 1 else 'min_ratio'}"
            if match is not None:
                if not self._consistent(match):
                    reason = "not temporally consistent"
                else:
                    v = verify_pair(side, self._sides[match], cfg.verify, voc.binary)
                    if v.verified:
                        loop, reason = Loop(i, match, value, v), "accepted"
                    else:
                        reason = f"geometry rejected ({v.inliers} inliers)"
            self._matches.append(match)
        self.index.add([bag])
        self.index.maybe_compact()
        self.index.refresh()
        self._sides.append(side)
        return FrameResult(i, loop, reason, value, (time.perf_counter() - t0) * 1e3, kept)


#: Frames whose descriptors train the vocabulary when none is given.
TRAIN_FRAMES = 100
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


def frames(source: str, every: int = 1) -> Iterator[tuple[str, np.ndarray | ImageError]]:
    """``(name, gray image)`` of a sequence, in order: a directory (files sorted by name), an
    ``@listfile`` (one path per line), or a video file (every ``every``-th frame, named
    ``video#index``). A frame that cannot be read comes as ``(name, ImageError)``."""
    if every < 1:
        raise ParameterError(f"every must be >= 1 (got {every})")
    path = Path(source[1:] if source.startswith("@") else source)
    if not source.startswith("@") and path.suffix.lower() in VIDEO_SUFFIXES:
        yield from _video(path, every)
        return
    if not (source.startswith("@") or path.is_dir()):
        raise ImageError(describe(path, "not a directory, @listfile or video file"))
    for name in list_images([source])[::every]:
        try:
            yield name, decode(read_bytes(name), name)
        except ImageError as e:
            yield name, e


def frames_for(window: str, source: str, every: int = 1) -> int:
    """A window given as frames (``"40"``) or seconds (``"4s"``, videos only: their frame rate
    turns it into frames of the sequence taken every ``every``)."""
    text = window.strip().lower()
    try:
        if not text.endswith("s"):
            return int(text)
        seconds = float(text[:-1])
    except ValueError:
        raise ParameterError(f"not a number of frames or seconds: {window!r}") from None
    path = Path(source)
    fps = 0.0
    if path.suffix.lower() in VIDEO_SUFFIXES and path.is_file():
        cap = cv2.VideoCapture(str(path))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        cap.release()
    if fps <= 0:
        raise ParameterError(f"{source}: a window in seconds needs a video with a frame rate; "
                             "give it in frames")
    return max(1, int(np.ceil(seconds * fps / every)))


def _video(path: Path, every: int) -> Iterator[tuple[str, np.ndarray]]:
    if not path.is_file():
        raise ImageError(describe(path, "file not found"))
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ImageError(describe(path, "cannot open the video"))
    k = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if k % every == 0:
                yield f"{path}#{k}", to_gray8(img)
            k += 1
    finally:
        cap.release()
    if k == 0:
        raise ImageError(describe(path, "no frame could be read"))


def detect(source: str, vocabulary: Vocabulary | None = None, config: LoopConfig | None = None, *,
           feature: str = "sift", every: int = 1, train_frames: int = TRAIN_FRAMES,
           keep_scores: bool = False, seed: int = 0) -> Iterator[tuple[str, FrameResult]]:
    """Run a :class:`LoopDetector` over a sequence, yielding ``(name, result)`` per frame.

    The first ``train_frames`` frames are read ahead: with no ``vocabulary``, one is trained on
    their descriptors (``feature``, default tree, ``seed``), and the idf weights come from them
    (DBoW2 takes its weights from its training images). Then every frame, those first ones
    included, is processed in order, online. Frames without features are skipped (logged as results with
    reason ``"skipped: ..."``, not given to the detector). ``FrameResult.ms`` includes the
    feature extraction (not the decoding).
    """
    if train_frames < 1:
        raise ParameterError(f"train_frames must be >= 1 (got {train_frames})")
    cfg_feature = vocabulary.feature if vocabulary is not None else FeatureConfig(kind=feature)
    stream = frames(source, every)
    warm: list[tuple[str, Features | ImageError, float]] = []

    last = {"threshold": None}  # a frame's detector starts where the previous one settled

    def extracted(item):
        name, gray = item
        if isinstance(gray, ImageError):
            return name, gray, 0.0
        t = time.perf_counter()
        try:
            f = extract_gray(gray, cfg_feature, name, start=last["threshold"])
        except ImageError as e:
            return name, e, 0.0
        last["threshold"] = f.threshold
        return name, f, (time.perf_counter() - t) * 1e3

    for item in stream:
        warm.append(extracted(item))
        if len(warm) >= train_frames:
            break
    sample = [f for _, f, _ in warm if isinstance(f, Features)]
    if not sample:
        raise ImageError(describe(source, "no frame with features among the first "
                                          f"{train_frames}"))
    if vocabulary is None:
        vocabulary = Vocabulary.train([f.descriptors for f in sample], feature=cfg_feature,
                                      seed=seed, show_progress=False)
    det = LoopDetector(vocabulary, config, keep_scores=keep_scores,
                       idf=sample_idf(vocabulary, sample))
    for name, f, ms in itertools.chain(warm, map(extracted, stream)):
        if isinstance(f, ImageError):
            yield name, FrameResult(-1, None, f"skipped: {f}", None, 0.0)
            continue
        r = det.process(f)
        r.ms += ms
        yield name, r


def plot_loops(results: list[FrameResult], out: str) -> None:
    """The frames' similarity matrix (each row: a frame's scores against earlier frames), with
    accepted loops marked, as a PNG (needs matplotlib and results kept with ``keep_scores``)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise Error("--plot needs matplotlib: pip install 'vocabtree[plot]'") from None
    n = len(results)
    sim = np.full((n, n), np.nan, np.float32)
    for r in results:
        if r.scores is not None:
            sim[r.frame, : len(r.scores)] = r.scores
    fig, ax = plt.subplots(figsize=(6.5, 6), dpi=110)
    ax.imshow(sim, cmap="viridis", interpolation="nearest", origin="upper")
    loops = [r.loop for r in results if r.loop is not None]
    if loops:
        ax.scatter([lo.match for lo in loops], [lo.frame for lo in loops], s=14, c="red",
                   marker="x", label=f"{len(loops)} accepted loops")
        ax.legend(loc="lower left")
    ax.set(xlabel="earlier frame", ylabel="frame", title="bag-of-words similarity")
    fig.tight_layout()
    try:
        fig.savefig(out)
    except OSError as e:
        raise Error(describe(out, f"cannot write ({e.strerror or e})")) from None
    finally:
        plt.close(fig)
