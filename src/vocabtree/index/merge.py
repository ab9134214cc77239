"""Merging segments in bounded memory: the merged segment is written chunk of image ids by chunk.

Expanding every posting of every segment at once, as the first merge did (``merge`` in
tests/reference.py, kept as the reference), peaked at about 65 bytes a posting: a 1M-image shard
did not fit 24 GB. Here the same segment is made in two passes
over the inputs, each reading :data:`~vocabtree.config.MERGE_CHUNKS` chunks of
:data:`~vocabtree.index.postings.CHUNK` image ids at a time: the first counts what the output
holds (the live postings of each word, hence which words are stored dense, and the wide ones), the
second lays each chunk's postings out in place. The output arrays come from ``allocate`` — in a
database, files mapped in its data folder — so memory is bounded by the chunks in flight, not by
the index. The result equals the reference's array for array (tests/test_postings.py).
"""

from __future__ import annotations

import mmap
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from .. import kernels
from ..config import MERGE_CHUNKS
from .postings import CHUNK, DENSE_SHARE, Postings, Segment

#: Makes an output array: ``allocate(name, dtype, shape)``, zero-filled.
Allocate = Callable[[str, np.dtype, tuple[int, ...]], np.ndarray]


def in_memory(name: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """An output array in memory (for indexes that live in memory)."""
    return np.zeros(shape, dtype)


def merge_streamed(segments: list[Segment], alive: np.ndarray, n_words: int,
                   allocate: Allocate = in_memory, chunks: int = MERGE_CHUNKS) -> Segment:
    """One segment holding the postings of live images from ``segments`` (ascending id ranges),
    read and written ``chunks`` chunks of image ids at a time."""
    df, wide_total, lo, hi = _count(segments, alive, n_words, chunks)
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
    for c0 in range(0, n_chunks, chunks):
        first, last = base + c0 * CHUNK, base + min(c0 + chunks, n_chunks) * CHUNK
        (words, images, counts), big = _gathered(segments, alive, first, last, n_words)
        in_dense = row_of[words] >= 0
        if dense is not None:
            dense[row_of[words[in_dense]], images[in_dense] - base] = counts[in_dense]
        keep = ~in_dense
        narrow.append(words[keep], images[keep] - first, counts[keep], c0, n_words)
        if wide is not None:
            wide.append(big[0], big[1] - first, big[2], c0, n_words)
        release([*_arrays_of(segments), narrow.offsets, narrow.ids, narrow.counts,
                 *([] if wide is None else [wide.offsets, wide.ids, wide.counts]),
                 *([] if dense is None else [dense])])
    return Segment(base, narrow.offsets, narrow.ids, narrow.counts,
                   None if wide is None else Segment(base, wide.offsets, wide.ids, wide.counts),
                   dense_words if dense is not None else None, dense)


class _Csr:
    """A chunked CSR block filled chunk after chunk, in id order."""

    def __init__(self, allocate: Allocate, prefix: str, n_keys: int, n: int, count_dtype) -> None:
        self.offsets = allocate(f"{prefix}offsets", np.dtype(np.int64), (n_keys + 1,))
        self.ids = allocate(f"{prefix}ids", np.dtype(np.uint16), (n,))
        self.counts = allocate(f"{prefix}counts", np.dtype(count_dtype), (n,))
        self.pos = 0

    def append(self, words: np.ndarray, rel: np.ndarray, counts: np.ndarray, c0: int, n_words: int) -> None:
        """The postings of the chunks from ``c0`` (``rel``: ids from the first one's start)."""
        keys = (rel // CHUNK) * n_words + words.astype(np.int64)
        n_keys = (int(rel.max()) // CHUNK + 1) * n_words if len(rel) else 0
        off, ids, counts = kernels.build_csr(keys, (rel % CHUNK).astype(np.uint16),
                                             counts.astype(self.counts.dtype), n_keys)
        start = c0 * n_words
        self.offsets[start: start + n_keys + 1] = self.pos + off
        self.offsets[start + n_keys + 1:] = self.pos + len(ids)
        self.ids[self.pos: self.pos + len(ids)] = ids
        self.counts[self.pos: self.pos + len(ids)] = counts
        self.pos += len(ids)


def _count(segments: list[Segment], alive: np.ndarray, n_words: int,
           chunks: int) -> tuple[np.ndarray, int, int, int]:
    """Live narrow (and dense) postings of each word, live wide postings, and the first and last
    live id that has a posting (-1 when none has)."""
    df = np.zeros(n_words, np.int64)
    wide, lo, hi = 0, np.iinfo(np.int64).max, -1
    for s in segments:
        for first, last in _ranges(s, n_words, chunks):
            (words, images, _), big = _gathered([s], alive, first, last, n_words)
            release(_arrays_of([s]))
            df += np.bincount(words, minlength=n_words)
            wide += len(big[0])
            for ids in (images, big[1]):
                if len(ids):
                    lo, hi = min(lo, int(ids.min())), max(hi, int(ids.max()))
    return df, wide, lo, hi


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


def _ranges(s: Segment, n_words: int, chunks: int) -> Iterator[tuple[int, int]]:
    """The id ranges of ``chunks`` of ``s``'s chunks at a time."""
    n = s.n_chunks(n_words)
    for c in range(0, n, chunks):
        yield s.base + c * CHUNK, s.base + min(c + chunks, n) * CHUNK


def _gathered(segments: list[Segment], alive: np.ndarray, first: int, last: int,
              n_words: int) -> tuple[Postings, Postings]:
    """The live postings of ids ``first <= id < last``: narrow and dense ones, each word's ids
    ascending, and the wide ones apart."""
    main: list[Postings] = []
    wide: list[Postings] = []
    for s in segments:
        end = s.base + s.n_chunks(n_words) * CHUNK
        if end <= first or s.base >= last:
            continue
        main.append(s.block_postings(first, last, n_words))
        main.append(s.dense_postings(first, last))
        if s.wide is not None:
            wide.append(s.wide.block_postings(first, last, n_words))
    return _live(main, alive), _live(wide, alive)


def _live(parts: list[Postings], alive: np.ndarray) -> Postings:
    if not parts:
        return np.empty(0, np.int32), np.empty(0, np.int64), np.empty(0, np.uint32)
    words, images, counts = (np.concatenate([p[i] for p in parts]) for i in range(3))
    keep = alive[images]
    return words[keep], images[keep], counts[keep]
