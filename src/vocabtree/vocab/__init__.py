"""The visual vocabulary: the tree and its training."""

from .kmeans import kmeans, kmeans_segments
from .tree import Vocabulary

__all__ = ["Vocabulary", "kmeans", "kmeans_segments"]
