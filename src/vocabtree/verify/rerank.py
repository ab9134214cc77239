"""Re-ranking by verification: verified candidates first."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..config import VerifyConfig
from .models import Verification


def contrast(results: dict[int, Verification], cfg: VerifyConfig) -> dict[int, Verification]:
    """A query's verified candidates must stand out from its other candidates: at least
    ``cfg.contrast`` times the lower quartile of the inliers the tried candidates reached (what
    an unrelated candidate reaches in this query's surroundings: a few in a photo collection,
    a dozen along a corridor whose places all look alike), and never more than
    ``cfg.contrast_cap`` is asked. Fewer than 4 candidates are left as they are."""
    if len(results) < 4 or cfg.contrast <= 0:
        return results
    floor = min(cfg.contrast * float(np.percentile([v.inliers for v in results.values()], 25)),
                cfg.contrast_cap)
    return {i: replace(v, verified=False) if v.verified and v.inliers < floor else v
            for i, v in results.items()}


def rerank(order: list[int], results: dict[int, Verification]) -> list[int]:
    """Verified candidates first (most inliers, then smallest error), then the rest in ``order``."""
    verified = [i for i in order if i in results and results[i].verified]
    verified.sort(key=lambda i: (-results[i].inliers, results[i].error))
    chosen = set(verified)
    return verified + [i for i in order if i not in chosen]
