"""A sequence through the detector: frames read, features extracted, a vocabulary trained on the
first frames when none is given, idf fixed from them, every frame processed in order."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator

import numpy as np

from ..config import FeatureConfig, IndexConfig, LoopConfig, TreeConfig
from ..errors import ImageError, describe
from ..features import Features, Frame, extract_gray, frames
from ..index import bag_of_words, idf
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
        df[bag_of_words(vocabulary.terms(words, index.score_levels))[0]] += 1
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
    stream = frames(source, config.every)
    last = {"threshold": None}  # a frame's detector starts where the previous one settled

    def extracted(fr: Frame) -> tuple[Frame, Features | ImageError, float]:
        if isinstance(fr.image, ImageError):
            return fr, fr.image, 0.0
        t = time.perf_counter()
        try:
            f = extract_gray(fr.image, cfg_feature, fr.name, start=last["threshold"])
        except ImageError as e:
            return fr, e, 0.0
        last["threshold"] = f.threshold
        return fr, f, (time.perf_counter() - t) * 1e3

    warm = [extracted(fr) for fr in itertools.islice(stream, config.train_frames)]
    trained_on = warm if train_source is None else [
        extracted(fr) for fr in itertools.islice(frames(train_source, config.every), config.train_frames)]
    sample = [f for _, f, _ in trained_on if isinstance(f, Features)]
    if not sample:
        raise ImageError(describe(train_source or source,
                                  f"no frame with features among the first {config.train_frames}"))
    if vocabulary is None:
        vocabulary = Vocabulary.train([f.descriptors for f in sample], tree, feature=cfg_feature,
                                      show_progress=False)
    det = LoopDetector(vocabulary, config, keep_scores=keep_scores, idf=sample_idf(vocabulary, sample),
                       training=sample)
    for fr, f, ms in itertools.chain(warm, map(extracted, stream)):
        if isinstance(f, ImageError):
            yield fr.name, FrameResult(fr.position, None, f"skipped: {f}", None, 0.0, skipped=True,
                                       time_s=fr.time_s)
            continue
        r = det.process(f, fr.position)
        r.ms += ms
        r.time_s = fr.time_s
        yield fr.name, r
