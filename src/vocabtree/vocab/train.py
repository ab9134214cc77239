"""Training a vocabulary tree: a streamed reservoir sample, then level-by-level hierarchical k-means.

Every node of a level is clustered by one numba call (a ``prange`` over nodes), so 10^5 small
nodes cost no Python overhead. k-means++ draws are taken from the seeded generator up front,
which makes the tree bit-for-bit reproducible.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Iterable, Sized

import numpy as np

from ..config import FeatureConfig, TreeConfig
from ..errors import Error, ParameterError
from ..features import extract_many
from ..progress import progress
from .kmeans import kmeans_segments

log = logging.getLogger(__name__)


class Reservoir:
    """A uniform random sample of at most ``capacity`` rows from a stream of arrays (Algorithm R)."""

    def __init__(self, capacity: int, rng: np.random.Generator) -> None:
        self.capacity = capacity
        self.rng = rng
        self.seen = 0
        self.rows: np.ndarray | None = None
        #: the item (image) each kept row came from
        self.owners = np.empty(0, np.int64)
        self.filled = 0

    def add(self, batch: np.ndarray, owner: int = 0) -> None:
        """Offer the rows of ``batch`` (copied, never modified), all from item ``owner``."""
        if len(batch) == 0:
            return
        if self.rows is None:
            self.rows = np.empty((self.capacity, batch.shape[1]), dtype=batch.dtype)
            self.owners = np.empty(self.capacity, np.int64)
        elif batch.shape[1:] != self.rows.shape[1:] or batch.dtype != self.rows.dtype:
            raise ParameterError(
                f"descriptor arrays differ: {batch.dtype}{batch.shape[1:]} after "
                f"{self.rows.dtype}{self.rows.shape[1:]}"
            )
        take = min(len(batch), self.capacity - self.filled)
        self.rows[self.filled : self.filled + take] = batch[:take]
        self.owners[self.filled : self.filled + take] = owner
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
            self.owners[j[keep]] = owner
        self.seen += len(batch)

    def sample(self) -> np.ndarray:
        """The rows kept (raises :class:`Error` when none was offered)."""
        if self.rows is None:
            raise Error("no descriptors to train on")
        return self.rows[: self.filled]


def fit(data: Iterable, config: TreeConfig, feature: FeatureConfig,
        show_progress: bool | None = None) -> tuple[dict[str, np.ndarray], dict, Reservoir]:
    """The tree arrays and metadata of a vocabulary trained on ``data`` (images or descriptor
    arrays, streamed: at most ``config.sample`` descriptors are kept), and the sample (whose rows
    know their image: the vocabulary's word weights are counted on it)."""
    _check_centres(config.centres, feature)  # before any work
    rng = np.random.default_rng(config.seed)
    reservoir = Reservoir(config.sample, rng)
    t0 = time.perf_counter()
    n_images = 0
    skipped: list[str] = []
    for item in _descriptor_stream(data, feature, show_progress, skipped):
        reservoir.add(item, n_images)
        n_images += 1
    if reservoir.rows is None:
        why = f" ({len(skipped)} skipped; first: {skipped[0]})" if skipped else ""
        raise Error(f"no descriptors to train on{why}")
    x = reservoir.sample()
    if len(x) < 2:
        raise Error(f"too few descriptors to train on ({len(x)})")
    expected = np.uint8 if feature.binary else np.float32
    if x.dtype != expected:
        hint = ('; binary descriptors train with feature="orb" (or "brisk", "akaze")' if x.dtype == np.uint8
                else '; float descriptors train with feature="sift" (or "rootsift")')
        raise ParameterError(f"{feature.kind} descriptors must be {np.dtype(expected)}, got {x.dtype}{hint}")
    t1 = time.perf_counter()
    arrays = _build_tree(x, config, rng, show_progress)
    arrays["centres"] = _compact(arrays["centres"], config.centres, feature)
    meta = {
        "feature": feature.to_dict(),
        "branching": config.branching,
        "depth": config.depth,
        "n_words": int((arrays["word_of"] >= 0).sum()),
        "seed": config.seed,
        "max_iter": config.max_iter,
        "tol": config.tol,
        "centres": config.centres,
        "n_train_descriptors": len(x),
        "n_seen_descriptors": reservoir.seen,
        "n_train_items": n_images,
        "skipped": skipped,
    }
    log.info("sampled in %.1f s, clustered in %.1f s", t1 - t0, time.perf_counter() - t1)
    return arrays, meta, reservoir


def _descriptor_stream(data: Iterable, config: FeatureConfig, show_progress: bool | None,
                       skipped: list[str]):
    """Yield descriptor arrays, from arrays as given or from images (bad images are skipped, their
    one-line reasons appended to ``skipped``).

    ``data`` is consumed lazily (a generator of arrays or paths is never held in memory at once);
    its first item decides whether it holds arrays or images.
    """
    if isinstance(data, np.ndarray):
        yield data
        return
    total = len(data) if isinstance(data, Sized) else None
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
    for _src, res in progress(extract_many(checked(), config), total=total, desc="features",
                              enabled=show_progress):
        if isinstance(res, Error):
            skipped.append(str(res))
            continue
        yield res.features.descriptors


def _build_tree(x: np.ndarray, config: TreeConfig, rng: np.random.Generator,
                show_progress: bool | None) -> dict[str, np.ndarray]:
    """Hierarchical k-means, one level at a time: all nodes of a level go to the kernel at once."""
    b = config.branching
    centres = [np.zeros((1, x.shape[1]), dtype=x.dtype)]
    parents = [np.array([-1], dtype=np.int32)]
    levels = [np.zeros(1, dtype=np.int8)]
    n_children = np.zeros(1, dtype=np.int32)
    first_child = np.full(1, -1, dtype=np.int32)
    rows = x  # rows of the current level, grouped by node
    node_ids = np.array([0], dtype=np.int64)  # node of each segment
    lo, hi = np.array([0], dtype=np.int64), np.array([len(x)], dtype=np.int64)
    for level in progress(range(config.depth), total=config.depth, desc="levels", enabled=show_progress):
        split = hi - lo >= 2
        if not split.any():
            break
        lo, hi, node_ids = lo[split], hi[split], node_ids[split]
        c, kc, labels = kmeans_segments(rows, lo, hi, b, rng=rng, max_iter=config.max_iter,
                                        tol=config.tol)
        keep = kc >= 2  # a node whose rows are all equal stays a leaf
        if not keep.any():
            break
        c, kc, lo, hi, node_ids = c[keep], kc[keep], lo[keep], hi[keep], node_ids[keep]
        base = len(n_children) + np.concatenate([[0], np.cumsum(kc[:-1], dtype=np.int64)])
        total = int(kc.sum())
        # record the new nodes and link them to their parents
        n_children = np.concatenate([n_children, np.zeros(total, np.int32)])
        first_child = np.concatenate([first_child, np.full(total, -1, np.int32)])
        n_children[node_ids] = kc
        first_child[node_ids] = base
        centres.append(c[np.arange(b)[None, :] < kc[:, None]].astype(x.dtype, copy=False))
        parents.append(np.repeat(node_ids, kc).astype(np.int32))
        levels.append(np.full(total, level + 1, dtype=np.int8))
        rows, node_ids, lo, hi = _regroup(rows, lo, hi, base, labels)
    word_of = np.full(len(n_children), -1, dtype=np.int32)
    leaves = np.nonzero(n_children == 0)[0]
    leaves = leaves[leaves != 0] if len(n_children) > 1 else leaves
    word_of[leaves] = np.arange(len(leaves), dtype=np.int32)
    return {
        "centres": np.ascontiguousarray(np.concatenate(centres)),
        "first_child": first_child,
        "n_children": n_children,
        "word_of": word_of,
        "parent": np.concatenate(parents),
        "level": np.concatenate(levels),
    }


def _check_centres(how: str, feature: FeatureConfig) -> None:
    if how != "exact" and feature.binary:
        raise ParameterError(f"centres {how!r} need float descriptors (got {feature.kind}): binary "
                             "centres are bytes already")
    if how == "uint8" and feature.kind != "sift":
        raise ParameterError(f"centres 'uint8' need SIFT descriptors, integers 0..255 (got {feature.kind})")


def _compact(centres: np.ndarray, how: str, feature: FeatureConfig) -> np.ndarray:
    """Trained float centres as ``how`` keeps them (binary centres are bytes already)."""
    if how == "exact":
        return centres
    if how == "float16":
        return np.ascontiguousarray(centres, dtype=np.float16)
    return np.ascontiguousarray(np.clip(np.rint(centres), 0, 255).astype(np.uint8))


def _regroup(rows, lo, hi, base, labels):
    """The rows of the split nodes grouped by child for the next level: (rows, child node of each
    group, group starts, group ends)."""
    seg_len = hi - lo
    seg_of_row = np.repeat(np.arange(len(lo)), seg_len)
    row_idx = np.arange(seg_len.sum()) + np.repeat(lo - (np.cumsum(seg_len) - seg_len), seg_len)
    child = base[seg_of_row] + labels[row_idx]
    order = np.argsort(child, kind="stable")
    uniq, start, count = np.unique(child[order], return_index=True, return_counts=True)
    return rows[row_idx[order]], uniq, start.astype(np.int64), (start + count).astype(np.int64)
