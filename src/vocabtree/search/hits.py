"""What a query returns: :class:`Hit` (id, path, score, verification), its JSON form, and why a hit
ranks above a better-scoring one (:func:`reranked`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..verify import Verification

#: Significant digits of scores in JSON (float32 arithmetic has no more).
SCORE_DIGITS = 6


@dataclass(frozen=True, repr=False)
class Hit:
    """One query result: database image id, its path as given to ``add``, its score, and with
    ``verify`` the :class:`~vocabtree.verify.Verification` (None when not verified)."""

    id: int
    path: str
    score: float
    verification: Verification | None = None

    def __repr__(self) -> str:
        v = "" if self.verification is None else f", {self.verification!r}"
        return f"Hit({self.id}, {self.path!r}, {self.score:.4f}{v})"

    def to_json(self, verify: bool) -> dict:
        """The result as ``query --json`` and the service give it: id, path, score (6 significant
        digits); with ``verify`` also inliers, verified and model (its matrix maps query pixels to
        the result's; null when no model was fitted or tried)."""
        out: dict = {"id": self.id, "path": self.path, "score": float(f"{self.score:.{SCORE_DIGITS}g}")}
        if verify:
            v = self.verification
            out.update({"inliers": 0 if v is None else v.inliers,
                        "verified": v is not None and v.verified,
                        "model": None if v is None or v.model is None else
                        {"type": v.model, "matrix": np.asarray(v.matrix).tolist()}})
        return out


def reranked(hits: Sequence[Hit]) -> list[str | None]:
    """Why each hit ranks above a later one that scores more, or None where it does not:
    ``"inliers"`` (verified: verified hits come first, by inliers) or ``"consensus"`` (tried and
    not verified: ranked by score and spatial consensus, :mod:`vocabtree.verify.rerank`)."""
    out: list[str | None] = []
    best_after = -np.inf
    for h in reversed(hits):
        v = h.verification
        out.append(None if h.score >= best_after or v is None else "inliers" if v.verified else "consensus")
        best_after = max(best_after, h.score)
    return out[::-1]
