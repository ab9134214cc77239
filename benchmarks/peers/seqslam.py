"""SeqSLAM (Milford & Wyeth, ICRA 2012) as a peer, written from the paper (and OpenSeqSLAM2.0's
description, Talbot et al. 2018):

1. each frame as a 64×32 gray thumbnail, patch-normalised (8×8 patches to zero mean, unit spread);
2. the difference matrix: mean absolute difference of every query thumbnail to every reference one;
3. local contrast enhancement: each cell against the mean and spread of the ``contrast`` reference
   cells around it, in its query's row;
4. the sequence: straight lines over the latest ``length`` query frames (frames <= t answer frame t,
   the same online contract as vocabtree's matcher) at speeds 0.8-1.25 reference frames a query
   frame, the line of least mean enhanced difference ending at a reference frame wins it;
   its score is the best line's difference against the best one more than ``window`` frames away.

Single-image answers are the raw difference matrix's best reference (what SeqSLAM's thumbnails do
alone); precision-recall from the sequence scores as vocabtree's evaluation computes it.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from vocabtree.features import decode, read_bytes

NAME = "seqslam"
SIZE = (64, 32)
PATCH = 8
SPEEDS = np.linspace(0.8, 1.25, 10)


def thumbnail(path: str) -> np.ndarray:
    """A frame's patch-normalised 64×32 thumbnail, flattened (float32)."""
    g = cv2.resize(decode(read_bytes(path), path), SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
    out = np.empty_like(g)
    for y in range(0, SIZE[1], PATCH):
        for x in range(0, SIZE[0], PATCH):
            p = g[y: y + PATCH, x: x + PATCH]
            out[y: y + PATCH, x: x + PATCH] = (p - p.mean()) / (p.std() + 1e-6)
    return out.ravel()


def differences(queries: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """Mean absolute difference of each query thumbnail to each reference one: (nq, nr)."""
    from scipy.spatial.distance import cdist

    return (cdist(queries, refs, "cityblock") / queries.shape[1]).astype(np.float32)


def enhanced(d: np.ndarray, contrast: int) -> np.ndarray:
    """Local contrast enhancement along each row, over ``contrast`` reference cells around each."""
    d = d.astype(np.float64)
    n, h = d.shape[1], contrast // 2
    c1 = np.cumsum(np.pad(d, ((0, 0), (1, 0))), axis=1)
    c2 = np.cumsum(np.pad(d * d, ((0, 0), (1, 0))), axis=1)
    lo, hi = np.clip(np.arange(n) - h, 0, n), np.clip(np.arange(n) + h + 1, 0, n)
    m = (c1[:, hi] - c1[:, lo]) / (hi - lo)
    s = np.sqrt(np.maximum((c2[:, hi] - c2[:, lo]) / (hi - lo) - m * m, 1e-12))
    return (d - m) / s


def sequences(e: np.ndarray, length: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Each query frame's sequence match and score (online: its latest ``length`` frames)."""
    nq, nr = e.shape
    match, score = np.zeros(nq, np.int64), np.zeros(nq)
    ends = np.arange(nr)
    for t in range(nq):
        k = np.arange(max(0, t - length + 1), t + 1)
        best = np.full(nr, np.inf)
        for v in SPEEDS:
            cols = ends[None, :] + np.rint((k - t)[:, None] * v).astype(np.int64)
            vals = np.where(cols >= 0, e[k[:, None], np.clip(cols, 0, nr - 1)], np.nan)
            best = np.fmin(best, np.nanmean(vals, axis=0))
        j = int(np.argmin(best))
        away = np.abs(ends - j) > window
        match[t] = j
        score[t] = float(best[away].min() - best[j]) if away.any() else 0.0
    return match, score


def run(database: list[str], queries: list[str], length: int = 10, contrast: int = 10,
        window: int = 5) -> dict:
    """Single-image and sequence answers (database indices) for ``queries`` in order."""
    t = time.perf_counter()
    refs = np.stack([thumbnail(p) for p in database])
    qs = np.stack([thumbnail(p) for p in queries])
    feat_ms = (time.perf_counter() - t) / (len(refs) + len(qs)) * 1e3
    d = differences(qs, refs)
    t = time.perf_counter()
    match, score = sequences(enhanced(d, contrast), length, window)
    seq_ms = (time.perf_counter() - t) / len(qs) * 1e3
    return {"single": np.argmin(d, axis=1).tolist(), "sequence": match.tolist(),
            "sequence_score": score.tolist(), "feat_ms": round(feat_ms, 3), "sequence_ms": round(seq_ms, 3)}
