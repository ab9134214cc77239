"""Merging segments in bounded memory: the merged segment is written chunk of image ids by chunk.

Expanding every posting of every segment at once, as the first merge did (``merge`` in
tests/reference.py, kept as the reference), peaked at about 65 bytes a posting: a 1M-image shard
did not fit 24 GB. Here the same segment is made where it lies, :data:`~vocabtree.config.MERGE_CHUNKS`
chunks of :data:`~vocabtree.index.postings.CHUNK` image ids at a time. A first pass counts what the
output holds (the live postings of each word, hence which words are stored dense, and the wide
ones: :func:`kernels.live_counts`). Then, chunk by chunk, the dense rows that stay dense are
copied whole, and every other posting is read once to count each key and once more to
write it in place (:func:`kernels.lay_out`): no posting is expanded into flat arrays (16 bytes
each, the earlier merge's cost: 5.9 s for a 10,000-frame loop detector's 26 million postings).
The output arrays come from ``allocate`` — in a database, files mapped in its data folder — so
memory is bounded by the chunks in flight, not by the index. The result equals the reference's
array for array (tests/test_postings.py).
"""

from __future__ import annotations

import mmap
from collections.abc import Callable, Iterable

import numpy as np

from .. import kernels
from ..config import MERGE_CHUNKS
from .postings import CHUNK, DENSE_SHARE, Segment

#: Makes an output array: ``allocate(name, dtype, shape)``, zero-filled.
Allocate = Callable[[str, np.dtype, tuple[int, ...]], np.ndarray]


