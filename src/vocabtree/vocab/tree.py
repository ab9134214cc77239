"""The visual vocabulary: a hierarchical k-means tree (Nistér & Stewénius 2006).

A tree of branching ``b`` and depth ``L`` has up to ``b**L`` leaves, the visual words; a descriptor
is quantised by descending from the root, comparing it with the ``b`` children of the current node
at each level (``b*L`` distance computations). ``L = 1`` is flat k-means.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .. import kernels
from ..config import FeatureConfig, TreeConfig, from_dict, updated
from ..errors import FormatError, ParameterError, describe
from ..storage import container
from ..storage.store import kind_of, not_a
from . import train as training

MAGIC = container.VOCABULARY_MAGIC


class Vocabulary:
    """A trained vocabulary tree. Build with :meth:`train`, read with :meth:`load`.

    Attributes: ``centres (n_nodes, d)`` float32 (float16 ones are widened on load), or uint8
    (binary descriptors, or SIFT trained with ``centres="uint8"``); row 0, the root, is unused;
    ``first_child``, ``n_children``, ``word_of`` (word id of a leaf, -1 for inner nodes),
    ``parent`` and ``level`` per node; ``feature`` (the :class:`FeatureConfig` used),
    ``branching``, ``depth``, ``n_words``, ``meta`` (training parameters).
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        #: float16 on disk (half the room), float32 for the descent kernels
        self.stored_centres = arrays["centres"]
        self.centres = arrays["centres"]
        if self.centres.dtype == np.float16:
            self.centres = self.centres.astype(np.float32)
        self.first_child = arrays["first_child"]
        self.n_children = arrays["n_children"]
        self.word_of = arrays["word_of"]
        self.parent = arrays["parent"]
        self.level = arrays["level"]
        self.meta = meta
        self.feature = from_dict(FeatureConfig, meta["feature"])
        self.branching = int(meta["branching"])
        self.depth = int(meta["depth"])
        self.n_words = int(meta["n_words"])
        self._leaf_node: np.ndarray | None = None
        self._digest: str | None = None

    @property
    def binary(self) -> bool:
        """Binary descriptors (Hamming distance)."""
        return self.feature.binary

    def __repr__(self) -> str:
        return (
            f"Vocabulary({self.feature.kind}, branching={self.branching}, depth={self.depth}, "
            f"words={self.n_words})"
        )

    # ------------------------------------------------------------------ training

    @classmethod
    def train(
        cls,
        data: Iterable,
        config: TreeConfig | None = None,
        *,
        feature: str | FeatureConfig | None = None,
        show_progress: bool | None = None,
        **changes,
    ) -> Vocabulary:
        """Train a tree from images (paths or bytes) or from descriptor arrays.

        ``config`` (a :class:`TreeConfig`; keyword ``changes`` such as ``depth=3, seed=1`` are
        applied to it) sets branching, depth, sample size, iterations and seed; ``feature`` (a
        kind such as ``"orb"`` or a :class:`FeatureConfig`, default SIFT) how images are read. ``data`` is
        streamed: at most ``sample`` descriptors are kept (a uniform random sample), so the image
        collection need not fit in memory. Unreadable images are logged and skipped. Same data
        and seed give the same tree, bit for bit.
        """
        config = updated(config, TreeConfig, changes)
        if isinstance(feature, FeatureConfig):
            feat = feature
        else:
            feat = FeatureConfig() if feature is None else FeatureConfig(kind=feature)
        return cls(*training.fit(data, config, feat, show_progress))

    # ------------------------------------------------------------------ use

    def quantize(self, descriptors: np.ndarray, beam: int = 1) -> np.ndarray:
        """Word id (int32) of each descriptor row, by tree descent.

        ``beam=1`` is greedy descent (b comparisons a level). A wider beam expands the ``beam``
        nearest nodes of every level and returns the nearest leaf reached: ``beam`` times the
        work, fewer descent errors (on the corridor frames beam 3 lifted recall@1 by about 0.1).
        """
        if beam < 1:
            raise ParameterError(f"beam must be >= 1 (got {beam})")
        d = np.asarray(descriptors)
        want = np.uint8 if self.binary else np.float32
        if d.ndim != 2 or d.shape[1] != self.centres.shape[1]:
            raise ParameterError(
                f"descriptors of shape {d.shape} do not fit this vocabulary "
                f"({self.centres.shape[1]} {'bytes' if self.binary else 'floats'} per row)"
            )
        if len(d) == 0:
            return np.empty(0, dtype=np.int32)
        if self.binary:
            if d.dtype != np.uint8:
                raise ParameterError(f"binary vocabulary needs uint8 descriptors, got {d.dtype}")
        elif d.dtype == np.uint8:
            raise ParameterError("float vocabulary given binary (uint8) descriptors")
        x, c = np.ascontiguousarray(d, dtype=want), self.centres
        wide = self.binary and x.shape[1] % 8 == 0 and c.flags.c_contiguous
        if wide:  # 8 bytes at a time (ORB, BRISK)
            x, c = x.view(np.uint64), c.view(np.uint64)
        args = (x, c, self.first_child, self.n_children, self.word_of)  # the dtypes pick the metric
        if beam == 1:
            return kernels.descend(*args)
        return kernels.descend_beam(*args, beam, int(self.n_children.max()))

    @property
    def n_nodes(self) -> int:
        return int(len(self.centres))

    def terms(self, words: np.ndarray, levels: int = 2) -> np.ndarray:
        """Index terms of features with leaf ``words``: tree node ids, as Nistér & Stewénius score.

        Each feature contributes the nodes on its path that lie in the deepest ``levels`` levels
        of the tree (its leaf, the leaf's parent, ...), so that near misses of the greedy descent
        still meet at a coarser node. ``levels=1`` scores leaves only.
        """
        node = self.nodes_at(words, 0)
        lowest = max(1, self.depth - levels + 1)
        out = [node]
        for _ in range(levels - 1):
            node = node[self.level[node] > lowest]  # the root (level 0) is never a term
            node = self.parent[node]
            out.append(node)
        return np.concatenate(out).astype(np.int32)

    def nodes_at(self, words: np.ndarray, levels_up: int) -> np.ndarray:
        """Node of each leaf word at tree level ``max(1, depth - levels_up)`` (the leaf itself when
        it is shallower): the direct index that verification matches features within."""
        if self._leaf_node is None:
            self._leaf_node = np.nonzero(self.word_of >= 0)[0].astype(np.int32)
        node = self._leaf_node[np.asarray(words)]
        target = max(1, self.depth - levels_up)
        while True:
            up = self.level[node] > target
            if not up.any():
                return node.astype(np.int32)
            node = np.where(up, self.parent[node], node)

    # ------------------------------------------------------------------ files

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "centres": self.stored_centres, "first_child": self.first_child,
            "n_children": self.n_children, "word_of": self.word_of,
            "parent": self.parent, "level": self.level,
        }

    def save(self, path: str | os.PathLike) -> int:
        """Write the vocabulary to ``path`` (atomic); returns the size in bytes."""
        return container.write(path, MAGIC, self.arrays(), self.meta)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Vocabulary:
        """Open a vocabulary file (memory-mapped: opening costs no parsing)."""
        if kind_of(path) != "vocabulary":
            raise FormatError(not_a(path, "vocabulary"))
        meta, arrays = container.read(path, MAGIC)
        try:
            voc = cls(arrays, meta)
        except (KeyError, TypeError, ValueError, ParameterError):
            raise FormatError(describe(path, "damaged vocabulary (missing arrays or parameters)")) from None
        if len(voc.first_child) != len(voc.centres) or voc.n_words != int((voc.word_of >= 0).sum()):
            raise FormatError(describe(path, "damaged vocabulary (inconsistent tree arrays)"))
        return voc

    @property
    def digest(self) -> str:
        """sha256 of the tree's content (arrays and feature settings): databases record it, and
        two vocabularies are the same when their digests are."""
        if self._digest is None:
            h = hashlib.sha256(json.dumps(self.feature.to_dict(), sort_keys=True).encode())
            for name, a in self.arrays().items():
                h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
                h.update(memoryview(np.ascontiguousarray(a)).cast("B"))
            self._digest = h.hexdigest()
        return self._digest

    def info(self, path: str | Path | None = None) -> dict:
        """Parameters of the vocabulary as a JSON-ready dict (with its file size, given ``path``)."""
        out = {
            "feature": self.feature.kind,
            "branching": self.branching,
            "depth": self.depth,
            "words": self.n_words,
            "nodes": self.n_nodes,
            "descriptor": f"{self.centres.shape[1]}x{'uint8' if self.binary else 'float32'}",
            "centres": str(self.stored_centres.dtype),
            "trained_on": self.meta.get("n_train_descriptors"),
            "seed": self.meta.get("seed"),
        }
        if path is not None:
            out["bytes"] = os.path.getsize(path)
        return out
