"""Other tools' files: pair lists for hloc and COLMAP."""

from .pairs import image_pairs, write_pairs

__all__ = ["image_pairs", "write_pairs"]
