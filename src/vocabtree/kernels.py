"""Hot loops compiled with numba.

Each kernel has a pure-NumPy twin in ``tests/reference.py`` that defines what it computes;
the tests compare the two on random data. Float descriptors use squared Euclidean distance,
binary descriptors (``uint8`` rows) Hamming distance. Ties always go to the lowest index.
"""

from __future__ import annotations

import os

# The parallel kernels run on numba's OpenMP threads, which GNU OpenMP keeps spinning for a
# while after each kernel; on a small machine they then take the cores from whatever runs next
# (scoring after quantisation: 18.5 ms instead of 5.9 on 2 cores, docs/tuning.md). Idle
# threads sleep instead, unless the environment says otherwise.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba as nb  # noqa: E402 (after the wait policy, which OpenMP reads when it starts)
import numpy as np
from numba.extending import overload
from numba.np.numpy_support import as_dtype

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int32)

# Score kinds understood by :func:`vote` (see vocabtree.scoring for the formulas).
L1, L2, CHI2, KL, BHATTACHARYYA, DOT = 0, 1, 2, 3, 4, 5


@nb.njit(cache=True, fastmath=True)
def _sqdist(a, i, b, j):
    """Squared distance of rows a[i] and b[j] (explicit 2-D indexing: slices do not vectorise)."""
    s = np.float32(0.0)
    for t in range(a.shape[1]):
        d = a[i, t] - b[j, t]
        s += d * d
    return s


@nb.njit(cache=True)
def _hamming(a, i, b, j):
    s = 0
    for t in range(a.shape[1]):
        s += _POPCOUNT[a[i, t] ^ b[j, t]]
    return s


_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)


@nb.njit(cache=True)
def _popcount64(x):
    """Set bits of a uint64: a SWAR popcount, 8x fewer steps than the byte table. uint64
    constants throughout (numba promotes uint64 mixed with int64 to float)."""
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return int((x * _H01) >> np.uint64(56))


@nb.njit(cache=True)
def _hamming64(a, i, b, j):
    """Hamming distance of rows of uint64 words (binary descriptors viewed 8 bytes at a time)."""
    s = 0
    for t in range(a.shape[1]):
        s += _popcount64(a[i, t] ^ b[j, t])
    return s


@nb.njit(cache=True)
def _margin_distance(m, i, c, j):
    """Asymmetric distance of a float row of margins ``m[i]`` (a descriptor's rotated coordinates
    less its node centre's) to a code ``c[j]`` (uint64 words of sign bits, least significant
    first): the sum of ``|m|`` over the bits whose sign the code does not share."""
    s = np.float32(0.0)
    for w in range(c.shape[1]):
        word = c[j, w]
        for b in range(64):
            v = m[i, w * 64 + b]
            if (v > 0) != (((word >> np.uint64(b)) & np.uint64(1)) == np.uint64(1)):
                s += abs(v)
    return s


#: The distance of each descriptor dtype (others: squared Euclidean).
_DISTANCE = {np.dtype(np.uint64): _hamming64, np.dtype(np.uint8): _hamming}


def dist(a, i, b, j):
    """Distance of rows ``a[i]`` and ``b[j]``, chosen by dtype: Hamming for uint8 rows, Hamming of
    uint64 words (binary descriptors viewed 8 bytes at a time), the margin distance of float rows
    to uint64 codes (:func:`_margin_distance`), squared Euclidean otherwise. Inside kernels numba
    makes the choice once, when it compiles the caller: so one module-level kernel per algorithm
    serves every metric and is cached on disk (numba does not reload closures made by a factory)."""
    if a.dtype != np.uint64 and b.dtype == np.uint64:
        return _margin_distance(a, i, b, j)
    return _DISTANCE.get(a.dtype, _sqdist)(a, i, b, j)


@overload(dist, jit_options={"fastmath": True})
def _dist_for(a, i, b, j):
    if as_dtype(a.dtype) != np.uint64 and as_dtype(b.dtype) == np.uint64:
        return lambda a, i, b, j: _margin_distance(a, i, b, j)
    fn = _DISTANCE.get(as_dtype(a.dtype), _sqdist)
    return lambda a, i, b, j: fn(a, i, b, j)


# --------------------------------------------------------------------------- tree descent

#: Rows per parallel work item of the beam descent (its scratch arrays are allocated per item).
_BLOCK = 64


@nb.njit(cache=True, parallel=True)
def descend(x, centres, first_child, n_children, word_of):
    """Word id of each row of ``x`` by greedy descent of the tree (b comparisons per level)."""
    out = np.empty(x.shape[0], dtype=np.int32)
    for i in nb.prange(x.shape[0]):
        node = 0
        while n_children[node] > 0:
            c0 = first_child[node]
            best = c0
            bd = dist(x, i, centres, c0)
            for c in range(c0 + 1, c0 + n_children[node]):
                d = dist(x, i, centres, c)
                if d < bd:
                    bd = d
                    best = c
            node = best
        out[i] = word_of[node]
    return out


@nb.njit(cache=True)
def _sqdist_dbow(a, i, b, j):
    """DBoW3's float distance: float32 squared differences summed in float64, truncated to an
    integer (its fast ``transform`` keeps the distance in a uint64)."""
    s = 0.0
    for t in range(a.shape[1]):
        d = np.float32(a[i, t] - b[j, t])
        s += np.float32(d * d)
    return np.floor(s)


@nb.njit(cache=True, parallel=True)
def descend_dbow(x, centres, first_child, n_children, word_of):
    """:func:`descend` with DBoW3's float distance (no fastmath: the sum in DBoW3's order)."""
    out = np.empty(x.shape[0], dtype=np.int32)
    for i in nb.prange(x.shape[0]):
        node = 0
        while n_children[node] > 0:
            c0 = first_child[node]
            best = c0
            bd = _sqdist_dbow(x, i, centres, c0)
            for c in range(c0 + 1, c0 + n_children[node]):
                d = _sqdist_dbow(x, i, centres, c)
                if d < bd:
                    bd = d
                    best = c
            node = best
        out[i] = word_of[node]
    return out


