"""Bag-of-words weighting: term frequencies, idf, and the word factor of each weighting.

A bag of words ``v`` has one weight per term: ``v_w = f(n_w) * g_w`` with ``f(n) = n`` (tf-idf, tf)
or ``1`` (idf, binary) and ``g_w = idf_w`` (tf-idf, idf) or ``1`` (tf, binary); each score then
normalises it (:mod:`vocabtree.index.scores`).

``idf_w = ln(N / N_w)`` over the N images of the index, N_w of which contain w, floored at
:data:`IDF_FLOOR` so that a word found in every image (all words, when N = 1) still weighs
something; words absent from the index get ``ln(N)`` (as if N_w = 1). The idf policy of an index
is *local* (from its own images) or *fixed* (given once, as DBoW2 takes it from its training
images, so adding an image changes no other image's weights).
"""

from __future__ import annotations

import numpy as np

IDF_FLOOR = 1e-3


def idf(df: np.ndarray, n_images: int) -> np.ndarray:
    """float32 idf per word from document frequencies ``df`` over ``n_images`` images."""
    n = max(int(n_images), 1)
    with np.errstate(divide="ignore"):
        v = np.log(n / np.maximum(df, 1).astype(np.float64))
    return np.maximum(v, IDF_FLOOR).astype(np.float32)


def uses_count(weighting: str) -> bool:
    """Whether the weight grows with the number of times a word occurs in the image."""
    return weighting in ("tf-idf", "tf")


def word_factor(weighting: str, idf_values: np.ndarray) -> np.ndarray:
    """The per-word factor ``g``: idf for tf-idf and idf weighting, 1 otherwise."""
    if weighting in ("tf-idf", "idf"):
        return idf_values
    return np.ones_like(idf_values)


def bag_of_words(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct word ids (int32, sorted) and how often each occurs (uint16, saturating)."""
    uw, cnt = np.unique(np.asarray(words), return_counts=True)
    return uw.astype(np.int32), np.minimum(cnt, np.iinfo(np.uint16).max).astype(np.uint16)
