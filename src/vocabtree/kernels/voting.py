"""The inverted file's kernels: postings in CSR form, image norms, the vote of a query's terms
into one cell per image for each of the six scores (sparse postings and dense blocks), and the
best k of a score row.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np

# Score kinds understood by :func:`vote` (see :mod:`vocabtree.index.scores` for the formulas).
L1, L2, CHI2, KL, BHATTACHARYYA, DOT = 0, 1, 2, 3, 4, 5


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