@nb.njit(cache=True)
def _keep_best(cand, cd, nc, beam, front, fd):
    """Move the ``beam`` nearest candidates (ties: lower node id) into ``front``; returns how many."""
    nf = min(beam, nc)
    for a in range(nf):
        best = a
        for b in range(a + 1, nc):
            if cd[b] < cd[best] or (cd[b] == cd[best] and cand[b] < cand[best]):
                best = b
        cand[a], cand[best] = cand[best], cand[a]
        cd[a], cd[best] = cd[best], cd[a]
        front[a] = cand[a]
        fd[a] = cd[a]
    return nf


@nb.njit(cache=True)
def _nearest_in_front(front, fd, nf, word_of):
    best = 0
    for f in range(1, nf):
        if fd[f] < fd[best] or (fd[f] == fd[best] and front[f] < front[best]):
            best = f
    return word_of[front[best]]


@nb.njit(cache=True, parallel=True)
def descend_beam(x, centres, first_child, n_children, word_of, beam, max_children):
    """Beam search down the tree: the ``beam`` nearest nodes of each level are expanded and the
    nearest leaf reached wins; ``beam=1`` is :func:`descend`."""
    out = np.empty(x.shape[0], dtype=np.int32)
    n_blocks = (x.shape[0] + _BLOCK - 1) // _BLOCK
    for blk in nb.prange(n_blocks):
        # scratch space once per block of rows, not per row
        front = np.zeros(beam, np.int64)
        fd = np.zeros(beam, np.float32)
        cand = np.empty(beam * max_children, np.int64)
        cd = np.empty(beam * max_children, np.float32)
        for i in range(blk * _BLOCK, min(x.shape[0], (blk + 1) * _BLOCK)):
            front[0] = 0
            fd[0] = 0.0
            nf = 1
            while True:
                nc = 0
                internal = False
                for f in range(nf):
                    node = front[f]
                    if n_children[node] == 0:
                        cand[nc] = node
                        cd[nc] = fd[f]
                        nc += 1
                        continue
                    internal = True
                    for c in range(first_child[node], first_child[node] + n_children[node]):
                        cand[nc] = c
                        cd[nc] = dist(x, i, centres, c)
                        nc += 1
                if not internal:
                    break
                nf = _keep_best(cand, cd, nc, beam, front, fd)
            out[i] = _nearest_in_front(front, fd, nf, word_of)
    return out


# --------------------------------------------------------------------------- matching


@nb.njit(cache=True, nogil=True)
def match(qd, qorder, qnode, dd, dorder, dnode, ratio):
    """Descriptor matching restricted to features that share a tree node (DBoW2's direct index),
    by squared distance for float rows (give ``ratio`` squared), Hamming for uint8 rows.

    ``qorder``/``dorder`` sort each side by node (``qnode``/``dnode``, given in that order).

    A pair (i, j) is kept when j is i's nearest feature of the same node, i is j's nearest,
    and the nearest is closer than ``ratio`` times the second nearest (Lowe's test, within the
    node). Returns query and database feature indices, by query node then query order.
    """
    nq, nd = len(qorder), len(dorder)
    best_q = np.full(nd, -1, np.int64)  # per database feature: nearest query feature
    best_qd = np.full(nd, np.inf, np.float32)
    cand = np.full(nq, -1, np.int64)  # per query feature: its ratio-tested nearest
    a = 0
    b = 0
    while a < nq and b < nd:
        if qnode[a] < dnode[b]:
            a += 1
            continue
        if qnode[a] > dnode[b]:
            b += 1
            continue
        node = qnode[a]
        a1 = a
        while a1 < nq and qnode[a1] == node:
            a1 += 1
        b1 = b
        while b1 < nd and dnode[b1] == node:
            b1 += 1
        for x in range(a, a1):
            i = qorder[x]
            d1 = np.float32(np.inf)
            d2 = np.float32(np.inf)
            j1 = -1
            for y in range(b, b1):
                j = dorder[y]
                d = np.float32(dist(qd, i, dd, j))
                if d < d1 or (d == d1 and j < j1):
                    d2 = d1
                    d1 = d
                    j1 = j
                elif d < d2:
                    d2 = d
                if d < best_qd[y] or (d == best_qd[y] and i < best_q[y]):
                    best_qd[y] = d
                    best_q[y] = i
            if j1 >= 0 and d1 < ratio * d2:
                cand[x] = j1
        a, b = a1, b1
    # mutual check: j's nearest query feature must be i
    pos = np.empty(nd, np.int64)
    for y in range(nd):
        pos[dorder[y]] = y
    n = 0
    qi = np.empty(nq, np.int64)
    di = np.empty(nq, np.int64)
    for x in range(nq):
        j = cand[x]
        if j >= 0 and best_q[pos[j]] == qorder[x]:
            qi[n] = qorder[x]
            di[n] = j
            n += 1
    return qi[:n], di[:n]


# --------------------------------------------------------------------------- k-means


@nb.njit(cache=True)
def _hamming2(a, i, b, j):
    h = _hamming(a, i, b, j)
    return h * h


#: The squared distance k-means++ seeds with, by dtype (others: squared Euclidean).
_DISTANCE2 = {np.dtype(np.uint8): _hamming2}


def dist2(a, i, b, j):
    """The squared distance k-means++ seeds with (see :func:`dist`): squared Euclidean for float
    rows, the square of the Hamming distance for uint8 rows."""
    return _DISTANCE2.get(a.dtype, _sqdist)(a, i, b, j)


