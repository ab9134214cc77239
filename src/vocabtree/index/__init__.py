"""The inverted file: postings segments, weighting and idf, the six scores, voting."""

from .invfile import MAX_SEGMENTS, InvertedFile, top_k
from .postings import Segment
from .scores import SCORES, Score
from .weights import bag_of_words, idf

__all__ = ["MAX_SEGMENTS", "SCORES", "InvertedFile", "Score", "Segment", "bag_of_words", "idf", "top_k"]
