"""Segment merging's kernels: a segment's live postings counted, then laid out in place in the
merged segment's chunked CSR and dense rows (:mod:`vocabtree.index.merge`), each posting read
where it lies (no expansion into flat arrays).

A block is a chunked CSR (key ``c * n_words + w`` holds word w of ids ``base + c * chunk +
ids[p]``) with, for a narrow block, its dense rows (``dense[i, k]``: the count of word
``dense_words[i]`` in image ``base + k``). The NumPy twin of the whole merge is ``merge`` in
``tests/reference.py``; tests/test_postings.py compares the merged arrays."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def live_counts(base, offsets, ids, n_words, chunk, dense_words, dense, alive, df, c0, c1):
    """Add each word's postings of live images in chunks ``c0 <= c < c1`` of a block (and its
    dense rows' columns there) to ``df``; returns how many there are, and the first and last live
    id holding one (-1, -1: none)."""
    n, lo, hi = 0, -1, -1
    for c in range(c0, min(c1, (offsets.shape[0] - 1) // n_words)):
        start = base + c * chunk
        for w in range(n_words):
            k = c * n_words + w
            for p in range(offsets[k], offsets[k + 1]):
                j = start + np.int64(ids[p])
                if alive[j]:
                    df[w] += 1
                    n += 1
                    lo = j if lo < 0 or j < lo else lo
                    hi = j if j > hi else hi
    for i in range(dense.shape[0]):
        w = dense_words[i]
        for col in range(c0 * chunk, min(c1 * chunk, dense.shape[1])):
            j = base + col
            if dense[i, col] != 0 and alive[j]:
                df[w] += 1
                n += 1
                lo = j if lo < 0 or j < lo else lo
                hi = j if j > hi else hi
    return n, lo, hi


@nb.njit(cache=True, nogil=True, inline="always")
def _emit(fill, key, rel, count, cursor, out_ids, out_counts):
    if fill:
        q = cursor[key]
        out_ids[q] = rel
        out_counts[q] = count
        cursor[key] = q + 1
    else:
        cursor[key] += 1


@nb.njit(cache=True, nogil=True, inline="always")
def _laid(fill, base, offsets, ids, counts, n_words, shift, dense_words, dense, alive, first, last,
          out_base, row_of, cursor, k0, out_ids, out_counts, out_dense):
    """A block's postings of live images with ids ``first <= id < last`` in the merged segment
    (ids from ``out_base``, chunks of ``1 << shift`` ids). A word with a merged dense row
    (``row_of[w] >= 0``) writes its counts there (when ``fill``); the block's own dense rows of
    such words are not read (they are copied whole). Any other posting goes to its merged key:
    counted in ``cursor[key - k0]`` or, with ``fill``, written at that position, which then
    moves on. Blocks given in ascending id order, each key's postings come out in ascending ids."""
    chunk = np.int64(1) << shift
    mask = chunk - 1
    n_chunks = (offsets.shape[0] - 1) // n_words
    c0 = max(0, (first - base) >> shift)
    c1 = min(n_chunks, (last - base + chunk - 1) >> shift)
    for c in range(c0, c1):
        start = base + (np.int64(c) << shift)
        for w in range(n_words):
            k = c * n_words + w
            r = row_of[w]
            if r >= 0 and not fill:
                continue
            for p in range(offsets[k], offsets[k + 1]):
                j = start + np.int64(ids[p])
                if j < first or j >= last or not alive[j]:
                    continue
                rel = j - out_base
                if r >= 0:
                    out_dense[r, rel] = counts[p]
                else:
                    _emit(fill, ((rel >> shift) * n_words + w) - k0, rel & mask, counts[p], cursor, out_ids,
                          out_counts)
    a = max(first - base, 0)
    b = min(last - base, dense.shape[1])
    for i in range(dense.shape[0]):
        w = dense_words[i]
        if row_of[w] >= 0:
            continue
        for col in range(a, b):
            v = dense[i, col]
            if v != 0 and alive[base + col]:
                rel = base + col - out_base
                _emit(fill, ((rel >> shift) * n_words + w) - k0, rel & mask, v, cursor, out_ids, out_counts)


@nb.njit(cache=True, nogil=True)
def key_counts(base, offsets, ids, counts, dense_words, dense, n_words, shift, alive, first, last,
               out_base, row_of, cursor, k0):
    """:func:`lay_out`'s first pass: each merged key's postings from a block, added to
    ``cursor[key - k0]`` (``fill`` a constant in each kernel: a flag read at run time made the
    loop 20 times slower)."""
    _laid(False, base, offsets, ids, counts, n_words, shift, dense_words, dense, alive, first, last,
          out_base, row_of, cursor, k0, np.empty_like(ids[:0]), np.empty_like(counts[:0]),
          np.zeros((0, 0), np.uint8))  # written by no posting: the inputs may be read-only maps


@nb.njit(cache=True, nogil=True)
def lay_out(base, offsets, ids, counts, dense_words, dense, n_words, shift, alive, first, last,
            out_base, row_of, cursor, k0, out_ids, out_counts, out_dense):
    """Write a block's postings in the merged segment, each at ``cursor[key - k0]`` (set by
    :func:`key_counts`), which then moves on (:func:`_laid`)."""
    _laid(True, base, offsets, ids, counts, n_words, shift, dense_words, dense, alive, first, last,
          out_base, row_of, cursor, k0, out_ids, out_counts, out_dense)