@overload(dist2, jit_options={"fastmath": True})
def _dist2_for(a, i, b, j):
    fn = _DISTANCE2.get(as_dtype(a.dtype), _sqdist)
    return lambda a, i, b, j: fn(a, i, b, j)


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


# --------------------------------------------------------------------------- inverted file


@nb.njit(cache=True)
def build_csr(keys, ids, counts, n_keys):
    """Counting sort of postings by key; postings of a key keep their input order (and dtypes)."""
    offsets = np.zeros(n_keys + 1, dtype=np.int64)
    for p in range(keys.shape[0]):
        offsets[keys[p] + 1] += 1
    for k in range(n_keys):
        offsets[k + 1] += offsets[k]
    fill = offsets[:-1].copy()
    out_ids = np.empty_like(ids)
    out_counts = np.empty_like(counts)
    for p in range(keys.shape[0]):
        q = fill[keys[p]]
        out_ids[q] = ids[p]
        out_counts[q] = counts[p]
        fill[keys[p]] = q + 1
    return offsets, out_ids, out_counts


@nb.njit(cache=True)
def expand(offsets, ids, counts, base, n_words, chunk):
    """The postings of a chunked CSR block as flat ``(words int32, image ids int64, counts
    uint32)``, in storage order. Key ``k`` holds word ``k % n_words`` of images
    ``base + (k // n_words) * chunk + ids[p]``."""
    n = ids.shape[0]
    words = np.empty(n, np.int32)
    images = np.empty(n, np.int64)
    out_counts = np.empty(n, np.uint32)
    for k in range(offsets.shape[0] - 1):
        first = base + (k // n_words) * chunk
        for p in range(offsets[k], offsets[k + 1]):
            words[p] = k % n_words
            images[p] = first + ids[p]
            out_counts[p] = counts[p]
    return words, images, out_counts


@nb.njit(cache=True)
def accumulate_norms(offsets, ids, counts, base, n_words, chunk, word_factor, use_count, norm1, norm2):
    """Add each posting's weight ``f(count) * word_factor[w]`` to its image's L1 and L2 sums
    (postings in the chunked layout of :func:`expand`)."""
    for k in range(offsets.shape[0] - 1):
        g = word_factor[k % n_words]
        first = base + (k // n_words) * chunk
        for p in range(offsets[k], offsets[k + 1]):
            v = g * counts[p] if use_count else g
            j = first + ids[p]
            norm1[j] += v
            norm2[j] += v * v


@nb.njit(cache=True, fastmath=True, inline="always")
def _term(kind, q, d, le):
    """The score term of query weight ``q`` and database weight ``d`` (``le``: log of float32 eps)."""
    if kind == L1:
        return min(q, d)
    if kind in (L2, DOT):
        return q * d
    if kind == CHI2:
        return q * d / (q + d)
    if kind == KL:
        return q * (le - np.log(d))
    return np.sqrt(q * d)


@nb.njit(cache=True, fastmath=True, inline="never")
def _vote_range(kind, row, ids, counts, first, q, g, img_scale, use_count):
    # terms in float32 (mixing in the integer count would promote them to float64 and halve the
    # speed); ``row`` may be float64, so that sums do not depend on the order of the votes.
    # ``ids``/``counts`` are the range's slices: a loop from 0 compiles to faster code (30 % on
    # the scale benchmark) than one over ``range(p0, p1)`` of the whole arrays
    le = np.log(np.float32(np.finfo(np.float32).eps))
    for p in range(ids.shape[0]):
        j = first + nb.uint32(ids[p])  # unsigned: no negative-index wraparound check
        d = (g * np.float32(counts[p]) if use_count else g) * img_scale[j]
        row[j] += _term(kind, q, d, le)


def threads() -> int:
    """The threads numba's parallel kernels run on (``NUMBA_NUM_THREADS``, or set at run time)."""
    return nb.get_num_threads()


@nb.njit(cache=True)
def _lower_bound(ids, p0, p1, v):
    """The first position in ``ids[p0:p1]`` (ascending) holding ``v`` or more."""
    while p0 < p1:
        m = (p0 + p1) // 2
        if ids[m] < v:
            p0 = m + 1
        else:
            p1 = m
    return p0


@nb.njit(cache=True, parallel=True)
def vote(acc, starts, ends, firsts, qw, gw, ids, counts, img_scale, use_count, kind, parts, chunk, per_chunk):
    """Accumulate the per-word score terms of a query into ``acc (N,)``.

    Range ``i`` is the postings ``ids/counts[starts[i]:ends[i]]`` of one query word in one chunk
    (image ids ``firsts[i] + ids[p]``, ``ids`` ascending below ``chunk``), the ranges chunk by
    chunk, ``per_chunk`` of them each; a posting of image ``j`` has database weight
    ``d = f(count) * gw[i] * img_scale[j]`` and adds ``term(qw[i], d)`` to ``acc[j]``. The work
    is cut into ``parts`` that write to different images: with many chunks, part ``t`` takes the
    ``t``-th block of whole chunks; with few, the ``t``-th stretch of every chunk's ids (found by
    bisection in each range). Either way each image's votes are summed in range order, whatever
    the number of threads.
    """
    n_chunks = starts.shape[0] // per_chunk
    if n_chunks >= 2 * parts:
        for t in nb.prange(parts):
            for i in range(n_chunks * t // parts * per_chunk, n_chunks * (t + 1) // parts * per_chunk):
                if starts[i] < ends[i]:
                    _vote_range(kind, acc, ids[starts[i]:ends[i]], counts[starts[i]:ends[i]],
                                nb.uint32(firsts[i]), np.float32(qw[i]), np.float32(gw[i]), img_scale,
                                use_count)
        return
    for t in nb.prange(parts):
        lo = nb.uint16(chunk * t // parts)
        hi = chunk * (t + 1) // parts
        for i in range(starts.shape[0]):
            p0 = _lower_bound(ids, starts[i], ends[i], lo)
            p1 = ends[i] if t == parts - 1 else _lower_bound(ids, p0, ends[i], nb.uint16(hi))
            if p0 < p1:
                _vote_range(kind, acc, ids[p0:p1], counts[p0:p1], nb.uint32(firsts[i]),
                            np.float32(qw[i]), np.float32(gw[i]), img_scale, use_count)


@nb.njit(cache=True, nogil=True)
def vote_serial(acc, starts, ends, firsts, qw, gw, ids, counts, img_scale, use_count, kind):
    """:func:`vote` on the calling thread, range after range (each image's votes in the same
    order): for a query that reads few postings, where starting the parallel region costs more than the votes
    (and, on a busy machine, waits for a core)."""
    for i in range(starts.shape[0]):
        if starts[i] < ends[i]:
            _vote_range(kind, acc, ids[starts[i]:ends[i]], counts[starts[i]:ends[i]], nb.uint32(firsts[i]),
                        np.float32(qw[i]), np.float32(gw[i]), img_scale, use_count)


@nb.njit(cache=True, fastmath=True, inline="never")
def _vote_dense_row(kind, row, counts, q, g, img_scale, use_count):
    # slices from 0, no branch in the common scores: the loop compiles to SIMD code
    le = np.log(np.float32(np.finfo(np.float32).eps))
    for j in range(counts.shape[0]):
        c = np.float32(counts[j])
        d = (g * c if use_count else g * np.float32(c > 0)) * img_scale[j]
        if kind != KL or c > 0:  # an absent term adds 0 to every score but KL's log
            row[j] += _term(kind, q, d, le)


@nb.njit(cache=True, parallel=True)
def vote_dense(acc, rows, qw, gw, dense, first, img_scale, use_count, kind, parts):
    """Accumulate the votes of dense terms into ``acc (N,)``: term ``i`` has count
    ``dense[rows[i], k]`` (0: absent) in image ``first + k``. Part t takes the t-th stretch of
    the images, so every image's votes are summed in term order whatever the thread count."""
    span = dense.shape[1]
    for t in nb.prange(parts):
        lo = span * t // parts
        hi = span * (t + 1) // parts
        row = acc[first + lo: first + hi]
        scale = img_scale[first + lo: first + hi]
        for i in range(rows.shape[0]):
            _vote_dense_row(kind, row, dense[rows[i], lo:hi], np.float32(qw[i]), np.float32(gw[i]),
                            scale, use_count)


@nb.njit(cache=True, nogil=True)
def vote_dense_serial(acc, rows, qw, gw, dense, first, img_scale, use_count, kind):
    """:func:`vote_dense` on the calling thread (each image's votes in term order)."""
    span = dense.shape[1]
    row = acc[first: first + span]
    scale = img_scale[first: first + span]
    for i in range(rows.shape[0]):
        _vote_dense_row(kind, row, dense[rows[i]], np.float32(qw[i]), np.float32(gw[i]), scale, use_count)


@nb.njit(cache=True)
def top_k_small(scores, k):
    """Indices of the ``k`` highest finite scores, best first, ties to the lower index, in one
    scan keeping the best ``k`` in order (for small ``k``: an insertion costs ``k``). The scan's
    one test is ``score > the k-th best so far``, false for -inf and NaN: no branch to mispredict
    on the unmatched images."""
    best = np.empty(k, np.int64)
    n = 0
    thr = -np.inf
    for j in range(scores.shape[0]):
        v = scores[j]
        if v > thr and np.isfinite(v):
            pos = n if n < k else k - 1
            while pos > 0 and scores[best[pos - 1]] < v:
                if pos < k:
                    best[pos] = best[pos - 1]
                pos -= 1
            best[pos] = j
            if n < k:
                n += 1
            if n == k:
                thr = scores[best[k - 1]]
    return best[:n].copy()


@nb.njit(cache=True)
def expand_dense(words, dense, first):
    """The postings of dense terms as flat ``(words int32, image ids int64, counts uint32)``,
    by term then image."""
    n = 0
    for i in range(dense.shape[0]):
        for k in range(dense.shape[1]):
            if dense[i, k]:
                n += 1
    out_words = np.empty(n, np.int32)
    images = np.empty(n, np.int64)
    counts = np.empty(n, np.uint32)
    p = 0
    for i in range(dense.shape[0]):
        for k in range(dense.shape[1]):
            if dense[i, k]:
                out_words[p] = words[i]
                images[p] = first + k
                counts[p] = dense[i, k]
                p += 1
    return out_words, images, counts


@nb.njit(cache=True)
def accumulate_norms_dense(words, dense, first, word_factor, use_count, norm1, norm2):
    """:func:`accumulate_norms` for dense terms (layout of :func:`vote_dense`)."""
    for i in range(dense.shape[0]):
        g = word_factor[words[i]]
        for k in range(dense.shape[1]):
            c = dense[i, k]
            if c:
                v = g * c if use_count else g
                norm1[first + k] += v
                norm2[first + k] += v * v


# --------------------------------------------------------------------------- FAB-MAP


@nb.njit(cache=True)
def chow_liu_tree(both, count, total, a, root):
    """Parent of each binary variable in its Chow-Liu tree: the maximum spanning tree of pairwise
    mutual information, by Prim's algorithm from ``root`` (parent -1; ties: lowest index).

    ``both``: co-occurrence counts (n x n), ``count``: each variable's count, over ``total``
    samples (integers); every cell of a pair's 2 x 2 table is smoothed by ``a``. Weights are
    computed when Prim needs them, from a table of (c + a) log(c + a): MI(i, j) = H(i) + H(j) -
    H(i, j), and only the joint entropy depends on the pair, so no logarithm is taken in the loop
    and no n x n matrix is made."""
    n = len(count)
    m = int(total)
    norm = total + 4.0 * a
    clog = np.empty(m + 1)
    for c in range(m + 1):
        clog[c] = (c + a) * np.log(c + a)
    h = np.empty(n)  # H(i) of the smoothed marginals, minus the constant log(norm) terms
    for i in range(n):
        p1 = (count[i] + 2.0 * a) / norm
        h[i] = -(p1 * np.log(p1) + (1.0 - p1) * np.log(1.0 - p1))
    parent = np.full(n, -1, dtype=np.int64)
    best = np.full(n, -np.inf)
    done = np.zeros(n, dtype=np.bool_)
    best[root] = 0.0
    for _ in range(n):
        u, top = -1, -np.inf
        for v in range(n):
            if not done[v] and (u < 0 or best[v] > top):
                u, top = v, best[v]
        done[u] = True
        cu = int(count[u])
        for v in range(n):
            if not done[v]:
                c11 = int(both[u, v])
                cv = int(count[v])
                joint = clog[c11] + clog[cu - c11] + clog[cv - c11] + clog[m - cu - cv + c11]
                w = h[u] + h[v] + joint / norm - np.log(norm)
                if w > best[v]:
                    best[v] = w
                    parent[v] = u
    parent[root] = -1
    return parent


@nb.njit(cache=True, nogil=True)
def similarity_votes(p, r, log_scale, rotation, hypotheses, tol_sq, tol_rotation, tol_log_scale):
    """Philbin et al.'s hypotheses from single correspondences: for each match ``m`` of
    ``hypotheses``, the similarity it defines (scale ``exp(log_scale[m])``, ``rotation[m]``
    radians, ``p[m] -> r[m]``) and how many matches it maps within ``sqrt(tol_sq)`` pixels whose
    own rotation and log scale are within ``tol_rotation`` and ``tol_log_scale`` of its own.
    Two rotations are within ``t`` (at most pi) when the cosine of their difference is at least
    ``cos(t)``: no angle is wrapped in the inner loop, which has no branch (and reads the
    coordinates as four contiguous columns, which it vectorises: 4x the row-wise loop)."""
    n = p.shape[0]
    px, py = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    rx, ry = np.ascontiguousarray(r[:, 0]), np.ascontiguousarray(r[:, 1])
    out = np.zeros(len(hypotheses), np.int64)
    cr = np.cos(rotation)
    sr = np.sin(rotation)
    cos_tol = np.cos(min(tol_rotation, np.pi))
    for k in range(len(hypotheses)):
        m = hypotheses[k]
        s = np.exp(log_scale[m])
        c = s * cr[m]
        sn = s * sr[m]
        ox = r[m, 0] - (c * p[m, 0] - sn * p[m, 1])
        oy = r[m, 1] - (sn * p[m, 0] + c * p[m, 1])
        lm, cm, sm = log_scale[m], cr[m], sr[m]
        votes = 0
        for j in range(n):
            ex = c * px[j] - sn * py[j] + ox - rx[j]
            ey = sn * px[j] + c * py[j] + oy - ry[j]
            near = ex * ex + ey * ey <= tol_sq
            turned = cr[j] * cm + sr[j] * sm >= cos_tol
            scaled = abs(log_scale[j] - lm) <= tol_log_scale
            votes += near & turned & scaled
        out[k] = votes
    return out



@nb.njit(cache=True, nogil=True)
def best_similarity(p, r, log_scale, rotation, max_hypotheses, tol_sq, tol_rotation, tol_log_scale):
    """The best of up to ``max_hypotheses`` single-correspondence similarities (matches of known
    shape, i.e. finite ``log_scale`` and ``rotation``, evenly spread over them as
    ``np.linspace`` spreads them) by :func:`similarity_votes`, and its consensus: the matches it
    maps within ``sqrt(tol_sq)`` whose own rotation (wrapped difference) and log scale are within
    the tolerances of its own. Returns (consensus mask, the best match; -1 and every match when
    no shape is known)."""
    n = len(p)
    known = np.empty(n, np.int64)
    ls = np.empty(n)
    rot = np.empty(n)
    k = 0
    for i in range(n):  # unknown shapes never vote
        ok = np.isfinite(log_scale[i]) and np.isfinite(rotation[i])
        ls[i] = log_scale[i] if ok else 1e9
        rot[i] = rotation[i] if ok else 0.0
        if ok:
            known[k] = i
            k += 1
    if k == 0:
        return np.ones(n, np.bool_), -1
    count = min(k, max_hypotheses)
    step = (k - 1) / (count - 1) if count > 1 else 0.0
    hyps = np.empty(count, np.int64)
    h = 0
    for i in range(count):
        at = k - 1 if i == count - 1 and count > 1 else int(i * step)
        if h == 0 or known[at] != hyps[h - 1]:
            hyps[h] = known[at]
            h += 1
    votes = similarity_votes(p, r, ls, rot, hyps[:h], tol_sq, tol_rotation, tol_log_scale)
    m = hyps[np.argmax(votes)]
    sc, t = np.exp(log_scale[m]), rotation[m]
    c, sn = sc * np.cos(t), sc * np.sin(t)
    inl = np.zeros(n, np.bool_)
    for j in range(n):
        dx, dy = p[j, 0] - p[m, 0], p[j, 1] - p[m, 1]
        ex = c * dx - sn * dy + r[m, 0] - r[j, 0]
        ey = sn * dx + c * dy + r[m, 1] - r[j, 1]
        turn = (rotation[j] - t + np.pi) % (2 * np.pi) - np.pi
        inl[j] = ex * ex + ey * ey <= tol_sq and abs(turn) <= tol_rotation \
            and abs(log_scale[j] - log_scale[m]) <= tol_log_scale
    return inl, m


@nb.njit(cache=True, nogil=True, fastmath=True)
def project(x, m):
    """``x @ m.T`` (float32 rows) on the calling thread. NumPy's matrix product would run on
    OpenBLAS's threads, which then keep spinning for about 0.1 s and take the cores from the
    next stage: on 2 cores the verification after the Hamming embedding took 70 ms instead of 33
    (docs/tuning.md)."""
    out = np.empty((x.shape[0], m.shape[0]), np.float32)
    for i in range(x.shape[0]):
        for k in range(m.shape[0]):
            s = np.float32(0.0)
            for j in range(x.shape[1]):
                s += x[i, j] * m[k, j]
            out[i, k] = s
    return out


@nb.njit(cache=True, nogil=True)
def hamming_votes(qstart, qbits, drow, dbits, doffsets, weight, by_distance):
    """Hamming embedding votes of a query into images. The query's features are grouped by
    node row (``qbits[qstart[r]:qstart[r + 1]]`` are row r's); features ``doffsets[k]:doffsets[k
    + 1]`` of ``drow``/``dbits`` are image k's, in any order. Every pair of a query and an image
    feature in one row adds ``weight[row] * by_distance[h]`` (h: the Hamming distance of their
    64-bit signatures; ``by_distance`` holds 0 beyond the largest distance that matches).
    Returns the sum of each image (float64)."""
    out = np.zeros(len(doffsets) - 1, np.float64)
    for k in range(len(doffsets) - 1):
        total = 0.0
        for b in range(doffsets[k], doffsets[k + 1]):
            r = drow[b]
            s = 0.0
            for a in range(qstart[r], qstart[r + 1]):
                s += by_distance[_popcount64(qbits[a] ^ dbits[b])]
            total += weight[r] * s
        out[k] = total
    return out


@nb.njit(cache=True, nogil=True)
def hamming_twins(nodes, bits, by_distance):
    """For features sorted by node, each one's ``by_distance`` sum over the features of its node,
    itself included (float32)."""
    n = len(nodes)
    out = np.zeros(n, np.float32)
    i = 0
    while i < n:
        j = i
        while j < n and nodes[j] == nodes[i]:
            j += 1
        for a in range(i, j):
            s = 0.0
            for b in range(i, j):
                s += by_distance[_popcount64(bits[a] ^ bits[b])]
            out[a] = s
        i = j
    return out


# --------------------------------------------------------------------------- homographies


@nb.njit(cache=True, nogil=True)
def _normaliser(p, mask):
    """Hartley's similarity for the rows of ``p`` where ``mask``: centroid to 0, mean distance
    to sqrt(2); scale 0 when the points coincide."""
    cx = 0.0
    cy = 0.0
    n = 0
    for i in range(len(p)):
        if mask[i]:
            cx += p[i, 0]
            cy += p[i, 1]
            n += 1
    cx /= n
    cy /= n
    d = 0.0
    for i in range(len(p)):
        if mask[i]:
            d += np.sqrt((p[i, 0] - cx) ** 2 + (p[i, 1] - cy) ** 2)
    d /= n
    s = np.sqrt(2.0) / d if d > 1e-12 else 0.0
    return s, cx, cy


@nb.njit(cache=True, nogil=True)
def fit_homography(p, r, mask):
    """Least-squares homography mapping the rows of ``p`` to those of ``r`` where ``mask`` (at
    least 4): Hartley's normalised DLT, the smallest right singular vector of the 2n x 9 system,
    taken as the eigenvector of its 9 x 9 normal matrix (a tenth of a decomposition's cost; the
    normalisation keeps it well conditioned). Returns (h with h[2, 2] = 1, ok); not ok when the
    points are degenerate (coincident, collinear: a second null direction)."""
    h = np.zeros((3, 3))
    n = 0
    for i in range(len(p)):
        n += mask[i]
    if n < 4:
        return h, False
    sp, px, py = _normaliser(p, mask)
    sr, rx, ry = _normaliser(r, mask)
    if sp == 0.0 or sr == 0.0:
        return h, False
    ata = np.zeros((9, 9))  # the normal matrix of the 2n x 9 system, row pair by row pair
    row = np.zeros((2, 9))
    for i in range(len(p)):
        if not mask[i]:
            continue
        x, y = sp * (p[i, 0] - px), sp * (p[i, 1] - py)
        u, v = sr * (r[i, 0] - rx), sr * (r[i, 1] - ry)
        row[0, 0], row[0, 1], row[0, 2] = -x, -y, -1.0
        row[0, 6], row[0, 7], row[0, 8] = u * x, u * y, u
        row[1, 3], row[1, 4], row[1, 5] = -x, -y, -1.0
        row[1, 6], row[1, 7], row[1, 8] = v * x, v * y, v
        for s in range(2):
            for j in range(9):
                for k in range(j, 9):
                    ata[j, k] += row[s, j] * row[s, k]
    for j in range(9):
        for k in range(j):
            ata[j, k] = ata[k, j]
    w, vec = np.linalg.eigh(ata)  # ascending: the smallest singular value's vector first
    if w[1] <= 1e-14 * w[8]:
        return h, False
    hn = np.ascontiguousarray(vec[:, 0]).reshape(3, 3)
    # h = Tr^-1 hn Tp, with Tp = [[sp, 0, -sp px], [0, sp, -sp py], [0, 0, 1]]
    tp = np.array([[sp, 0.0, -sp * px], [0.0, sp, -sp * py], [0.0, 0.0, 1.0]])
    tri = np.array([[1.0 / sr, 0.0, rx], [0.0, 1.0 / sr, ry], [0.0, 0.0, 1.0]])
    h = tri @ hn @ tp
    if abs(h[2, 2]) <= 1e-12:
        return h, False
    return h / h[2, 2], True


@nb.njit(cache=True, nogil=True)
def _inverse3(m):
    """Inverse of a 3x3 matrix by its adjugate; ok False when it is singular."""
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    out = np.zeros((3, 3))
    if abs(det) < 1e-300:
        return out, False
    out[0, 0], out[1, 0], out[2, 0] = c00 / det, c01 / det, c02 / det
    out[0, 1] = (m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]) / det
    out[1, 1] = (m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]) / det
    out[2, 1] = (m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]) / det
    out[0, 2] = (m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]) / det
    out[1, 2] = (m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]) / det
    out[2, 2] = (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]) / det
    return out, True


