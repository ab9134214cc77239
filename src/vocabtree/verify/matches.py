"""Tentative matches through the tree (DBoW2's direct index): mutual nearest neighbours with
Lowe's ratio test, compared only within the same tree node."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .. import kernels
from .geometry import to_work


@dataclass(frozen=True, repr=False)
class Side:
    """What verification needs of one image: keypoints (original pixels), descriptors (uint8, as
    stored: :meth:`Extractor.storable`; or a compact store's match codes, uint64 rows compared by
    Hamming distance), the node of each feature in the direct index, the
    factor to detection resolution, and each feature's size (diameter, original pixels) and
    angle (degrees; negative when the detector gives none)."""

    xy: np.ndarray
    descriptors: np.ndarray
    nodes: np.ndarray
    scale: float
    size: np.ndarray
    angle: np.ndarray
    #: a compact store's query: its descriptors rotated, and for any matching nodes the table of
    #: rotated node centres and each node's row in it (so that guided matching compares the
    #: query with codes of every node)
    rotated: np.ndarray | None = None
    centres: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    def __repr__(self) -> str:
        return f"Side({len(self.xy)} features, scale {self.scale:g})"

    @property
    def nbytes(self) -> int:
        """Bytes the side holds once verification has used it: its arrays, and what it computes of
        them (the order by node, positions at detection resolution, the order by x, float rows of
        uint8 descriptors): what a cache of sides counts."""
        n, d = len(self.xy), self.descriptors
        own = sum(a.nbytes for a in (self.xy, d, self.nodes, self.size, self.angle))
        floats = d.size * 4 if d.dtype == np.uint8 else 0
        return own + n * (8 + self.nodes.itemsize + 16 + 8) + floats

    @cached_property
    def by_node(self) -> tuple[np.ndarray, np.ndarray]:
        """The features' order by node, and their nodes in that order (a query's once, for all
        its candidates)."""
        order = np.argsort(self.nodes, kind="stable")
        return order, self.nodes[order]

    @cached_property
    def work_xy(self) -> np.ndarray:
        """The keypoints at detection resolution (:func:`~.geometry.to_work`), float64."""
        return to_work(self.xy, self.scale).astype(np.float64)

    @cached_property
    def by_x(self) -> np.ndarray:
        """The features' order by x at detection resolution (guided matching's search)."""
        return np.argsort(self.work_xy[:, 0], kind="stable")

    @cached_property
    def float_descriptors(self) -> np.ndarray:
        """The descriptors as contiguous float32 rows, which the match kernel compares."""
        return np.ascontiguousarray(self.descriptors, dtype=np.float32)


def metric(q: Side, d: Side, ratio: float, binary: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """The ratio and the two descriptor arrays the match kernels compare (``binary``: Hamming
    distance, else Euclidean, whose squared distance takes the ratio squared; a query's float
    margins against match codes: the margin distance, :func:`vocabtree.kernels.dist`)."""
    if d.descriptors.dtype == np.uint64 and q.descriptors.dtype != np.uint64:  # linear, as Hamming
        return ratio, q.float_descriptors, d.descriptors
    if binary:
        return ratio, q.descriptors, d.descriptors
    return ratio * ratio, q.float_descriptors, d.float_descriptors


def tentative_matches(q: Side, d: Side, ratio: float, binary: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices (query, candidate) of mutual nearest neighbours within shared nodes (:func:`metric`)."""
    r, qd, dd = metric(q, d, ratio, binary)
    return kernels.match(qd, *q.by_node, dd, *d.by_node, np.float32(r))


def guided_matches(q: Side, d: Side, proj: np.ndarray, radius: float, ratio: float,
                   binary: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices (query, candidate) of the matches a model guides: each query feature's nearest
    candidate feature, by descriptor, within ``radius`` of its projection ``proj`` (candidate
    pixels at detection resolution, :func:`~.geometry.to_work`), passing the ratio test against
    the others there, whatever node they are in (codes: the query's rotated descriptor around each
    code's own node centre; a query given as codes only compares within its nodes)."""
    r, qd, dd = metric(q, d, ratio, binary)
    codes = dd.dtype == np.uint64 and qd.dtype != np.uint64
    rq, off, rows = np.zeros((1, 1), np.float32), np.zeros((1, 1), np.float32), np.zeros(len(dd), np.int64)
    shifted = False
    if codes and q.rotated is not None and q.centres is not None:
        rq, (off, rows), shifted = q.rotated, q.centres(d.nodes), True
    return kernels.guided_match(np.ascontiguousarray(proj, np.float64), d.work_xy, d.by_x, float(radius), qd,
                                q.nodes, dd, d.nodes, codes and not shifted, np.float32(r),
                                np.ascontiguousarray(rq, np.float32), off, rows, shifted)