def in_memory(name: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """An output array in memory (for indexes that live in memory)."""
    return np.zeros(shape, dtype)


def merge_streamed(segments: list[Segment], alive: np.ndarray, n_words: int,
                   allocate: Allocate = in_memory, chunks: int = MERGE_CHUNKS) -> Segment:
    """One segment holding the postings of live images from ``segments`` (ascending id ranges),
    written ``chunks`` chunks of image ids at a time."""
    live = _read_only(alive)
    df, wide_total, lo, hi = _count(segments, live, n_words, chunks)
    base = lo if hi >= lo else 0
    span = hi - lo + 1 if hi >= lo else 0
    n_chunks = max(1, (span - 1) // CHUNK + 1)
    dense_words = np.nonzero(df * DENSE_SHARE >= max(span, 1))[0].astype(np.int32)
    row_of = np.full(n_words, -1, np.int64)
    row_of[dense_words] = np.arange(len(dense_words))
    narrow_total = int(df.sum() - df[dense_words].sum())
    narrow = _Csr(allocate, "", n_chunks * n_words, narrow_total, np.uint8)
    wide = _Csr(allocate, "wide_", n_chunks * n_words, wide_total, np.uint32) if wide_total else None
    dense = allocate("dense", np.dtype(np.uint8), (len(dense_words), span)) if len(dense_words) else None
    out_dense = dense if dense is not None else _NO_DENSE
    jobs = [(narrow, [_inputs(s, s.dense_words, s.dense) for s in segments], _read_only(row_of))]
    if wide is not None:
        jobs.append((wide, [_inputs(s.wide, None, None) for s in segments if s.wide is not None],
                     _read_only(np.full(n_words, -1, np.int64))))
    for c0 in range(0, n_chunks, chunks):
        c1 = min(c0 + chunks, n_chunks)
        first, last = base + c0 * CHUNK, base + c1 * CHUNK
        if dense is not None:
            _copy_dense_rows(segments, alive, first, last, row_of, dense, base)
        for csr, blocks, rows in jobs:
            csr.lay_out(blocks, live, (c0, c1), base, rows, out_dense, n_words)
        release([*_arrays_of(segments), narrow.offsets, narrow.ids, narrow.counts,
                 *([] if wide is None else [wide.offsets, wide.ids, wide.counts]),
                 *([] if dense is None else [dense])])
    return Segment(base, narrow.offsets, narrow.ids, narrow.counts,
                   None if wide is None else Segment(base, wide.offsets, wide.ids, wide.counts),
                   dense_words if dense is not None else None, dense)


def _read_only(a: np.ndarray) -> np.ndarray:
    """A read-only view of ``a``: the merge kernels are given their inputs so whether they come
    from memory or from mapped files, compiled once (numba types read-only arrays apart)."""
    v = np.asarray(a).view()
    v.flags.writeable = False
    return v


#: What a block without dense rows passes for them.
_NO_DENSE = _read_only(np.zeros((0, 0), np.uint8))
_NO_WORDS = _read_only(np.zeros(0, np.int32))


class _Csr:
    """A chunked CSR block filled chunk after chunk, in id order."""

    def __init__(self, allocate: Allocate, prefix: str, n_keys: int, n: int, count_dtype) -> None:
        self.offsets = allocate(f"{prefix}offsets", np.dtype(np.int64), (n_keys + 1,))
        self.ids = allocate(f"{prefix}ids", np.dtype(np.uint16), (n,))
        self.counts = allocate(f"{prefix}counts", np.dtype(count_dtype), (n,))

    def lay_out(self, blocks: list[tuple[Segment, _Arrays]], live: np.ndarray,
                chunk_range: tuple[int, int], base: int, row_of: np.ndarray, dense: np.ndarray,
                n_words: int) -> None:
        """The postings of the merged chunks ``chunk_range`` from ``blocks`` (:func:`_inputs`;
        ``live``, ``row_of`` read-only too): counted a key each, the offsets set, then written
        in place (:func:`kernels.lay_out`)."""
        c0, c1 = chunk_range
        k0, k1 = c0 * n_words, c1 * n_words
        first, last = base + c0 * CHUNK, base + c1 * CHUNK
        cursor = np.zeros(k1 - k0, np.int64)
        shift = CHUNK.bit_length() - 1  # CHUNK is a power of two: the ids inside a chunk are its low bits
        for b, arrays in blocks:
            kernels.key_counts(b.base, *arrays, n_words, shift, live, first, last, base, row_of,
                               cursor, k0)
        # each key's postings start where the ones before it end
        self.offsets[k0 + 1: k1 + 1] = self.offsets[k0] + np.cumsum(cursor)
        cursor = np.array(self.offsets[k0:k1], np.int64)
        for b, arrays in blocks:
            kernels.lay_out(b.base, *arrays, n_words, shift, live, first, last, base, row_of, cursor,
                            k0, self.ids, self.counts, dense)


#: A block's arrays as the merge kernels take them: offsets, ids, counts, dense words, dense rows.
_Arrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _inputs(b: Segment, words: np.ndarray | None, rows: np.ndarray | None) -> tuple[Segment, _Arrays]:
    """A block and its arrays, read-only (:data:`_Arrays`)."""
    return b, (_read_only(b.offsets), _read_only(b.ids), _read_only(b.counts),
               _NO_WORDS if words is None else _read_only(words),
               _NO_DENSE if rows is None else _read_only(rows))


def _count(segments: list[Segment], live: np.ndarray, n_words: int,
           chunks: int) -> tuple[np.ndarray, int, int, int]:
    """Live narrow (and dense) postings of each word, live wide postings, and the first and last
    live id that has a posting (-1 when none has), read ``chunks`` chunks of a segment at a time
    (their pages released once read; ``live`` read-only)."""
    df = np.zeros(n_words, np.int64)
    spare = np.zeros(n_words, np.int64)  # the wide postings' words (not what decides dense rows)
    wide, lo, hi = 0, np.iinfo(np.int64).max, -1
    for s in segments:
        parts = [(_inputs(s, s.dense_words, s.dense), df)]
        if s.wide is not None:
            parts.append((_inputs(s.wide, None, None), spare))
        for c0 in range(0, s.n_chunks(n_words), chunks):
            for (b, (offsets, ids, _, words, rows)), into in parts:
                n, first, last = kernels.live_counts(b.base, offsets, ids, n_words, CHUNK, words, rows,
                                                     live, into, c0, c0 + chunks)
                wide += n if into is spare else 0
                if n:
                    lo, hi = min(lo, first), max(hi, last)
            release(_arrays_of([s]))
    return df, wide, lo, hi


def _copy_dense_rows(segments: list[Segment], alive: np.ndarray, first: int, last: int,
                     row_of: np.ndarray, dense: np.ndarray, base: int) -> None:
    """Copy the dense rows of the segments' words that stay dense, ids ``first <= id < last``,
    into the merged ``dense`` as they lie (dead images' columns zero)."""
    for s in segments:
        if s.dense is None or s.dense_words is None:
            continue
        a, b = max(first, s.base), min(last, s.base + s.dense.shape[1], base + dense.shape[1])
        keep = np.flatnonzero(row_of[s.dense_words] >= 0)
        if b <= a or not len(keep):
            continue
        block = s.dense[keep, a - s.base: b - s.base]
        live = alive[a:b]
        dense[row_of[s.dense_words[keep]], a - base: b - base] = block if live.all() else block * live


def release(arrays: Iterable[np.ndarray]) -> None:
    """Hand back the pages of the memory-mapped ones among ``arrays`` (``madvise(MADV_DONTNEED)``:
    their data stays in the file and the page cache), so that what a merge has read or written is
    not kept resident by this process; arrays in memory are left alone."""
    seen: set[int] = set()
    for a in arrays:
        m: object = a
        while m is not None and not isinstance(m, mmap.mmap):
            m = getattr(m, "base", None) if not isinstance(m, memoryview) else m.obj
        if isinstance(m, mmap.mmap) and id(m) not in seen:
            seen.add(id(m))
            m.madvise(mmap.MADV_DONTNEED)


def _arrays_of(segments: list[Segment]) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for s in segments:
        for b in s.blocks():
            out += [b.offsets, b.ids, b.counts]
        if s.dense is not None:
            out.append(s.dense)
    return out
