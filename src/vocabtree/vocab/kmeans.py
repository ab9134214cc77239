"""k-means for visual vocabularies: k-means++ seeding, capped Lloyd iterations, empty-cluster repair.

Float descriptors are clustered with Euclidean distance, binary descriptors (``uint8`` rows) with
Hamming distance and k-majority centres (each bit the majority of the members' bits). The input is
never written to: centres are fresh arrays.
"""

from __future__ import annotations

import numpy as np

from .. import kernels
from ..errors import ParameterError


def kmeans_segments(
    x: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    k: int,
    *,
    rng: np.random.Generator,
    max_iter: int = 10,
    tol: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cluster each segment ``x[lo[s]:hi[s]]`` into at most ``k`` clusters.

    Parameters
    ----------
    x : (n, d) float32 or (n, B) uint8, read only.
    lo, hi : (S,) int64 row ranges; every segment must hold at least one row.
    k : clusters per segment; a segment with fewer distinct rows gets one centre per distinct row.
    rng : source of the k-means++ draws (the result is a function of ``x``, ``k`` and ``rng``).
    max_iter, tol : Lloyd stops after ``max_iter`` iterations, when no label changes, or when no
        centre moves by more than ``tol`` times the segment's mean squared spread (float only).

    Returns
    -------
    centres (S, k, d), n_centres (S,) int32, labels (n,) int32 local to each segment.
    """
    if k < 1 or max_iter < 1:
        raise ParameterError(f"k and max_iter must be >= 1 (got k={k}, max_iter={max_iter})")
    lo = np.ascontiguousarray(lo, dtype=np.int64)
    hi = np.ascontiguousarray(hi, dtype=np.int64)
    if lo.shape != hi.shape or np.any(hi - lo < 1) or np.any(lo < 0) or np.any(hi > len(x)):
        raise ParameterError("every k-means segment must be a non-empty range of rows")
    uniforms = rng.random((len(lo), k))
    if x.dtype == np.uint8:
        return kernels.kmeans_segments_hamming(np.ascontiguousarray(x), lo, hi, k, max_iter, uniforms)
    x = np.ascontiguousarray(x, dtype=np.float32)
    return kernels.kmeans_segments_l2(x, lo, hi, k, max_iter, float(tol), uniforms)


def kmeans(
    x: np.ndarray, k: int, *, seed: int = 0, max_iter: int = 10, tol: float = 1e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Flat k-means of all rows of ``x``: returns ``(centres (k', d), labels (n,))`` with k' <= k."""
    centres, n_centres, labels = kmeans_segments(
        x, np.array([0]), np.array([len(x)]), k, rng=np.random.default_rng(seed), max_iter=max_iter, tol=tol
    )
    return centres[0, : n_centres[0]], labels
