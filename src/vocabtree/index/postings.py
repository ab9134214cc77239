"""Postings in immutable segments: for each index term, the images it occurs in and how often.

A segment covers the image ids from ``base`` and stores each term's postings in one of three
forms, each read by the vote kernels as it lies (no decoding step):

- **narrow** (most terms): the ids are cut into chunks of :data:`CHUNK` consecutive ids; a CSR over
  keys ``chunk * V + word`` (``offsets (C*V+1) int64``) holds 16-bit ids inside the chunk and
  8-bit counts, 3 bytes a posting, ids ascending within a key;
- **dense** (the terms found in at least 1/:data:`DENSE_SHARE` of the segment's images): one row
  of 8-bit counts per term, one column per image (0: absent). The long lists of frequent terms
  are most of what a query reads; as rows they are voted by SIMD loops, and take no more bytes;
- **wide**: postings whose count exceeds :data:`NARROW_MAX` (a word repeated that often in one
  image is rare), in the narrow layout with 32-bit counts.

Adding images appends a segment; segments are merged (dropping removed images) when there are too
many.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .. import kernels

#: Image ids a chunk spans: ids inside a chunk fit 16 bits.
CHUNK = 1 << 16
#: The largest count a narrow or dense posting holds.
NARROW_MAX = 255
#: A term is stored dense when at least one in this many of the segment's images holds it: its row
#: then takes at most this many bytes a posting (3 in the narrow form), and is voted far faster.
DENSE_SHARE = 8

#: Flat postings: (words, image ids, counts).
Postings = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Segment:
    """One block of postings: key ``c * V + w`` holds word w of images ``base + c * CHUNK + ids``,
    at ``ids/counts[offsets[key]:offsets[key + 1]]``; ``dense[i, k]`` is the count of word
    ``dense_words[i]`` in image ``base + k``; ``wide`` holds the postings whose count exceeds
    :data:`NARROW_MAX` (``None`` when there are none)."""

    base: int
    offsets: np.ndarray
    ids: np.ndarray
    counts: np.ndarray
    wide: Segment | None = None
    dense_words: np.ndarray | None = None
    dense: np.ndarray | None = None

    @cached_property
    def n_postings(self) -> int:
        dense = int(np.count_nonzero(self.dense)) if self.dense is not None else 0
        return int(len(self.ids)) + dense + (self.wide.n_postings if self.wide is not None else 0)

    def n_chunks(self, n_words: int) -> int:
        return (len(self.offsets) - 1) // n_words

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays a segment file stores (:meth:`from_arrays` reads them back)."""
        out = {"base": np.array([self.base], np.int64), "offsets": self.offsets, "ids": self.ids,
               "counts": self.counts}
        if self.wide is not None:
            out |= {f"wide_{k}": v for k, v in self.wide.arrays().items() if k != "base"}
        if self.dense is not None and self.dense_words is not None:
            out |= {"dense_words": self.dense_words, "dense": self.dense}
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], n_words: int) -> Segment:
        """The segment stored as ``a``; raises ``ValueError`` naming what does not fit.

        Segments written before the chunked layout (``ids`` int32, ``counts`` uint16, one key per
        word) are converted on reading."""
        if "offsets" not in a or "ids" not in a or "counts" not in a:
            raise ValueError("postings segment lacks its arrays")
        if "base" not in a:  # the earlier layout
            if len(a["offsets"]) != n_words + 1:
                raise ValueError("index does not match its vocabulary")
            words = np.repeat(np.arange(n_words, dtype=np.int32), np.diff(a["offsets"]))
            return cls.from_postings(words, np.asarray(a["ids"], np.int64), np.asarray(a["counts"]),
                                     n_words)
        base = int(a["base"][0])
        narrow = cls._checked(base, a["offsets"], a["ids"], a["counts"], n_words)
        wide = None
        if "wide_offsets" in a:
            wide = cls._checked(base, a["wide_offsets"], a["wide_ids"], a["wide_counts"], n_words)
        dense_words = dense = None
        if "dense" in a:
            dense_words, dense = a["dense_words"], a["dense"]
            if dense.ndim != 2 or len(dense_words) != len(dense) or (
                    len(dense_words) and not 0 <= dense_words.min() <= dense_words.max() < n_words):
                raise ValueError("damaged postings segment")
        return cls(base, narrow.offsets, narrow.ids, narrow.counts, wide, dense_words, dense)

    @classmethod
    def _checked(cls, base, offsets, ids, counts, n_words) -> Segment:
        if (len(offsets) - 1) % n_words or len(offsets) < n_words + 1:
            raise ValueError("index does not match its vocabulary")
        if len(ids) != len(counts) or int(offsets[-1]) != len(ids):
            raise ValueError("damaged postings segment")
        return cls(base, offsets, ids, counts)

    # ------------------------------------------------------------------ construction

    @classmethod
    def _csr(cls, base: int, words, rel, counts, n_chunks: int, n_words: int, dtype) -> Segment:
        keys = (rel // CHUNK) * n_words + words.astype(np.int64)
        return cls(base, *kernels.build_csr(keys, (rel % CHUNK).astype(np.uint16),
                                            counts.astype(dtype), n_chunks * n_words))

    @classmethod
    def from_postings(cls, words: np.ndarray, images: np.ndarray, counts: np.ndarray,
                      n_words: int, base: int | None = None) -> Segment:
        """Segment of the postings ``(word, image id, count)``, image ids ascending per word."""
        words = np.asarray(words, np.int32)
        images = np.asarray(images, np.int64)
        counts = np.asarray(counts)
        if base is None:
            base = int(images.min()) if len(images) else 0
        rel = images - base
        span = int(rel.max()) + 1 if len(rel) else 0
        n_chunks = max(1, (span - 1) // CHUNK + 1)
        big = counts > NARROW_MAX
        narrow = ~big
        df = np.bincount(words[narrow], minlength=n_words)
        dense_words = np.nonzero(df * DENSE_SHARE >= max(span, 1))[0].astype(np.int32)
        dense = None
        if len(dense_words):
            row_of = np.full(n_words, -1, np.int64)
            row_of[dense_words] = np.arange(len(dense_words))
            in_dense = narrow & (row_of[words] >= 0)
            dense = np.zeros((len(dense_words), span), np.uint8)
            dense[row_of[words[in_dense]], rel[in_dense]] = counts[in_dense]
            narrow &= ~in_dense
        seg = cls._csr(base, words[narrow], rel[narrow], counts[narrow], n_chunks, n_words, np.uint8)
        wide = None
        if big.any():
            wide = cls._csr(base, words[big], rel[big], counts[big], n_chunks, n_words, np.uint32)
        return cls(base, seg.offsets, seg.ids, seg.counts, wide,
                   dense_words if dense is not None else None, dense)

    @classmethod
    def build(cls, bows: list[tuple[np.ndarray, np.ndarray]], first_id: int, n_words: int) -> Segment:
        """Segment of images ``first_id, first_id + 1, ...`` with bags ``(words, counts)``."""
        if bows:
            words = np.concatenate([w for w, _ in bows]).astype(np.int32, copy=False)
            counts = np.concatenate([c for _, c in bows])
            lens = np.array([len(w) for w, _ in bows])
            images = np.repeat(np.arange(first_id, first_id + len(bows), dtype=np.int64), lens)
        else:
            words, images = np.empty(0, np.int32), np.empty(0, np.int64)
            counts = np.empty(0, dtype=np.uint32)
        return cls.from_postings(words, images, counts, n_words, base=first_id)

    # ------------------------------------------------------------------ reading

    def blocks(self) -> list[Segment]:
        """The narrow block and, when there is one, the wide block (dense terms apart)."""
        return [self] if self.wide is None else [self, self.wide]

    def expand(self, n_words: int) -> Postings:
        """This block's CSR postings as flat ``(words, image ids, counts)`` in storage order."""
        return kernels.expand(self.offsets, self.ids, self.counts, self.base, n_words, CHUNK)

    def expand_dense(self) -> Postings:
        """The dense terms' postings as flat ``(words, image ids, counts)``, by term then image."""
        if self.dense is None:
            return np.empty(0, np.int32), np.empty(0, np.int64), np.empty(0, np.uint32)
        return kernels.expand_dense(self.dense_words, self.dense, self.base)

    def block_postings(self, first: int, last: int, n_words: int) -> Postings:
        """This CSR block's postings of ids ``first <= id < last`` (only its chunks there are
        read), each word's ids ascending within a chunk."""
        c0 = max(0, (first - self.base) // CHUNK)
        c1 = min(self.n_chunks(n_words), -(-(last - self.base) // CHUNK))
        if c1 <= c0:
            return _no_postings()
        off = np.asarray(self.offsets[c0 * n_words: c1 * n_words + 1])
        lo, hi = int(off[0]), int(off[-1])
        words, images, counts = kernels.expand(off - lo, self.ids[lo:hi], self.counts[lo:hi],
                                               self.base + c0 * CHUNK, n_words, CHUNK)
        keep = (images >= first) & (images < last)
        return words[keep], images[keep], counts[keep]

    def dense_postings(self, first: int, last: int) -> Postings:
        """The dense rows' postings of ids ``first <= id < last``, by word then id."""
        if self.dense is None or self.dense_words is None:
            return _no_postings()
        a, b = max(first - self.base, 0), min(last - self.base, self.dense.shape[1])
        if b <= a:
            return _no_postings()
        rows, cols = np.nonzero(self.dense[:, a:b])
        return (self.dense_words[rows].astype(np.int32), (self.base + a + cols).astype(np.int64),
                self.dense[rows, a + cols].astype(np.uint32))

    def postings(self, n_words: int) -> Postings:
        """Every posting of the segment, flat ``(words, image ids, counts)`` (no order)."""
        parts = [b.expand(n_words) for b in self.blocks()] + [self.expand_dense()]
        words, images, counts = (np.concatenate([p[i] for p in parts]) for i in range(3))
        return words, images, counts

    def ranges(self, words: np.ndarray, n_words: int) -> tuple[np.ndarray, ...]:
        """``(starts, ends, first ids, word index)`` of each (chunk, word) range of ``words``,
        chunk by chunk; the word index points into ``words``."""
        c = self.n_chunks(n_words)
        keys = (np.arange(c, dtype=np.int64)[:, None] * n_words + words[None, :]).ravel()
        firsts = np.repeat(self.base + CHUNK * np.arange(c, dtype=np.int64), len(words))
        return self.offsets[keys], self.offsets[keys + 1], firsts, np.tile(np.arange(len(words)), c)

    def dense_rows(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, word index)`` of the query ``words`` stored dense here."""
        dw = self.dense_words
        if self.dense is None or dw is None:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        pos = np.searchsorted(dw, words)
        hit = np.nonzero((pos < len(dw)) & (dw[np.minimum(pos, len(dw) - 1)] == words))[0]
        return pos[hit].astype(np.int64), hit


def _no_postings() -> Postings:
    return np.empty(0, np.int32), np.empty(0, np.int64), np.empty(0, np.uint32)
