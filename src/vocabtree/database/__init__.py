"""The database: :class:`Database` (one directory or memory), joined from one module per job —
life cycle (:mod:`.core`), catalogue reads (:mod:`.catalogue`), stored features and verification
inputs (:mod:`.stored`), adding and removing (:mod:`.writes`), vocabulary update (:mod:`.update`) —
and the interfaces every layout shares (:mod:`.protocols`). Queries run through
:mod:`vocabtree.search`."""

from __future__ import annotations

from ..search import SCORE_DIGITS, Hit, reranked
from .facade import Database
from .protocols import Index, Shard
from .stored import KEYPOINT_BYTES, KEYPOINT_CACHE, VocabularyMoved
from .writes import AddReport, BatchItem, new_content, settle

__all__ = ["KEYPOINT_BYTES", "KEYPOINT_CACHE", "SCORE_DIGITS", "AddReport", "BatchItem", "Database", "Hit",
           "Index", "Shard", "VocabularyMoved", "new_content", "reranked", "settle"]
