"""The search pipeline over any index: shortlist → embedding → verification → contrast → re-rank →
expansion (:mod:`.pipeline`), and what it returns (:mod:`.hits`)."""

from __future__ import annotations

from .hits import SCORE_DIGITS, Hit, reranked
from .pipeline import Query, Searchable, Trace, ranked, search

__all__ = ["SCORE_DIGITS", "Hit", "Query", "Searchable", "Trace", "ranked", "reranked", "search"]
