"""The visual vocabulary: a hierarchical k-means tree (Nistér & Stewénius 2006).

A tree of branching ``b`` and depth ``L`` has up to ``b**L`` leaves, the visual words; a descriptor
is quantised by descending from the root, comparing it with the ``b`` children of the current node
at each level (``b*L`` distance computations). ``L = 1`` is flat k-means.
"""

from __future__ import annotations

import itertools
import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from . import _kernels, container
from .errors import Error, ParameterError, describe
from .features import FeatureConfig, extract_many
from .kmeans import kmeans_segments
from .progress import progress

log = logging.getLogger(__name__)

MAGIC = b"VTVOCAB\0"
#: Default tree depth: 10^6 words at branching 10, as in Nistér & Stewénius and DBoW2. Nodes
#: stop splitting when they hold a single distinct descriptor, so a small training set simply
#: gives a shallower tree.
DEFAULT_DEPTH = 6


class Reservoir:
    """A uniform random sample of at most ``capacity`` rows from a stream of arrays (Algorithm R)."""

    def __init__(self, capacity: int, rng: np.random.Generator) -> None:
        self.capacity = capacity
        self.rng = rng
        self.seen = 0
        self.rows: np.ndarray | None = None
        self.filled = 0

    def add(self, batch: np.ndarray) -> None:
        """Offer the rows of ``batch`` (copied, never modified)."""
        if len(batch) == 0:
            return
        if self.rows is None:
            self.rows = np.empty((self.capacity, batch.shape[1]), dtype=batch.dtype)
        elif batch.shape[1:] != self.rows.shape[1:] or batch.dtype != self.rows.dtype:
            raise ParameterError(
                f"descriptor arrays differ: {batch.dtype}{batch.shape[1:]} after "
                f"{self.rows.dtype}{self.rows.shape[1:]}"
            )
        take = min(len(batch), self.capacity - self.filled)
        self.rows[self.filled : self.filled + take] = batch[:take]
        self.filled += take
        rest = batch[take:]
        if len(rest):
            t = self.seen + take + np.arange(len(rest), dtype=np.int64)
            j = (self.rng.random(len(rest)) * (t + 1)).astype(np.int64)
            hit = np.nonzero(j < self.capacity)[0]
            # a later row replacing the same slot wins, as in the sequential algorithm
            rev = hit[::-1]
            _, first = np.unique(j[rev], return_index=True)
            keep = rev[first]
            self.rows[j[keep]] = rest[keep]
        self.seen += len(batch)

    def sample(self) -> np.ndarray:
        if self.rows is None:
            raise Error("no descriptors to train on")
        return self.rows[: self.filled]


