"""Match codes: what a compact keypoint store keeps of a float descriptor for verification.

Verification matches features only within one tree node (the direct index, ``match_levels``
above the leaves). Inside a node a descriptor is told apart from its neighbours by where it lies
around the node's centre, so the code of a descriptor is the sign of each coordinate of
``R (d - c)``, with ``R`` a random rotation (all its rows: as many bits as dimensions, 128 for
SIFT) and ``c`` the centre of the descriptor's matching node: 16 bytes instead of 128, compared
by Hamming distance (the angle between the two descriptors seen from the centre, as sign random
projections estimate it). The first 64 rows of ``R`` are the Hamming embedding's projection;
the embedding thresholds at a deeper node, these at the matching node (docs/formats.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .. import kernels
from ..config import CODE_LEVELS

if TYPE_CHECKING:
    from .tree import Vocabulary


class MatchCodes:
    """The match codes of one vocabulary's float descriptors: ``(n, dim / 64)`` uint64 rows."""

    def __init__(self, vocabulary: Vocabulary, rotation: np.ndarray) -> None:
        """``rotation``: the Hamming embedding's (:attr:`HammingEmbedding.rotation`), so that a
        feature's code and signature come from one projection."""
        #: each word's matching node (:meth:`Vocabulary.node_table`; not the vocabulary, which holds this)
        self._node_of = vocabulary.node_table(CODE_LEVELS)
        #: (dim, dim) float32: a random rotation
        self.rotation = rotation
        nodes = np.unique(self._node_of)
        self._row = np.full(vocabulary.n_nodes, -1, np.int64)
        self._row[nodes] = np.arange(len(nodes))
        self._thresholds = kernels.project(np.ascontiguousarray(vocabulary.centres[nodes], np.float32),
                                           self.rotation)

    @staticmethod
    def supports(vocabulary: Vocabulary) -> bool:
        """Float descriptors whose dimension is a multiple of 64 (SIFT, RootSIFT)."""
        return not vocabulary.binary and vocabulary.centres.shape[1] % 64 == 0

    def nodes(self, words: np.ndarray) -> np.ndarray:
        """The matching node of each leaf word (the node its code is relative to)."""
        return self._node_of[np.asarray(words)]

    def rotated(self, descriptors: np.ndarray) -> np.ndarray:
        """``(n, dim)`` float32: the descriptors rotated (its first 64 columns are the Hamming
        embedding's projection, when it is drawn from the same seed)."""
        return kernels.project(np.ascontiguousarray(descriptors, np.float32), self.rotation)

    def margins(self, descriptors: np.ndarray, words: np.ndarray, rotated: np.ndarray | None = None
                ) -> np.ndarray:
        """``(n, dim)`` float32: each rotated descriptor (``rotated``, when known) less its matching
        node centre's rotation (a query's side of the margin distance; its signs are the code)."""
        if not len(descriptors):
            return np.zeros((0, self.rotation.shape[0]), np.float32)
        r = self.rotated(descriptors) if rotated is None else rotated
        table, rows = self.centres(self.nodes(words))
        return r - table[rows]

    def centres(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rotated centres of the matching nodes (what codes are signs around), ``(m, dim)``
        float32, and the row of each of ``nodes`` in it."""
        return self._thresholds, self._row[np.asarray(nodes)]

    def codes(self, descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
        """The code of each float descriptor quantised to leaf ``words``."""
        return packed(self.margins(descriptors, words) > 0)


def packed(above: np.ndarray) -> np.ndarray:
    """Sign bits ``(n, 64 k)`` as ``(n, k)`` uint64 codes, least significant bit first."""
    bits = np.packbits(above, axis=1, bitorder="little")
    return bits.view("<u8").astype(np.uint64).reshape(len(above), above.shape[1] // 64)