@nb.njit(cache=True, nogil=True)
def _transfer_sq(h, x, y, tx, ty):
    u = h[0, 0] * x + h[0, 1] * y + h[0, 2]
    v = h[1, 0] * x + h[1, 1] * y + h[1, 2]
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    if abs(w) < 1e-12:
        w = 1e-12
    return (u / w - tx) ** 2 + (v / w - ty) ** 2


@nb.njit(cache=True, nogil=True)
def homography_check(h, p, r, log_scale, rotation, tol_rotation, tol_log_scale):
    """Per match: the squared 4-D distance to homography ``h`` (a quarter of the forward and
    backward squared transfer errors; inf backwards when ``h`` is singular), and whether its own
    rotation and log scale change (NaN: unknown, which agrees) are within ``tol_rotation`` and
    ``tol_log_scale`` of those ``h`` predicts at its query point (from its Jacobian)."""
    n = len(p)
    e2 = np.empty(n)
    ok = np.empty(n, np.bool_)
    hi, invertible = _inverse3(h)
    for i in range(n):
        x, y = np.float64(p[i, 0]), np.float64(p[i, 1])
        tx, ty = np.float64(r[i, 0]), np.float64(r[i, 1])
        back = _transfer_sq(hi, tx, ty, x, y) if invertible else np.inf
        e2[i] = (_transfer_sq(h, x, y, tx, ty) + back) / 4
        if not (np.isfinite(log_scale[i]) and np.isfinite(rotation[i])):
            ok[i] = True
            continue
        w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        if abs(w) < 1e-12:
            w = 1e-12
        u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
        v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
        j00 = (h[0, 0] - u * h[2, 0]) / w
        j01 = (h[0, 1] - u * h[2, 1]) / w
        j10 = (h[1, 0] - v * h[2, 0]) / w
        j11 = (h[1, 1] - v * h[2, 1]) / w
        ls = 0.5 * np.log(max(abs(j00 * j11 - j01 * j10), 1e-300))
        turn = rotation[i] - np.arctan2(j10 - j01, j00 + j11)
        turn = (turn + np.pi) % (2 * np.pi) - np.pi
        ok[i] = abs(turn) <= tol_rotation and abs(log_scale[i] - ls) <= tol_log_scale
    return e2, ok


