"""Hierarchical k-means: k-means++ seeding and Lloyd iterations of every node of a tree level in
one call, for float (L2) and binary (Hamming) descriptors.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np

from .distance import dist, dist2


@nb.njit(cache=True)
def _copy_row(dst, j, src, i):
    """``dst[j] = src[i]`` as a loop: numba's row assignment compiles a shape-mismatch error message
    (its string formatting cost 3.7 s of the first compilation of k-means)."""
    for t in range(src.shape[1]):
        dst[j, t] = src[i, t]


@nb.njit(cache=True)
def _seed(x, lo, hi, k, u, c):
    """Seed rows lo..hi into ``c``; returns the number of distinct centres chosen."""
    n = hi - lo
    dmin = np.empty(n, dtype=np.float64)
    first = lo + min(int(u[0] * n), n - 1)
    _copy_row(c, 0, x, first)
    for i in range(n):
        dmin[i] = dist2(x, lo + i, c, 0)
    kc = 1
    while kc < k:
        total = dmin.sum()
        if total <= 0.0:
            break
        r = u[kc] * total
        acc = 0.0
        pick = -1
        for i in range(n):
            acc += dmin[i]
            if acc > r and dmin[i] > 0.0:
                pick = i
                break
        if pick < 0:  # rounding at the very end of the cumulative sum
            for i in range(n - 1, -1, -1):
                if dmin[i] > 0.0:
                    pick = i
                    break
        _copy_row(c, kc, x, lo + pick)
        for i in range(n):
            d = dist2(x, lo + i, c, kc)
            if d < dmin[i]:
                dmin[i] = d
        kc += 1
    return kc


@nb.njit(cache=True)
def _assign(x, lo, hi, c, kc, labels, dist_out):
    """Nearest-centre assignment of rows lo..hi; returns how many labels changed."""
    changed = 0
    for i in range(lo, hi):
        best = 0
        bd = dist(x, i, c, 0)
        for j in range(1, kc):
            d = dist(x, i, c, j)
            if d < bd:
                bd = d
                best = j
        if labels[i] != best:
            changed += 1
            labels[i] = best
        dist_out[i - lo] = bd
    return changed


@nb.njit(cache=True)
def _repair_empty(x, lo, hi, kc, labels, dist, counts, c):
    """Move each empty centre onto the point farthest from its own centre (in a cluster of >1)."""
    for j in range(kc):
        if counts[j] > 0:
            continue
        far = -1
        fd = -1.0
        for i in range(lo, hi):
            if counts[labels[i]] > 1 and dist[i - lo] > fd:
                fd = dist[i - lo]
                far = i
        if far < 0:
            return
        counts[labels[far]] -= 1
        labels[far] = j
        counts[j] = 1
        dist[far - lo] = 0.0
        _copy_row(c, j, x, far)


@nb.njit(cache=True)
def _kmeans_l2_one(x, lo, hi, k, max_iter, tol, u, c, labels):
    kc = _seed(x, lo, hi, k, u, c)
    d = x.shape[1]
    dist = np.empty(hi - lo, dtype=np.float32)
    # tolerance is relative to the segment's mean squared distance to its mean
    mean = np.zeros(d, dtype=np.float64)
    for i in range(lo, hi):
        for t in range(d):
            mean[t] += x[i, t]
    mean /= hi - lo
    var = 0.0
    for i in range(lo, hi):
        for t in range(d):
            e = x[i, t] - mean[t]
            var += e * e
    limit = tol * var / (hi - lo)
    for i in range(lo, hi):
        labels[i] = -1
    sums = np.zeros((kc, d), dtype=np.float64)
    counts = np.zeros(kc, dtype=np.int64)
    for _ in range(max_iter):
        changed = _assign(x, lo, hi, c, kc, labels, dist)
        if changed == 0:
            return kc
        counts[:] = 0
        for i in range(lo, hi):
            counts[labels[i]] += 1
        _repair_empty(x, lo, hi, kc, labels, dist, counts, c)
        sums[:] = 0.0
        for i in range(lo, hi):
            j = labels[i]
            for t in range(d):
                sums[j, t] += x[i, t]
        shift = 0.0
        for j in range(kc):
            if counts[j] == 0:
                continue
            move = 0.0
            for t in range(d):
                v = np.float32(sums[j, t] / counts[j])
                e = v - c[j, t]
                move += e * e
                c[j, t] = v
            shift = max(shift, move)
        if shift <= limit:
            break
    _assign(x, lo, hi, c, kc, labels, dist)
    return kc


@nb.njit(cache=True)
def _kmeans_hamming_one(x, lo, hi, k, max_iter, u, c, labels):
    """k-majority: Hamming assignment, centre bit = majority of its members' bits (tie -> 0)."""
    kc = _seed(x, lo, hi, k, u, c)
    nbytes = x.shape[1]
    dist = np.empty(hi - lo, dtype=np.float32)
    for i in range(lo, hi):
        labels[i] = -1
    bits = np.zeros((kc, nbytes * 8), dtype=np.int64)
    counts = np.zeros(kc, dtype=np.int64)
    for _ in range(max_iter):
        changed = _assign(x, lo, hi, c, kc, labels, dist)
        if changed == 0:
            return kc
        counts[:] = 0
        for i in range(lo, hi):
            counts[labels[i]] += 1
        _repair_empty(x, lo, hi, kc, labels, dist, counts, c)
        bits[:] = 0
        for i in range(lo, hi):
            j = labels[i]
            for b in range(nbytes):
                v = x[i, b]
                for t in range(8):
                    if (v >> (7 - t)) & 1:
                        bits[j, b * 8 + t] += 1
        moved = False
        for j in range(kc):
            if counts[j] == 0:
                continue
            for b in range(nbytes):
                v = 0
                for t in range(8):
                    if 2 * bits[j, b * 8 + t] > counts[j]:
                        v |= 1 << (7 - t)
                if c[j, b] != v:
                    moved = True
                    c[j, b] = v
        if not moved:
            break
    _assign(x, lo, hi, c, kc, labels, dist)
    return kc


@nb.njit(cache=True, nogil=True)
def kmeans_range_l2(x, lo, hi, k, max_iter, tol, uniforms, centres, n_centres, labels, s0, s1):
    """k-means (k-means++ seeding, Lloyd) on each segment ``x[lo[s]:hi[s]]`` (non-empty) for ``s``
    in ``s0..s1``, into ``centres (S, k, d)`` float32, ``n_centres (S,)`` int32 and ``labels (n,)``
    int32 (local to each segment). ``uniforms (S, k)`` are the seeding draws, so results are
    reproducible. Serial and without the GIL: :func:`vocabtree.vocab.kmeans_segments` runs ranges
    of segments on threads (a ``prange`` kernel cost 7 s more to compile on first use)."""
    for s in range(s0, s1):
        n_centres[s] = _kmeans_l2_one(x, lo[s], hi[s], k, max_iter, tol, uniforms[s], centres[s], labels)


@nb.njit(cache=True, nogil=True)
def kmeans_range_hamming(x, lo, hi, k, max_iter, uniforms, centres, n_centres, labels, s0, s1):
    """Binary-descriptor twin of :func:`kmeans_range_l2` (k-majority; ``centres`` uint8)."""
    for s in range(s0, s1):
        n_centres[s] = _kmeans_hamming_one(x, lo[s], hi[s], k, max_iter, uniforms[s], centres[s], labels)

