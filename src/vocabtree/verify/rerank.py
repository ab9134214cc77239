"""Re-ranking by verification: verified candidates first, then the tried ones by their spatial
evidence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..config import VerifyConfig
from .models import Verification


def contrast_floor(results: dict[int, Verification], cfg: VerifyConfig) -> float | None:
    """The inliers a query's verified candidates must reach to stand out from its other
    candidates: ``cfg.contrast`` times the lower quartile of the inliers the tried candidates
    reached (what an unrelated candidate reaches in this query's surroundings: a few in a photo
    collection, a dozen along a corridor whose places all look alike), never more than
    ``cfg.contrast_cap``. None (no floor) for fewer than 4 candidates."""
    if len(results) < 4 or cfg.contrast <= 0:
        return None
    return min(cfg.contrast * float(np.percentile([v.evidence for v in results.values()], 25)),
               cfg.contrast_cap)


def contrast(results: dict[int, Verification], floor: float | None) -> dict[int, Verification]:
    """``results`` with the verified candidates under ``floor`` inliers (:func:`contrast_floor`)
    rejected."""
    if floor is None:
        return results
    return {i: replace(v, verified=False) if v.verified and v.evidence < floor else v
            for i, v in results.items()}


def spatial_score(score: float, consensus: int) -> float:
    """A tried candidate's score weighted by its spatial evidence ``w = ln(1 + consensus)``:
    ``score * w``; a negative score (``kl``) is divided by ``w`` instead, which moves it towards
    0 just as the product moves a positive one up; no consensus ranks last."""
    w = float(np.log1p(consensus))
    if score >= 0:
        return score * w
    return score / w if w > 0 else float("-inf")


def rerank(order: list[int], results: dict[int, Verification], scores: dict[int, float]) -> list[int]:
    """Verified candidates first (most inliers among the tentative matches,
    :attr:`~.models.Verification.evidence`, then smallest error); then the other tried
    candidates by :func:`spatial_score` (``scores``: the tried candidates' scores; one without
    a score ranks last among them); then the untried rest in ``order``. Philbin et al. (2007)
    re-rank by the inlier count alone; keeping the score as a factor ranks look-alike places,
    which reach similar counts, better (corridor recall@1 0.66 against 0.55 by the count,
    docs/tuning.md)."""
    verified = [i for i in results if results[i].verified]
    verified.sort(key=lambda i: (-results[i].evidence, results[i].error))
    tried = [i for i in results if not results[i].verified]
    tried.sort(key=lambda i: -spatial_score(scores[i], results[i].consensus) if i in scores
               else float("inf"))
    return verified + tried + [i for i in order if i not in results]
