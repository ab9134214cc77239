"""A sequence through the detector: frames read, features extracted, a vocabulary trained on the
first frames when none is given, idf fixed from them, every frame processed in order."""

from __future__ import annotations

import itertools
import os
import time
from collections import deque
from collections.abc import Generator, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..config import LOOKAHEAD, FeatureConfig, IndexConfig, LoopConfig, TreeConfig
from ..errors import ImageError, describe
from ..features import Features, Frame, extract_gray, frames
from ..index import idf
from ..vocab import Vocabulary
from .detector import FrameResult, LoopDetector


def sample_idf(vocabulary: Vocabulary, sample: list[Features],
               index: IndexConfig | None = None) -> np.ndarray:
    """idf = ln(N / N_t) of every index term over a sample of N frames (unseen terms: ln N), with
    the beam and score levels of ``index``."""
    index = index or IndexConfig()
    df = np.zeros(vocabulary.n_nodes, np.int64)
    for f in sample:
        words = vocabulary.quantize(f.descriptors, index.beam)
        df[vocabulary.bag(words, index.score_levels)[0]] += 1
    return idf(df, len(sample))


def detect(source: str, vocabulary: Vocabulary | None = None, config: LoopConfig | None = None, *,
           feature: FeatureConfig | None = None, keep_scores: bool = False,
           tree: TreeConfig | None = None, train_source: str | None = None
           ) -> Iterator[tuple[str, FrameResult]]:
    """Run a :class:`LoopDetector` over a sequence, yielding ``(name, result)`` per frame.

    The first ``config.train_frames`` frames are read ahead: with no ``vocabulary``, one is
    trained on their descriptors (``feature``, ``tree``), and the idf weights come from them
    (DBoW2 takes its weights from its training images). Then every frame, those first ones
    included, is processed in order, online. ``frame`` is always the 0-based position in the
    input; frames that cannot be read or have no features are not given to the detector: they come
    as results with ``skipped`` set and reason ``"skipped: ..."``. ``FrameResult.ms`` includes the
    feature extraction (not the decoding). ``train_source``: another sequence whose first
    ``train_frames`` frames train the vocabulary, the idf and FAB-MAP instead.
    """
    config = config or LoopConfig()
    cfg_feature = vocabulary.feature if vocabulary is not None else feature or FeatureConfig()
    stream = extracted(frames(source, config.every), cfg_feature)
    warm = list(itertools.islice(stream, config.train_frames))
    trained_on = warm
    if train_source is not None:
        other = extracted(frames(train_source, config.every), cfg_feature)
        trained_on = list(itertools.islice(other, config.train_frames))
        other.close()
    sample = [f for _, f, _ in trained_on if isinstance(f, Features)]
    if not trained_on:
        raise ImageError(describe(train_source or source, "no image files found"))
    if not sample:
        raise ImageError(describe(train_source or source,
                                  f"no frame with features among the first {config.train_frames}"))
    if vocabulary is None:
        vocabulary = Vocabulary.train([f.descriptors for f in sample], tree, feature=cfg_feature,
                                      show_progress=False)
    det = LoopDetector(vocabulary, config, keep_scores=keep_scores, idf=sample_idf(vocabulary, sample),
                       training=sample)
    for fr, f, ms in itertools.chain(warm, stream):
        if isinstance(f, ImageError):
            yield fr.name, FrameResult(fr.position, None, f"skipped: {f}", None, 0.0, skipped=True,
                                       time_s=fr.time_s)
            continue
        r = det.process(f, fr.position)
        r.ms += ms
        r.time_s = fr.time_s
        yield fr.name, r


def extracted(stream: Iterable[Frame], config: FeatureConfig, workers: int | None = None
              ) -> Generator[tuple[Frame, Features | ImageError, float], None, None]:
    """``(frame, features or the error, extraction ms)`` of every frame, in input order, extracted
    :data:`~vocabtree.config.LOOKAHEAD` frames ahead on ``workers`` threads (default: all cores;
    OpenCV releases the GIL). A frame's detector starts at the threshold the frame ``LOOKAHEAD``
    before it settled on (sequence frames resemble each other: that saves failed passes)."""
    pending: deque = deque()
    start = None
    with ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        for fr in stream:
            if len(pending) == LOOKAHEAD:
                item = pending.popleft().result()
                if isinstance(item[1], Features):
                    start = item[1].threshold
                yield item
            pending.append(pool.submit(_extract_frame, fr, config, start))
        for future in pending:  # nothing is submitted after these: no start to note
            yield future.result()


def _extract_frame(fr: Frame, config: FeatureConfig, start: float | None
                   ) -> tuple[Frame, Features | ImageError, float]:
    """One frame's features (or the error it gave) and the milliseconds they took."""
    if isinstance(fr.image, ImageError):
        return fr, fr.image, 0.0
    t = time.perf_counter()
    try:
        f = extract_gray(fr.image, config, fr.name, start=start)
    except ImageError as e:
        return fr, e, 0.0
    return fr, f, (time.perf_counter() - t) * 1e3
