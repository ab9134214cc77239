"""Retrieval metrics: Oxford average precision, the N-S score, recall@N, top-1 precision-recall,
homography corner error, and a protocol's figures from full rankings."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .datasets import Benchmark


def average_precision(ranked: Sequence[int], relevant: set[int] | frozenset[int],
                      junk: set[int] | frozenset[int] = frozenset()) -> float:
    """Average precision of a ranking, as Oxford's ``compute_ap``: junk is skipped, precision is
    integrated with the trapezoid rule over recall steps. No relevant items: 0."""
    if not relevant:
        return 0.0
    ap, hits, pos = 0.0, 0, 0
    old_recall, old_precision = 0.0, 1.0
    for item in ranked:
        if item in junk:
            continue
        pos += 1
        if item in relevant:
            hits += 1
            recall, precision = hits / len(relevant), hits / pos
            ap += (recall - old_recall) * (old_precision + precision) / 2
            old_recall, old_precision = recall, precision
        else:
            old_precision = hits / pos
    return ap


def ns_score(rankings: Sequence[Sequence[int]], relevant: Sequence[set[int]], k: int = 4) -> float:
    """Nistér-Stewénius score: mean number of relevant items in the top ``k``."""
    if not rankings:
        return 0.0
    return float(np.mean([len(set(r[:k]) & rel) for r, rel in zip(rankings, relevant, strict=True)]))


def recall_at(rankings: Sequence[Sequence[int]], relevant: Sequence[set[int]], k: int) -> float:
    """Fraction of queries with at least one relevant item in the top ``k``."""
    if not rankings:
        return 0.0
    return float(np.mean([bool(set(r[:k]) & rel) for r, rel in zip(rankings, relevant, strict=True)]))


def precision_recall(top1_scores: Sequence[float], top1_correct: Sequence[bool]) -> dict:
    """Precision and recall when only top-1 answers scoring at least a threshold are accepted.

    Returns the curve (thresholds from high to low), its area (trapezoid, starting at recall 0
    with the first precision) and the highest recall reached at precision 1.
    """
    s = np.asarray(top1_scores, dtype=np.float64)
    c = np.asarray(top1_correct, dtype=bool)
    if len(s) == 0:
        return {"precision": [], "recall": [], "auc": 0.0, "recall_at_100_precision": 0.0}
    order = np.lexsort((np.arange(len(s)), -s))
    tp = np.cumsum(c[order])
    accepted = np.arange(1, len(s) + 1)
    # only cut between distinct scores: tied answers are accepted together
    last = np.r_[s[order][1:] != s[order][:-1], True]
    precision = (tp / accepted)[last]
    recall = (tp / len(s))[last]
    p = np.r_[precision[0], precision]
    r = np.r_[0.0, recall]
    auc = float(np.sum((r[1:] - r[:-1]) * (p[1:] + p[:-1]) / 2))
    perfect = recall[precision >= 1.0]
    return {
        "precision": precision.tolist(), "recall": recall.tolist(), "auc": auc,
        "recall_at_100_precision": float(perfect.max()) if len(perfect) else 0.0,
    }


def corner_error(estimated: np.ndarray, truth: np.ndarray, width: int, height: int) -> float:
    """Mean distance (pixels) between the image corners mapped by two homographies."""
    c = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float)
    a, b = c @ np.asarray(estimated, float).T, c @ np.asarray(truth, float).T
    return float(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1).mean())


def metrics(protocol: Benchmark, rankings: Sequence[Sequence[int]],
            top1: Sequence[float | None]) -> dict:
    """The protocol's figures from full rankings (database indices, best first) and the top-1
    scores (``None`` for systems that give none: then no precision-recall figures)."""
    junk = protocol.junk or [set() for _ in protocol.queries]
    aps = [average_precision(r, rel, j) for r, rel, j in zip(rankings, protocol.relevant, junk, strict=True)]
    clean = [[i for i in r if i not in j] for r, j in zip(rankings, junk, strict=True)]  # junk is no miss
    out = {
        "map": float(np.mean(aps)) if aps else 0.0,
        "recall@1": recall_at(clean, protocol.relevant, 1),
        "recall@5": recall_at(clean, protocol.relevant, 5),
        "recall@10": recall_at(clean, protocol.relevant, 10),
        "ap": aps,
    }
    if protocol.name == "ukbench":
        out["ns_score"] = ns_score(rankings, protocol.relevant, 4)
    if protocol.name == "vpr" and all(s is not None for s in top1):
        correct = [bool(r) and r[0] in rel for r, rel in zip(rankings, protocol.relevant, strict=True)]
        pr = precision_recall([float(s) for s in top1 if s is not None], correct)
        out["pr_auc"] = pr["auc"]
        out["recall@100%precision"] = pr["recall_at_100_precision"]
        out["pr_curve"] = {"precision": pr["precision"], "recall": pr["recall"]}
    if protocol.name == "homography":
        ranking = clean[0]  # without the query itself, which is in the database
        out["ranks"] = {Path(protocol.database[i]).name: ranking.index(i) + 1 if i in ranking else None
                        for i in sorted(protocol.relevant[0])}
    return out
