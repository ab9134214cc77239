"""Other tools' files: pair lists for hloc and COLMAP, COLMAP databases."""

from . import colmap
from .pairs import image_pairs, pair_results, write_pairs

__all__ = ["colmap", "image_pairs", "pair_results", "write_pairs"]
