"""Tentative matches through the tree (DBoW2's direct index): mutual nearest neighbours with
Lowe's ratio test, compared only within the same tree node."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels


@dataclass(frozen=True, repr=False)
class Side:
    """What verification needs of one image: keypoints (original pixels), descriptors (uint8, as
    stored: :meth:`Extractor.storable`), the node of each feature in the direct index, the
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


def tentative_matches(q: Side, d: Side, ratio: float, binary: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices (query, candidate) of mutual nearest neighbours within shared nodes (``binary``:
    Hamming distance, else Euclidean)."""
    qo = np.argsort(q.nodes, kind="stable")
    do = np.argsort(d.nodes, kind="stable")
    if binary:  # Hamming distance
        r, qd, dd = ratio, q.descriptors, d.descriptors
    else:  # squared distance: the ratio squared
        r = ratio * ratio
        qd = np.ascontiguousarray(q.descriptors, dtype=np.float32)
        dd = np.ascontiguousarray(d.descriptors, dtype=np.float32)
    return kernels.match(qd, qo, q.nodes[qo], dd, do, d.nodes[do], np.float32(r))
