"""Geometric verification: tentative matches, models (homography / fundamental), re-ranking."""

from ..config import VerifyConfig
from .matches import Side, tentative_matches
from .models import Verification, verify_pair
from .rerank import contrast, contrast_floor, rerank

__all__ = ["Side", "Verification", "VerifyConfig", "contrast", "contrast_floor", "rerank",
           "tentative_matches", "verify_pair"]
