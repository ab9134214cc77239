"""Hamming embedding (Jégou, Douze & Schmid 2008): a 64-bit signature of each float descriptor
inside its tree node, so that two features of one node count as a match by how close they are.

A word of the default tree (10^6 leaves) splits near matches between neighbouring leaves; a node
of level 4 (10^4 of them) keeps them together but also gathers unrelated descriptors. The
signature tells them apart: the descriptor is projected by the first 64 rows of a random
orthogonal matrix, and each bit says whether a coordinate lies above the node centre's
projection (the centre stands in for the median Jégou et al. learn; docs/tuning.md measures both).
Two images are compared by the sum ``K``, over their feature pairs in one node, of ``g(node)^2 *
exp(-h^2 / sigma^2)`` for Hamming distances ``h <= max_distance`` (g: the index's word factor,
the idf), divided by ``sqrt(K(q, q) K(d, d))`` as a cosine is (an image whose features crowd into
few nodes, burstiness, is discounted).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import kernels
from ..config import EmbeddingConfig
from ..errors import ParameterError

if TYPE_CHECKING:
    from .tree import Vocabulary


@dataclass(frozen=True)
class Signatures:
    """Features as the embedding compares them, in feature order: ``nodes`` (int32), ``bits``
    (uint64) and ``twins`` (float32: each feature's kernel sum with the features of its own image
    in its node, itself included, without the node weight; ``K(d, d)`` is then a dot product)."""

    nodes: np.ndarray
    bits: np.ndarray
    twins: np.ndarray

    def __len__(self) -> int:
        return len(self.nodes)


class HammingEmbedding:
    """The signatures of one vocabulary's float descriptors (:class:`EmbeddingConfig`)."""

    def __init__(self, vocabulary: Vocabulary, config: EmbeddingConfig | None = None) -> None:
        self.config = config or EmbeddingConfig()
        dim = vocabulary.centres.shape[1]
        rng = np.random.default_rng(self.config.seed)
        q, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
        #: (dim, dim) float32: a random rotation (the match codes' too, :mod:`.codes`)
        self.rotation = np.ascontiguousarray(q, np.float32)
        #: (bits, dim) float32: its first rows
        self.projection = np.ascontiguousarray(self.rotation[: self.config.bits])
        level = int(np.floor(np.log(self.config.level_nodes) / np.log(vocabulary.branching) + 1e-9))
        self._levels_up = max(vocabulary.depth - max(level, 1), 0)
        #: each word's node (:meth:`Vocabulary.node_table`; not the vocabulary, which holds this)
        self._node_of = vocabulary.node_table(self._levels_up)
        nodes = np.unique(self._node_of)
        self._nodes = nodes  # the nodes signatures are compared in; row r is node nodes[r]
        self._row = np.full(vocabulary.n_nodes, -1, np.int64)
        self._row[nodes] = np.arange(len(nodes))
        self._word_row = self._row[self._node_of]  # each word's row, in one gather
        self._thresholds = kernels.project(np.ascontiguousarray(vocabulary.centres[nodes], np.float32),
                                           self.projection)
        self._by_distance = np.where(
            np.arange(self.config.bits + 1) <= self.config.max_distance,
            np.exp(-(np.arange(self.config.bits + 1, dtype=np.float64) ** 2) / self.config.sigma**2), 0.0)

    @staticmethod
    def supports(vocabulary: Vocabulary) -> bool:
        """Float descriptors of at least 64 dimensions (SIFT, RootSIFT); binary ones have none."""
        return not vocabulary.binary and vocabulary.centres.shape[1] >= EmbeddingConfig().bits

    def nodes(self, words: np.ndarray) -> np.ndarray:
        """The node each leaf word's signature is compared in."""
        return self._node_of[np.asarray(words)]

    def bits(self, descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
        """Signature (uint64) of each descriptor, quantised to leaf ``words``."""
        return self._bits(descriptors, self.nodes(np.asarray(words)))

    def _bits(self, descriptors: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """:meth:`bits` of descriptors whose comparison ``nodes`` are known."""
        if not len(nodes):
            return np.zeros(0, np.uint64)
        return self._bits_projected(kernels.project(np.ascontiguousarray(descriptors, np.float32),
                                                    self.projection), nodes)

    def bits_projected(self, projected: np.ndarray, words: np.ndarray) -> np.ndarray:
        """:meth:`bits` of descriptors already projected by a matrix whose first rows are
        :attr:`projection` (the match codes' rotation: one projection for both)."""
        return self._bits_projected(projected, self.nodes(np.asarray(words)))

    def _bits_projected(self, projected: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        if not len(nodes):
            return np.zeros(0, np.uint64)
        proj = projected[:, : len(self.projection)]
        above = proj > self._thresholds[self._row[nodes]]
        return np.packbits(above, axis=1, bitorder="little").view("<u8").ravel().astype(np.uint64)

    def signatures(self, descriptors: np.ndarray | None, words: np.ndarray, bits: np.ndarray | None = None,
                   twins: np.ndarray | None = None) -> Signatures:
        """The :class:`Signatures` of one image's features (``bits``, ``twins`` as stored, else
        computed from ``descriptors``)."""
        nodes = np.ascontiguousarray(self.nodes(np.asarray(words)), np.int32)
        if bits is None:
            if descriptors is None:
                raise ParameterError("signatures need the descriptors or the stored bits")
            bits = self._bits(descriptors, nodes)
        bits = np.ascontiguousarray(bits, np.uint64)
        if twins is None:
            twins = self._twins(nodes, bits)
        return Signatures(nodes, bits, np.asarray(twins, np.float32))

    def joined(self, parts: list[Signatures]) -> Signatures:
        """The features of all ``parts`` as one image's (average query expansion)."""
        nodes = np.concatenate([p.nodes for p in parts])
        bits = np.concatenate([p.bits for p in parts])
        return Signatures(nodes, bits, self._twins(nodes, bits))

    def _twins(self, nodes: np.ndarray, bits: np.ndarray) -> np.ndarray:
        order = np.argsort(nodes, kind="stable")
        twins = np.empty(len(nodes), np.float32)
        twins[order] = kernels.hamming_twins(nodes[order], bits[order], self._by_distance)
        return twins

    def similarities(self, query: Signatures, images: list[Signatures], factor: np.ndarray) -> np.ndarray:
        """Embedding similarity of ``query`` to each of ``images``: the kernel sum ``K(q, d)``
        over their feature pairs divided by ``sqrt(K(q, q) K(d, d))``, 1 for the same features
        (``factor``: the index's word factor per node, the idf, squared as the weight)."""
        if not images:
            return np.zeros(0)
        nodes, bits, twins = (np.concatenate([getattr(s, k) for s in images])
                              for k in ("nodes", "bits", "twins"))
        return self._similarities(query, self._row[nodes], bits, twins,
                                  np.array([len(s) for s in images], np.int64), factor)

    def similarities_stored(self, query: Signatures, words: np.ndarray, bits: np.ndarray, twins: np.ndarray,
                            sizes: np.ndarray, factor: np.ndarray) -> np.ndarray:
        """:meth:`similarities` of images given by the arrays a database stores of them, one
        image after another (leaf ``words``, signature ``bits``, ``twins``; ``sizes[k]`` features
        the k-th): what a database reads of its candidates, without a :class:`Signatures` each."""
        return self._similarities(query, self._word_row[np.asarray(words)],
                                  np.ascontiguousarray(bits, np.uint64), np.asarray(twins, np.float32),
                                  sizes, factor)

    def _similarities(self, query: Signatures, rows: np.ndarray, bits: np.ndarray, twins: np.ndarray,
                      sizes: np.ndarray, factor: np.ndarray) -> np.ndarray:
        """:meth:`similarities` of images whose features' comparison ``rows`` are known."""
        if not len(sizes):
            return np.zeros(0)
        weight = np.asarray(factor)[self._nodes].astype(np.float64) ** 2  # per row: only these nodes
        qrow = self._row[query.nodes]
        order = np.argsort(qrow, kind="stable")
        qstart = np.searchsorted(qrow[order], np.arange(len(self._nodes) + 1)).astype(np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        sums = kernels.hamming_votes(qstart, query.bits[order], rows, bits, offsets, weight,
                                     self._by_distance)
        own = kernels.row_sums(weight, rows, twins, offsets)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = sums / np.sqrt(own * float(weight[qrow] @ query.twins))
        return np.where(np.isfinite(out), out, 0.0)


def blend(embedded: Mapping[int, float], scores: Mapping[int, float], weight: float) -> dict[int, float]:
    """``(h + weight * s) / (1 + weight)`` for each id of ``embedded`` (h: its embedding
    similarity, s: its bag-of-words score): 1 for the same image under the l1 score."""
    return {i: (h + weight * scores[i]) / (1.0 + weight) for i, h in embedded.items()}


#: Fewer shortlisted candidates than this tell too little of what an unrelated image scores: the
#: :class:`Fusion` then takes 0 for it (and a spread of 1), the plain blend.
FUSION_MIN = 8


@dataclass(frozen=True)
class Fusion:
    """One query's score from a shortlisted image's embedding similarity ``h`` and bag-of-words
    score ``s``: each standardised against the shortlist, less its median over its median absolute
    deviation (a shortlist is mostly images unrelated to the query: how far a candidate stands out
    of them, the local contrast normalisation SeqSLAM applies to its rows), then summed with
    ``weight`` on ``s`` and divided by what a perfect match (h = s = 1) sums to: 1 for the same
    image under every score, about 0 for a typical candidate. Standardising matters because the
    two spread so differently: a bag-of-words score that unrelated images reach by 0.075 ± 0.005,
    an embedding similarity by 0.003 ± 0.0005 (landmarks+d), so that a raw sum ranks by the noise of
    the first (docs/tuning.md)."""

    h_median: float
    h_spread: float
    s_median: float
    s_spread: float
    weight: float

    @classmethod
    def of(cls, h: np.ndarray, s: np.ndarray, weight: float) -> Fusion:
        """The fusion a shortlist with similarities ``h`` and scores ``s`` sets."""
        return cls(*_standard(np.asarray(h, np.float64)), *_standard(np.asarray(s, np.float64)), weight)

    def __call__(self, h: np.ndarray | float, s: np.ndarray | float) -> np.ndarray:
        """The fused score of similarities ``h`` and scores ``s`` (arrays broadcast)."""
        def z(x, median, spread):
            return (np.asarray(x, np.float64) - median) / spread

        best = z(1.0, self.h_median, self.h_spread) + self.weight * z(1.0, self.s_median, self.s_spread)
        return (z(h, self.h_median, self.h_spread) + self.weight * z(s, self.s_median, self.s_spread)) / best


def _standard(x: np.ndarray) -> tuple[float, float]:
    """Median and median absolute deviation of ``x``; (0, 1) when they cannot be told: fewer
    than :data:`FUSION_MIN` values, no spread, or a median no lower than a perfect match's 1."""
    if len(x) < FUSION_MIN:
        return 0.0, 1.0
    median = float(np.median(x))
    spread = float(np.median(np.abs(x - median)))
    if spread <= 1e-12 or median >= 1.0:
        return 0.0, 1.0
    return median, spread
