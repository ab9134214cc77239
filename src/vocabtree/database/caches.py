"""What a reader keeps of the stored features between queries, as one part of a database that
is dropped whole when its vocabulary moves on or the database closes: the keypoint files it has
mapped (least recently used dropped first), the whole-image vectors, the verification sides of
recent candidates and of the last query, and the images of each keypoint file by generation."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from ..features import Features
from ..verify import Side
from .wholes import WholeVectors


@dataclass
class FeatureCaches:
    """The caches, shared by a reader's threads under ``lock``."""

    files: OrderedDict[str, dict[str, np.ndarray]] = field(default_factory=OrderedDict)
    wholes: WholeVectors = field(default_factory=WholeVectors)
    sides: OrderedDict[tuple[str, int, int, int], Side] = field(default_factory=OrderedDict)
    #: what the kept sides hold (:attr:`~vocabtree.verify.Side.nbytes`)
    side_bytes: int = 0
    last_query: tuple[Features, np.ndarray, int, Side] | None = None
    #: the live images of each keypoint file, and the generation they were read at
    by_file: tuple[int, dict[str, list[int]]] | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def take_side(self, key: tuple[str, int, int, int]) -> Side | None:
        """A kept side, out of the cache (:meth:`keep_side` puts it back as the most recent)."""
        with self.lock:
            side = self.sides.pop(key, None)
            self.side_bytes -= 0 if side is None else side.nbytes
        return side

    def keep_side(self, key: tuple[str, int, int, int], side: Side, budget: int) -> None:
        """Keep ``side`` as the most recently used one, the least recently used dropped past
        ``budget`` bytes (one is always kept)."""
        with self.lock:
            if key not in self.sides:  # (another thread may have kept it meanwhile)
                self.sides[key] = side
                self.side_bytes += side.nbytes
            while self.side_bytes > budget and len(self.sides) > 1:
                self.side_bytes -= self.sides.popitem(last=False)[1].nbytes

    def forget(self) -> None:
        """Drop everything (the word ids of a vocabulary left behind, a closed database)."""
        with self.lock:
            self.files.clear()
            self.wholes.forget()
            self.sides.clear()
            self.side_bytes = 0
            self.last_query = None
