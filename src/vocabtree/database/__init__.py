"""The database: :class:`Database` (one directory or memory), composed of one part per job — the
core (:mod:`.core`: store, vocabulary, inverted file, life cycle and scoring), catalogue reads
(:mod:`.catalogue`), stored features and verification inputs (:mod:`.stored`), adding and removing
(:mod:`.writes`), vocabulary update (:mod:`.update`) — and the interfaces every layout shares
(:mod:`.protocols`). Queries run through :mod:`vocabtree.search`."""

from __future__ import annotations

from ..search import SCORE_DIGITS, Hit, reranked
from .facade import Database
from .protocols import CatalogueReads, FeatureReads, Index, Scoring, Shard, Writing
from .stored import KEYPOINT_BYTES, KEYPOINT_CACHE, VocabularyMoved
from .writes import AddReport, BatchItem, new_content, settle

__all__ = ["AddReport", "BatchItem", "CatalogueReads", "Database", "FeatureReads", "Hit", "Index",
           "KEYPOINT_BYTES", "KEYPOINT_CACHE", "SCORE_DIGITS", "Scoring", "Shard", "VocabularyMoved",
           "Writing", "new_content", "reranked", "settle"]