@nb.njit(cache=True)
def sequence_paths(history, speeds):
    """Mean, over the ``n`` rows of ``history`` (newest first, one column per reference frame), of
    each straight path: ``out[a, j]`` follows speed ``speeds[a]`` back from reference frame ``j``,
    row ``k`` read at frame ``floor(j - speeds[a] * k + 0.5)``; steps outside the reference add 0."""
    n, r = history.shape
    out = np.zeros((len(speeds), r))
    for a in range(len(speeds)):
        v = speeds[a]
        for j in range(r):
            total = 0.0
            for k in range(n):
                i = int(np.floor(j - v * k + 0.5))
                if 0 <= i < r:
                    total += history[k, i]
            out[a, j] = total / n
    return out


@nb.njit(cache=True, fastmath=True)
def _margin_shifted(rq, i, off, t, c, j):
    """The margin distance (:func:`_margin_distance`) of a rotated descriptor ``rq[i]`` to code
    ``c[j]``, its margins taken around the code's own node centre ``off[t]`` (rotated)."""
    s = np.float32(0.0)
    for w in range(c.shape[1]):
        word = c[j, w]
        for b in range(64):
            v = rq[i, w * 64 + b] - off[t, w * 64 + b]
            if (v > 0) != (((word >> np.uint64(b)) & np.uint64(1)) == np.uint64(1)):
                s += abs(v)
    return s


