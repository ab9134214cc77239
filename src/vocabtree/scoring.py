"""Bag-of-words weighting (tf-idf, tf, idf, binary) and the six similarity scores.

A bag of words ``v`` has one weight per word: ``v_w = f(n_w) * g_w`` with ``f(n) = n`` (tf-idf, tf)
or ``1`` (idf, binary) and ``g_w = idf_w`` (tf-idf, idf) or ``1`` (tf, binary); it is then normalised
(L1 for l1, chi2, kl and bhattacharyya; L2 for l2; by the number of features for dot). Scores are
similarities: higher is better. On normalised vectors q (query) and d (database image):

====================  =========================================  =======================
score                 definition                                 computed by voting as
====================  =========================================  =======================
``l1`` (default)      ``1 - |q - d|_1 / 2``  (Nistér & Stewénius) ``sum min(q_w, d_w)``
``l2``                ``1 - |q - d|_2 / sqrt(2)``                ``1 - sqrt(1 - q.d)``
``chi2``              ``1 - sum (q_w - d_w)^2 / (q_w + d_w) / 2`` ``2 sum q_w d_w / (q_w + d_w)``
``kl``                ``-sum q_w log(q_w / d_w)`` (d_w = 0 -> eps) ``-(base + sum q_w (log eps - log d_w))``
``bhattacharyya``     ``sum sqrt(q_w d_w)``                      the same sum
``dot``               ``sum q_w d_w``                            the same sum
====================  =========================================  =======================

The sums on the right run over the words the query and the image share, so only the postings of
the query's words are read. ``idf_w = ln(N / N_w)`` over the N images in the database, N_w of which
contain w, floored at :data:`IDF_FLOOR` so that a word found in every image (all words, when N = 1)
still weighs something; words absent from the database get ``ln(N)`` (as if N_w = 1).
"""

from __future__ import annotations

import numpy as np

from . import _kernels
from .errors import ParameterError

WEIGHTINGS = ("tf-idf", "tf", "idf", "binary")
SCORES = {
    "l1": _kernels.L1,
    "l2": _kernels.L2,
    "chi2": _kernels.CHI2,
    "kl": _kernels.KL,
    "bhattacharyya": _kernels.BHATTACHARYYA,
    "dot": _kernels.DOT,
}
IDF_FLOOR = 1e-3
KL_EPS = float(np.finfo(np.float32).eps)


def check(weighting: str, score: str) -> None:
    """Raise :class:`ParameterError` for an unknown weighting or score name."""
    if weighting not in WEIGHTINGS:
        raise ParameterError(f"unknown weighting {weighting!r} (choose from {WEIGHTINGS})")
    if score not in SCORES:
        raise ParameterError(f"unknown score {score!r} (choose from {tuple(SCORES)})")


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


def image_scale(
    norm1: np.ndarray, norm2: np.ndarray, n_features: np.ndarray, weighting: str, score: str
) -> np.ndarray:
    """Per-image factor that normalises ``f(n_w) * g_w`` into the score's unit (float32)."""
    with np.errstate(divide="ignore"):
        if score == "l2":
            s = 1.0 / np.sqrt(norm2)
        elif score == "dot":
            s = 1.0 / n_features if uses_count(weighting) else np.ones(len(n_features))
        else:
            s = 1.0 / norm1
    s = np.where(np.isfinite(s), s, 0.0)
    return s.astype(np.float32)


def query_weights(
    counts: np.ndarray, g: np.ndarray, weighting: str, score: str
) -> np.ndarray:
    """Normalised query weights for words with occurrence ``counts`` and word factors ``g``."""
    f = counts.astype(np.float64) if uses_count(weighting) else np.ones(len(counts))
    v = f * g
    if score == "l2":
        v /= np.sqrt((v * v).sum()) or 1.0
    elif score == "dot":
        if uses_count(weighting):
            v /= counts.sum() or 1
    else:
        v /= v.sum() or 1.0
    return v.astype(np.float32)


def finish(raw: np.ndarray, score: str, q: np.ndarray) -> np.ndarray:
    """Turn the voted sums ``raw`` into similarities (see the table above)."""
    if score == "l2":
        return 1.0 - np.sqrt(np.maximum(0.0, 1.0 - raw))
    if score == "chi2":
        return 2.0 * raw
    if score == "kl":
        q = q[q > 0].astype(np.float64)
        base = float((q * (np.log(q) - np.log(KL_EPS))).sum())
        return -(base + raw)
    return raw


def bag_of_words(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct word ids (int32, sorted) and how often each occurs (uint16, saturating)."""
    uw, cnt = np.unique(np.asarray(words), return_counts=True)
    return uw.astype(np.int32), np.minimum(cnt, np.iinfo(np.uint16).max).astype(np.uint16)
