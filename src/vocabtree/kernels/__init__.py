"""Hot loops compiled with numba, one module a domain: descriptor distances, tree descent,
k-means, the inverted file's votes and merges, matching, geometric models, FAB-MAP and sequences.

Each kernel has a pure-NumPy twin in ``tests/reference.py`` that defines what it computes;
the tests compare the two on random data. Float descriptors use squared Euclidean distance,
binary descriptors (``uint8`` rows) Hamming distance. Ties always go to the lowest index.
"""

from __future__ import annotations

from .descent import descend, descend_beam, descend_dbow
from .distance import dist, dist2
from .fabmap import chow_liu_tree
from .geometry import best_similarity, fit_homography, homography_check, similarity_votes, symmetric_fit
from .kmeans import kmeans_range_hamming, kmeans_range_l2
from .matching import guided_match, hamming_twins, hamming_votes, match, project, row_sums
from .merging import key_counts, lay_out, live_counts
from .sequences import loop_paths, sequence_paths
from .voting import (
    BHATTACHARYYA,
    CHI2,
    DOT,
    KL,
    L1,
    L2,
    accumulate_norms,
    accumulate_norms_dense,
    build_csr,
    expand,
    expand_dense,
    threads,
    top_k_small,
    vote,
    vote_dense,
    vote_dense_serial,
    vote_serial,
)

__all__ = [
    "BHATTACHARYYA", "CHI2", "DOT", "KL", "L1", "L2", "accumulate_norms", "accumulate_norms_dense",
    "best_similarity", "build_csr", "chow_liu_tree", "descend", "descend_beam", "descend_dbow",
    "dist", "dist2", "expand", "expand_dense", "fit_homography", "guided_match", "hamming_twins",
    "hamming_votes", "homography_check", "kmeans_range_hamming", "kmeans_range_l2", "key_counts",
    "lay_out", "live_counts", "loop_paths", "match", "project", "row_sums", "sequence_paths",
    "similarity_votes", "symmetric_fit", "threads", "top_k_small", "vote", "vote_dense",
    "vote_dense_serial", "vote_serial",
]