def _guided_distance(qd, i, dd, j, rq, off, t, shifted):
    """The descriptor distance guided matching compares: :func:`_margin_shifted` around centre
    ``off[t]`` when ``shifted`` (codes ``dd``), else :func:`dist`."""
    if shifted:
        return _margin_shifted(rq, i, off, t, dd, j)
    return np.float32(dist(qd, i, dd, j))


@overload(_guided_distance, jit_options={"fastmath": True})
def _guided_distance_for(qd, i, dd, j, rq, off, t, shifted):
    if as_dtype(dd.dtype) == np.uint64:  # codes: around their own centres, or as :func:`dist` has it
        return lambda qd, i, dd, j, rq, off, t, shifted: (
            _margin_shifted(rq, i, off, t, dd, j) if shifted else np.float32(dist(qd, i, dd, j)))
    return lambda qd, i, dd, j, rq, off, t, shifted: np.float32(dist(qd, i, dd, j))


@nb.njit(cache=True, nogil=True)
def guided_match(proj, dxy, by_x, radius, qd, qnode, dd, dnode, same_node, ratio, rq, off, rows, shifted):
    """Matches guided by a model: query feature ``i`` (``proj[i]``, its position mapped into the
    candidate; NaN: none) is paired with the nearest by descriptor (:func:`dist`; with ``shifted``
    :func:`_margin_shifted` of the rotated ``rq`` to the codes ``dd``, feature ``j`` around centre
    ``off[rows[j]]``)
    of the candidate's features within ``radius`` of it (``dxy``; ``by_x`` orders them by x), of
    its own node when ``same_node``, if that is closer than ``ratio`` times the second nearest
    there (a lone one passes); each candidate feature keeps its nearest such query feature.
    Returns query and candidate feature indices, in query order."""
    nq, nd = proj.shape[0], by_x.shape[0]
    xs = np.empty(nd)
    for t in range(nd):
        xs[t] = dxy[by_x[t], 0]
    r2 = radius * radius
    pick = np.full(nq, -1, np.int64)
    pick_d = np.full(nq, np.inf, np.float32)
    for i in range(nq):
        px, py = proj[i, 0], proj[i, 1]
        if not (np.isfinite(px) and np.isfinite(py)):
            continue
        lo = np.searchsorted(xs, px - radius)
        best, second, arg = np.float32(np.inf), np.float32(np.inf), -1
        t = lo
        while t < nd and xs[t] <= px + radius:
            j = by_x[t]
            t += 1
            dx, dy = dxy[j, 0] - px, dxy[j, 1] - py
            if dx * dx + dy * dy > r2 or (same_node and qnode[i] != dnode[j]):
                continue
            e = _guided_distance(qd, i, dd, j, rq, off, rows[j], shifted)
            if e < best:
                second, best, arg = best, e, j
            elif e < second:
                second = e
        if arg >= 0 and (not np.isfinite(second) or best < ratio * second):
            pick[i], pick_d[i] = arg, best
    owner = np.full(dxy.shape[0], -1, np.int64)
    for i in range(nq):
        j = pick[i]
        if j >= 0 and (owner[j] < 0 or pick_d[i] < pick_d[owner[j]]):
            owner[j] = i
    n = 0
    for i in range(nq):
        if pick[i] >= 0 and owner[pick[i]] == i:
            n += 1
    qi, di = np.empty(n, np.int64), np.empty(n, np.int64)
    n = 0
    for i in range(nq):
        if pick[i] >= 0 and owner[pick[i]] == i:
            qi[n], di[n] = i, pick[i]
            n += 1
    return qi, di


