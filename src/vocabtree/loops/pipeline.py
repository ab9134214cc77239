"""A sequence through the detector: frames read, features extracted, a vocabulary trained on the
first frames when none is given, idf fixed from them, every frame processed in order."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator

import numpy as np

from ..config import FeatureConfig, IndexConfig, LoopConfig, TreeConfig
from ..errors import ImageError, describe
from ..features import Features, extract_gray, frames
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
           feature: str | FeatureConfig = "sift", keep_scores: bool = False,
           tree: TreeConfig | None = None) -> Iterator[tuple[str, FrameResult]]:
    """Run a :class:`LoopDetector` over a sequence, yielding ``(name, result)`` per frame.

    The first ``config.train_frames`` frames are read ahead: with no ``vocabulary``, one is
    trained on their descriptors (``feature``, ``tree``), and the idf weights come from them
    (DBoW2 takes its weights from its training images). Then every frame, those first ones
    included, is processed in order, online. Frames that cannot be read or have no features are
    not given to the detector: they come as results with ``frame = -1`` and reason
    ``"skipped: ..."``. ``FrameResult.ms`` includes the feature extraction (not the decoding).
    """
    config = config or LoopConfig()
    if vocabulary is not None:
        cfg_feature = vocabulary.feature
    else:
        cfg_feature = feature if isinstance(feature, FeatureConfig) else FeatureConfig(kind=feature)
    stream = frames(source, config.every)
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

    warm = [extracted(item) for item in itertools.islice(stream, config.train_frames)]
    sample = [f for _, f, _ in warm if isinstance(f, Features)]
    if not sample:
        raise ImageError(describe(source, f"no frame with features among the first {config.train_frames}"))
    if vocabulary is None:
        vocabulary = Vocabulary.train([f.descriptors for f in sample], tree, feature=cfg_feature,
                                      show_progress=False)
    det = LoopDetector(vocabulary, config, keep_scores=keep_scores, idf=sample_idf(vocabulary, sample))
    for name, f, ms in itertools.chain(warm, map(extracted, stream)):
        if isinstance(f, ImageError):
            yield name, FrameResult(-1, None, f"skipped: {f}", None, 0.0)
            continue
        r = det.process(f)
        r.ms += ms
        yield name, r