class Vocabulary:
    """A trained vocabulary tree. Build with :meth:`train`, read with :meth:`load`.

    Attributes: ``centres (n_nodes, d)`` float32 or uint8 (row 0, the root, is unused),
    ``first_child``, ``n_children``, ``word_of`` (word id of a leaf, -1 for inner nodes),
    ``parent`` and ``level`` per node; ``feature`` (the :class:`FeatureConfig` used),
    ``branching``, ``depth``, ``n_words``, ``meta`` (training parameters).
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        self.centres = arrays["centres"]
        self.first_child = arrays["first_child"]
        self.n_children = arrays["n_children"]
        self.word_of = arrays["word_of"]
        self.parent = arrays["parent"]
        self.level = arrays["level"]
        self.meta = meta
        self.feature = FeatureConfig.from_dict(meta["feature"])
        self.branching = int(meta["branching"])
        self.depth = int(meta["depth"])
        self.n_words = int(meta["n_words"])
        self._leaf_node: np.ndarray | None = None

    @property
    def binary(self) -> bool:
        return self.centres.dtype == np.uint8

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
        *,
        feature: str | FeatureConfig = "sift",
        branching: int = 10,
        depth: int = DEFAULT_DEPTH,
        sample: int = 1_000_000,
        max_iter: int = 25,
        tol: float = 1e-4,
        seed: int = 0,
        show_progress: bool | None = None,
    ) -> Vocabulary:
        """Train a tree from images (paths or bytes) or from descriptor arrays.

        ``data`` is streamed: at most ``sample`` descriptors are kept (a uniform random sample), so
        the image collection need not fit in memory. Unreadable images are logged and skipped.
        Same data and seed give the same tree, bit for bit.
        """
        config = feature if isinstance(feature, FeatureConfig) else FeatureConfig(kind=feature)
        if branching < 2:
            raise ParameterError(f"branching must be >= 2 (got {branching})")
        if not 1 <= depth <= 12:
            raise ParameterError(f"depth must be in 1..12 (got {depth})")
        if sample < branching:
            raise ParameterError(f"sample must be >= branching (got {sample})")
        rng = np.random.default_rng(seed)
        reservoir = Reservoir(sample, rng)
        t0 = time.perf_counter()
        n_images = 0
        for item in _descriptor_stream(data, config, show_progress):
            reservoir.add(item)
            n_images += 1
        x = reservoir.sample()
        if len(x) < 2:
            raise Error(f"too few descriptors to train on ({len(x)})")
        expected = np.uint8 if config.binary else np.float32
        if x.dtype != expected:
            raise ParameterError(f"{config.kind} descriptors must be {np.dtype(expected)}, got {x.dtype}")
        t1 = time.perf_counter()
        arrays = _build_tree(x, branching, depth, rng, max_iter, tol, show_progress)
        n_words = int((arrays["word_of"] >= 0).sum())
        meta = {
            "feature": config.to_dict(),
            "branching": branching,
            "depth": depth,
            "n_words": n_words,
            "seed": seed,
            "max_iter": max_iter,
            "tol": tol,
            "n_train_descriptors": len(x),
            "n_seen_descriptors": reservoir.seen,
            "n_train_items": n_images,
        }
        log.info("sampled in %.1f s, clustered in %.1f s", t1 - t0, time.perf_counter() - t1)
        return cls(arrays, meta)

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
        want = self.centres.dtype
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
        args = (x, c, self.first_child, self.n_children, self.word_of)
        if beam == 1:
            fn = (_kernels.descend_hamming64 if wide else _kernels.descend_hamming) if self.binary \
                else _kernels.descend_l2
            return fn(*args)
        fn = (_kernels.descend_beam_hamming64 if wide else _kernels.descend_beam_hamming) \
            if self.binary else _kernels.descend_beam_l2
        return fn(*args, beam, int(self.n_children.max()))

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
            "centres": self.centres, "first_child": self.first_child,
            "n_children": self.n_children, "word_of": self.word_of,
            "parent": self.parent, "level": self.level,
        }

    def save(self, path: str | os.PathLike) -> int:
        """Write the vocabulary to ``path`` (atomic); returns the size in bytes."""
        return container.write(path, MAGIC, self.arrays(), self.meta)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Vocabulary:
        """Open a vocabulary file (memory-mapped: opening costs no parsing)."""
        meta, arrays = container.read(path, MAGIC)
        try:
            voc = cls(arrays, meta)
        except (KeyError, TypeError, ValueError):
            raise Error(describe(path, "damaged vocabulary (missing arrays or parameters)")) from None
        if len(voc.first_child) != len(voc.centres) or voc.n_words != int((voc.word_of >= 0).sum()):
            raise Error(describe(path, "damaged vocabulary (inconsistent tree arrays)"))
        return voc


def _descriptor_stream(data: Iterable, config: FeatureConfig, show_progress: bool | None):
    """Yield descriptor arrays, from arrays as given or from images (bad images are skipped).

    ``data`` is consumed lazily (a generator of arrays or paths is never held in memory at once);
    its first item decides whether it holds arrays or images.
    """
    if isinstance(data, np.ndarray):
        yield data
        return
    total = len(data) if hasattr(data, "__len__") else None
    it = iter(data)
    first = next(it, None)
    if first is None:
        return
    items = itertools.chain([first], it)
    arrays = isinstance(first, np.ndarray)

    def checked():
        for x in items:
            if isinstance(x, np.ndarray) != arrays:
                raise ParameterError("give either images or descriptor arrays, not both")
            yield x

    if arrays:
        yield from checked()
        return
    skipped = seen = 0
    for _src, res in progress(extract_many(checked(), config), total=total, desc="features",
                              enabled=show_progress):
        seen += 1
        if isinstance(res, Error):
            skipped += 1
            log.warning("skipped %s", res)
            continue
        yield res.features.descriptors
    if skipped:
        log.warning("%d of %d images skipped", skipped, seen)


def _build_tree(x, branching, depth, rng, max_iter, tol, show_progress) -> dict[str, np.ndarray]:
    """Hierarchical k-means, one level at a time: all nodes of a level go to the kernel at once."""
    d = x.shape[1]
    centres = [np.zeros((1, d), dtype=x.dtype)]
    parents = [np.array([-1], dtype=np.int32)]
    levels = [np.zeros(1, dtype=np.int8)]
    n_children = [np.zeros(1, dtype=np.int32)]
    first_child = [np.full(1, -1, dtype=np.int32)]
    rows = x  # rows of the current level, grouped by node
    node_ids = np.array([0], dtype=np.int64)  # node of each segment
    lo = np.array([0], dtype=np.int64)
    hi = np.array([len(x)], dtype=np.int64)
    next_id = 1
    bar = progress(range(depth), total=depth, desc="levels", enabled=show_progress)
    for level in bar:
        split = hi - lo >= 2
        if not split.any():
            break
        lo, hi, node_ids = lo[split], hi[split], node_ids[split]
        c, kc, labels = kmeans_segments(rows, lo, hi, branching, rng=rng, max_iter=max_iter, tol=tol)
        keep = kc >= 2  # a node whose rows are all equal stays a leaf
        if not keep.any():
            break
        c, kc, lo, hi, node_ids = c[keep], kc[keep], lo[keep], hi[keep], node_ids[keep]
        base = next_id + np.concatenate([[0], np.cumsum(kc[:-1], dtype=np.int64)])
        total = int(kc.sum())
        child_centres = c[np.arange(branching)[None, :] < kc[:, None]]
        # record the new nodes and link them to their parents
        for arr, fill in ((n_children, 0), (first_child, -1)):
            arr.append(np.full(total, fill, dtype=np.int32))
        nc = np.concatenate(n_children)
        fc = np.concatenate(first_child)
        nc[node_ids] = kc
        fc[node_ids] = base
        n_children, first_child = [nc], [fc]
        centres.append(child_centres.astype(x.dtype, copy=False))
        parents.append(np.repeat(node_ids, kc).astype(np.int32))
        levels.append(np.full(total, level + 1, dtype=np.int8))
        # regroup the rows of split nodes by child for the next level
        seg_len = hi - lo
        seg_of_row = np.repeat(np.arange(len(lo)), seg_len)
        row_idx = np.arange(seg_len.sum()) + np.repeat(lo - (np.cumsum(seg_len) - seg_len), seg_len)
        child = base[seg_of_row] + labels[row_idx]
        order = np.argsort(child, kind="stable")
        rows = rows[row_idx[order]]
        child_sorted = child[order]
        uniq, start, count = np.unique(child_sorted, return_index=True, return_counts=True)
        node_ids, lo, hi = uniq, start.astype(np.int64), (start + count).astype(np.int64)
        next_id += total
    nc = np.concatenate(n_children)
    word_of = np.full(len(nc), -1, dtype=np.int32)
    leaves = np.nonzero(nc == 0)[0]
    leaves = leaves[leaves != 0] if len(nc) > 1 else leaves
    word_of[leaves] = np.arange(len(leaves), dtype=np.int32)
    return {
        "centres": np.ascontiguousarray(np.concatenate(centres)),
        "first_child": np.concatenate(first_child),
        "n_children": nc,
        "word_of": word_of,
        "parent": np.concatenate(parents),
        "level": np.concatenate(levels),
    }


def vocabulary_info(voc: Vocabulary, path: str | Path | None = None) -> dict:
    """Parameters of a vocabulary as a JSON-ready dict."""
    info = {
        "feature": voc.feature.kind,
        "branching": voc.branching,
        "depth": voc.depth,
        "words": voc.n_words,
        "nodes": int(len(voc.centres)),
        "descriptor": f"{voc.centres.shape[1]}x{voc.centres.dtype}",
        "trained_on": voc.meta.get("n_train_descriptors"),
        "seed": voc.meta.get("seed"),
    }
    if path is not None:
        info["bytes"] = os.path.getsize(path)
    return info


