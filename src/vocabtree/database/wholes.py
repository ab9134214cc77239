"""The stored whole-image descriptors of a database (:mod:`vocabtree.features.whole`), read for a
query: each keypoint file's int8 rows as unit float32 blocks, kept while they fit a budget, so a
query is one matrix product a block (Nordland's 3,340 images: 221 MB kept)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterable

import numpy as np

from ..features.whole import WholeImage

#: Bytes of unit blocks kept at once (least recently used files dropped first).
WHOLE_CACHE_BYTES = 1 << 30


#: A keypoint file: its name, its arrays and the ids of its live images.
File = tuple[str, dict[str, np.ndarray], list[int]]


class WholeVectors:
    """Unit float32 blocks of keypoint files' whole-image descriptors, least recently used dropped."""

    def __init__(self) -> None:
        self._units: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def forget(self) -> None:
        """Drop every kept file (its vocabulary was left behind)."""
        with self._lock:
            self._units.clear()

    def cosines(self, whole: WholeImage, query: np.ndarray, files: Iterable[File]
                ) -> tuple[np.ndarray, np.ndarray]:
        """The cosines per block (blocks, n) of ``query`` to the live images of ``files`` (name,
        arrays, live image ids), and their ids (int64, ascending); images without a descriptor
        are left out."""
        q = whole.unit_blocks(np.asarray(query)[None])[0]
        ids, parts = [], []
        for name, arrays, live in files:
            if "whole_ids" not in arrays:
                continue
            stored = arrays["whole_ids"]
            pos = np.searchsorted(stored, live)
            pos = pos[(pos < len(stored)) & (stored[np.minimum(pos, len(stored) - 1)] == live)]
            units = self._units_of(name, whole, arrays["whole"])
            ids.append(stored[pos])
            parts.append(whole.block_dots(q, units)[:, pos])
        if not ids:
            return np.zeros(0, np.int64), np.zeros((len(whole.blocks), 0))
        all_ids = np.concatenate(ids).astype(np.int64)
        order = np.argsort(all_ids, kind="stable")
        return all_ids[order], np.concatenate(parts, axis=1)[:, order]

    def _units_of(self, name: str, whole: WholeImage, stored: np.ndarray) -> np.ndarray:
        with self._lock:
            units = self._units.get(name)
            if units is not None:
                self._units.move_to_end(name)
                return units
        units = whole.unit_blocks(stored)
        with self._lock:
            self._units[name] = units
            while sum(u.nbytes for u in self._units.values()) > WHOLE_CACHE_BYTES and len(self._units) > 1:
                self._units.popitem(last=False)
        return units
