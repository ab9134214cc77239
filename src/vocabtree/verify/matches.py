"""Tentative matches through the tree (DBoW2's direct index): mutual nearest neighbours with
Lowe's ratio test, compared only within the same tree node."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .. import kernels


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

    def __repr__(self) -> str:
        return f"Side({len(self.xy)} features, scale {self.scale:g})"

    @cached_property
    def by_node(self) -> tuple[np.ndarray, np.ndarray]:
        """The features' order by node, and their nodes in that order (a query's once, for all
        its candidates)."""
        order = np.argsort(self.nodes, kind="stable")
        return order, self.nodes[order]

    @cached_property
    def float_descriptors(self) -> np.ndarray:
        """The descriptors as contiguous float32 rows, which the match kernel compares."""
        return np.ascontiguousarray(self.descriptors, dtype=np.float32)


def tentative_matches(q: Side, d: Side, ratio: float, binary: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices (query, candidate) of mutual nearest neighbours within shared nodes (``binary``:
    Hamming distance, else Euclidean; a query's float margins against match codes: the margin
    distance, :func:`vocabtree.kernels.dist`)."""
    if d.descriptors.dtype == np.uint64 and q.descriptors.dtype != np.uint64:  # linear, as Hamming
        r, qd, dd = ratio, q.float_descriptors, d.descriptors
    elif binary:  # Hamming distance
        r, qd, dd = ratio, q.descriptors, d.descriptors
    else:  # squared distance: the ratio squared
        r, qd, dd = ratio * ratio, q.float_descriptors, d.float_descriptors
    return kernels.match(qd, *q.by_node, dd, *d.by_node, np.float32(r))
