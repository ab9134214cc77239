"""Postings in immutable segments: for each index term, the images it occurs in and how often.

A segment's images are cut into chunks of :data:`CHUNK` consecutive ids starting at ``base``;
postings are a CSR over keys ``chunk * V + word`` (``offsets (C*V+1) int64``), each posting a
16-bit id inside its chunk and an 8-bit count: 3 bytes a posting, image ids ascending within a
key. Counts above 255 (a word repeated that often in one image is rare) go to a second, *wide*
block of the same layout with 32-bit counts. Adding images appends a segment; segments are
merged (dropping removed images) when there are too many.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels

#: Image ids a chunk spans: ids inside a chunk fit 16 bits.
CHUNK = 1 << 16
#: The largest count a narrow posting holds.
NARROW_MAX = 255


@dataclass(frozen=True)
class Segment:
    """One block of postings: key ``c * V + w`` holds word w of images ``base + c * CHUNK + ids``,
    at ``ids/counts[offsets[key]:offsets[key + 1]]``; ``wide`` holds the postings whose count
    exceeds :data:`NARROW_MAX` (``None`` when there are none)."""

    base: int
    offsets: np.ndarray
    ids: np.ndarray
    counts: np.ndarray
    wide: Segment | None = None

    @property
    def n_postings(self) -> int:
        return int(len(self.ids)) + (self.wide.n_postings if self.wide is not None else 0)

    def n_chunks(self, n_words: int) -> int:
        return (len(self.offsets) - 1) // n_words

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays a segment file stores (:meth:`from_arrays` reads them back)."""
        out = {"base": np.array([self.base], np.int64), "offsets": self.offsets, "ids": self.ids,
               "counts": self.counts}
        if self.wide is not None:
            out |= {f"wide_{k}": v for k, v in self.wide.arrays().items() if k != "base"}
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
        seg = cls._checked(int(a["base"][0]), a["offsets"], a["ids"], a["counts"], n_words)
        if "wide_offsets" in a:
            wide = cls._checked(seg.base, a["wide_offsets"], a["wide_ids"], a["wide_counts"], n_words)
            seg = cls(seg.base, seg.offsets, seg.ids, seg.counts, wide)
        return seg

    @classmethod
    def _checked(cls, base, offsets, ids, counts, n_words) -> Segment:
        if (len(offsets) - 1) % n_words or len(offsets) < n_words + 1:
            raise ValueError("index does not match its vocabulary")
        if len(ids) != len(counts) or int(offsets[-1]) != len(ids):
            raise ValueError("damaged postings segment")
        return cls(base, offsets, ids, counts)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_postings(cls, words: np.ndarray, images: np.ndarray, counts: np.ndarray,
                      n_words: int, base: int | None = None) -> Segment:
        """Segment of the postings ``(word, image id, count)``, image ids ascending per word."""
        images = np.asarray(images, np.int64)
        counts = np.asarray(counts)
        if base is None:
            base = int(images.min()) if len(images) else 0
        rel = images - base
        n_chunks = max(1, int(rel.max()) // CHUNK + 1 if len(rel) else 1)
        keys = (rel // CHUNK) * n_words + np.asarray(words, np.int64)
        low = (rel % CHUNK).astype(np.uint16)
        narrow = counts <= NARROW_MAX
        offsets, ids, cnt = kernels.build_csr(keys[narrow], low[narrow],
                                              counts[narrow].astype(np.uint8), n_chunks * n_words)
        wide = None
        if not narrow.all():
            wide = cls(base, *kernels.build_csr(keys[~narrow], low[~narrow],
                                                counts[~narrow].astype(np.uint32),
                                                n_chunks * n_words))
        return cls(base, offsets, ids, cnt, wide)

    @classmethod
    def build(cls, bows: list[tuple[np.ndarray, np.ndarray]], first_id: int, n_words: int) -> Segment:
        """Segment of images ``first_id, first_id + 1, ...`` with bags ``(words, counts)``."""
        if bows:
            words = np.concatenate([w for w, _ in bows]).astype(np.int32, copy=False)
            counts = np.concatenate([c for _, c in bows])
            lens = np.array([len(w) for w, _ in bows])
            images = np.repeat(np.arange(first_id, first_id + len(bows), dtype=np.int64), lens)
        else:
            words = images = np.empty(0, dtype=np.int64)
            counts = np.empty(0, dtype=np.uint32)
        return cls.from_postings(words, images, counts, n_words, base=first_id)

    @classmethod
    def merge(cls, segments: list[Segment], alive: np.ndarray, n_words: int) -> Segment:
        """One segment holding the postings of live images from ``segments``, in order.

        Segments hold ascending id ranges and expand in ascending ids per key, so the narrow
        blocks' postings, concatenated, are in order for the (stable) counting sort; so are the
        wide blocks'."""

        def live(blocks: list[Segment]) -> tuple[np.ndarray, ...]:
            parts = [b.expand(n_words) for b in blocks]
            words, images, counts = (np.concatenate([p[i] for p in parts]) for i in range(3))
            keep = alive[images]
            return words[keep], images[keep], counts[keep]

        narrow = live(segments)
        wide = live([s.wide for s in segments if s.wide is not None]) if any(
            s.wide is not None for s in segments) else None
        ids = np.concatenate([narrow[1]] + ([wide[1]] if wide else []))
        base = int(ids.min()) if len(ids) else 0
        seg = cls.from_postings(*narrow, n_words, base=base)
        if wide is not None and len(wide[0]):
            seg = cls(base, seg.offsets, seg.ids, seg.counts,
                      cls.from_postings(*wide, n_words, base=base).wide)
        return seg

    # ------------------------------------------------------------------ reading

    def blocks(self) -> list[Segment]:
        """The narrow block and, when there is one, the wide block."""
        return [self] if self.wide is None else [self, self.wide]

    def expand(self, n_words: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This block's postings as flat ``(words, image ids, counts)`` in storage order."""
        return kernels.expand(self.offsets, self.ids, self.counts, self.base, n_words, CHUNK)

    def ranges(self, words: np.ndarray, n_words: int) -> tuple[np.ndarray, ...]:
        """``(starts, ends, first ids, word index)`` of each (chunk, word) range of ``words``,
        chunk by chunk; the word index points into ``words``."""
        c = self.n_chunks(n_words)
        keys = (np.arange(c, dtype=np.int64)[:, None] * n_words + words[None, :]).ravel()
        firsts = np.repeat(self.base + CHUNK * np.arange(c, dtype=np.int64), len(words))
        return self.offsets[keys], self.offsets[keys + 1], firsts, np.tile(np.arange(len(words)), c)