@nb.njit(cache=True, nogil=True)
def _symmetric_cost(x, p, r, e):
    """Residuals ``e`` (4n: forward transfer into ``r``'s image, then backward into ``p``'s) of
    homography ``x`` (its 8 free entries, h[2, 2] = 1) and their sum of squares; inf when the
    model is singular or sends a point to infinity."""
    h = np.empty((3, 3))
    for k in range(8):
        h[k // 3, k % 3] = x[k]
    h[2, 2] = 1.0
    hi, ok = _inverse3(h)
    if not ok:
        return np.inf
    n, total = len(p), 0.0
    for i in range(n):
        for (m, a, b, at) in ((h, p, r, 0), (hi, r, p, 2 * n)):
            w = m[2, 0] * a[i, 0] + m[2, 1] * a[i, 1] + m[2, 2]
            if abs(w) < 1e-12:
                return np.inf
            ex = (m[0, 0] * a[i, 0] + m[0, 1] * a[i, 1] + m[0, 2]) / w - b[i, 0]
            ey = (m[1, 0] * a[i, 0] + m[1, 1] * a[i, 1] + m[1, 2]) / w - b[i, 1]
            e[at + 2 * i], e[at + 2 * i + 1] = ex, ey
            total += ex * ex + ey * ey
    return total


@nb.njit(cache=True, nogil=True)
def _solve(a, b):
    """``a x = b`` for a small square system, Gaussian elimination with partial pivoting; ok False
    when ``a`` is singular."""
    n = len(b)
    m, x = a.copy(), b.copy()
    for c in range(n):
        piv = c + np.argmax(np.abs(m[c:, c]))
        if abs(m[piv, c]) < 1e-300:
            return x, False
        for k in range(n):
            m[c, k], m[piv, k] = m[piv, k], m[c, k]
        x[c], x[piv] = x[piv], x[c]
        for rr in range(c + 1, n):
            f = m[rr, c] / m[c, c]
            for k in range(c, n):
                m[rr, k] -= f * m[c, k]
            x[rr] -= f * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for k in range(c + 1, n):
            s -= m[c, k] * x[k]
        x[c] = s / m[c, c]
    return x, True


@nb.njit(cache=True, nogil=True)
def symmetric_fit(h, p, r, iterations):
    """The homography minimising the symmetric transfer error of ``p -> r`` (forward in ``r``'s
    image plus backward in ``p``'s), by Levenberg-Marquardt from ``h`` over its 8 free entries
    (h[2, 2] = 1) with a forward-difference Jacobian, at most ``iterations`` steps, until a step
    lowers the cost by less than a millionth."""
    x = np.empty(8)
    for k in range(8):
        x[k] = h[k // 3, k % 3] / h[2, 2]
    n4 = 4 * len(p)
    e, trial = np.empty(n4), np.empty(n4)
    jac = np.empty((n4, 8))
    cost = _symmetric_cost(x, p, r, e)
    if not np.isfinite(cost):
        return h / h[2, 2]
    damping = 1e-3
    for _ in range(iterations):
        for k in range(8):
            step = 1e-6 * max(abs(x[k]), 1e-3)
            xk = x.copy()
            xk[k] += step
            if not np.isfinite(_symmetric_cost(xk, p, r, trial)):
                return _homography_of(x)
            for t in range(n4):
                jac[t, k] = (trial[t] - e[t]) / step
        a, g = jac.T @ jac, jac.T @ e
        improved = False
        while damping < 1e6:
            lhs = a.copy()
            for k in range(8):
                lhs[k, k] += damping * (a[k, k] + 1e-12)
            dx, ok = _solve(lhs, -g)
            if ok:
                new = _symmetric_cost(x + dx, p, r, trial)
                if new < cost:
                    settled = new > cost * (1 - 1e-6)  # a millionth less: converged
                    x, cost, damping, improved = x + dx, new, damping / 10, not settled
                    e[:] = trial
                    break
            damping *= 10
        if not improved:
            break
    return _homography_of(x)


@nb.njit(cache=True, nogil=True)
def _homography_of(x):
    h = np.empty((3, 3))
    for k in range(8):
        h[k // 3, k % 3] = x[k]
    h[2, 2] = 1.0
    return h
