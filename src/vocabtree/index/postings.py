"""Postings in immutable CSR segments: for each index term, the images it occurs in and how often.

``offsets (T+1) int64``, ``ids (P,) int32``, ``counts (P,) uint16``: 6 bytes a posting, image ids
ascending within a term. Adding images appends a segment; segments are merged (dropping removed
images) when there are too many.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels


@dataclass(frozen=True)
class Segment:
    """One CSR block of postings: word w's postings are ``ids/counts[offsets[w]:offsets[w+1]]``."""

    offsets: np.ndarray
    ids: np.ndarray
    counts: np.ndarray

    @property
    def n_postings(self) -> int:
        return int(len(self.ids))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"offsets": self.offsets, "ids": self.ids, "counts": self.counts}

    @classmethod
    def build(cls, bows: list[tuple[np.ndarray, np.ndarray]], first_id: int, n_words: int) -> Segment:
        """Segment of images ``first_id, first_id + 1, ...`` with bags ``(words, counts)``."""
        if bows:
            words = np.concatenate([w for w, _ in bows]).astype(np.int32, copy=False)
            counts = np.concatenate([c for _, c in bows]).astype(np.uint16, copy=False)
            lens = np.array([len(w) for w, _ in bows])
            images = np.repeat(np.arange(first_id, first_id + len(bows), dtype=np.int32), lens)
        else:
            words = images = np.empty(0, dtype=np.int32)
            counts = np.empty(0, dtype=np.uint16)
        return cls(*kernels.build_csr(words, images, counts, n_words))

    @classmethod
    def merge(cls, segments: list[Segment], alive: np.ndarray, n_words: int) -> Segment:
        """One segment holding the postings of live images from ``segments``, in order."""
        words, ids, counts = [], [], []
        for s in segments:
            w = np.repeat(np.arange(n_words, dtype=np.int32), np.diff(s.offsets))
            keep = alive[s.ids]
            words.append(w[keep])
            ids.append(np.asarray(s.ids)[keep])
            counts.append(np.asarray(s.counts)[keep])
        cat = [np.concatenate(a) for a in (words, ids, counts)]
        # a stable sort by word keeps each word's postings in segment (= image id) order
        order = np.argsort(cat[0], kind="stable")
        return cls(*kernels.build_csr(cat[0][order], cat[1][order], cat[2][order], n_words))
