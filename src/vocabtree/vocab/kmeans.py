"""k-means for visual vocabularies: k-means++ seeding, capped Lloyd iterations, empty-cluster repair.

Float descriptors are clustered with Euclidean distance, binary descriptors (``uint8`` rows) with
Hamming distance and k-majority centres (each bit the majority of the members' bits). The input is
never written to: centres are fresh arrays. Segments are clustered on threads, in ranges of about
equal rows, by a serial kernel that releases the GIL.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numba as nb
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
    binary = x.dtype == np.uint8
    x = np.ascontiguousarray(x, dtype=np.uint8 if binary else np.float32)
    centres = np.zeros((len(lo), k, x.shape[1]), dtype=x.dtype)
    n_centres = np.zeros(len(lo), dtype=np.int32)
    labels = np.empty(len(x), dtype=np.int32)

    def cluster(s0: int, s1: int) -> None:
        if binary:
            kernels.kmeans_range_hamming(x, lo, hi, k, max_iter, uniforms, centres, n_centres, labels, s0, s1)
        else:
            kernels.kmeans_range_l2(x, lo, hi, k, max_iter, float(tol), uniforms, centres, n_centres, labels,
                                    s0, s1)

    parts = _balanced(hi - lo, nb.get_num_threads())
    if len(parts) == 1:
        cluster(*parts[0])
    else:  # segments are independent: the result does not depend on the threads
        with ThreadPoolExecutor(min(len(parts), nb.get_num_threads())) as pool:
            list(pool.map(lambda p: cluster(*p), parts))
    return centres, n_centres, labels


def _balanced(sizes: np.ndarray, threads: int) -> list[tuple[int, int]]:
    """Contiguous ranges of segments holding about equal numbers of rows, 4 a thread (so that one
    large segment does not leave the other threads idle for long)."""
    if threads <= 1 or len(sizes) <= 1:
        return [(0, len(sizes))]
    ends = np.searchsorted(np.cumsum(sizes), np.linspace(0, sizes.sum(), 4 * threads + 1)[1:], "left") + 1
    bounds = np.unique(np.concatenate([[0], np.minimum(ends, len(sizes))]))
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def kmeans(
    x: np.ndarray, k: int, *, seed: int = 0, max_iter: int = 10, tol: float = 1e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Flat k-means of all rows of ``x``: returns ``(centres (k', d), labels (n,))`` with k' <= k."""
    centres, n_centres, labels = kmeans_segments(
        x, np.array([0]), np.array([len(x)]), k, rng=np.random.default_rng(seed), max_iter=max_iter, tol=tol
    )
    return centres[0, : n_centres[0]], labels
