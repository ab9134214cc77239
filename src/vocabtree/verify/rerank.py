"""Re-ranking by verification: verified candidates first."""

from __future__ import annotations

from .models import Verification


def rerank(order: list[int], results: dict[int, Verification]) -> list[int]:
    """Verified candidates first (most inliers, then smallest error), then the rest in ``order``."""
    verified = [i for i in order if i in results and results[i].verified]
    verified.sort(key=lambda i: (-results[i].inliers, results[i].error))
    chosen = set(verified)
    return verified + [i for i in order if i not in chosen]
