"""The visual vocabulary: a hierarchical k-means tree (Nistér & Stewénius 2006).

A tree of branching ``b`` and depth ``L`` has up to ``b**L`` leaves, the visual words; a descriptor
is quantised by descending from the root, comparing it with the ``b`` children of the current node
at each level (``b*L`` distance computations). ``L = 1`` is flat k-means.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .. import kernels
from ..config import FeatureConfig, IndexConfig, TreeConfig, default, updated
from ..errors import ParameterError
from ..features.whole import WholeImage
from ..index import bag_of_words
from . import dbow
from . import train as training
from .arrays import TreeArrays
from .codes import MatchCodes
from .embedding import HammingEmbedding
from .weights import node_idf, training_weights

#: The tree level whose centres DenseVLAD aggregates on.
WHOLE_LEVEL = 2

#: The beam of :meth:`Vocabulary.quantize`: a database's (words quantised by hand match stored ones).
BEAM = default(IndexConfig, "beam")


class Vocabulary(TreeArrays):
    """A trained vocabulary tree. Build with :meth:`train`, read with :meth:`load`.

    Attributes: ``centres (n_nodes, d)`` float32 (float16 ones are widened on load), or uint8
    (binary descriptors, or SIFT trained with ``centres="uint8"``); row 0, the root, is unused;
    ``first_child``, ``n_children``, ``word_of`` (word id of a leaf, -1 for inner nodes),
    ``parent`` and ``level`` per node; ``feature`` (the :class:`FeatureConfig` used),
    ``branching``, ``depth``, ``n_words``, ``meta`` (training parameters). A tree imported from
    DBoW2/DBoW3/ORB-SLAM (:meth:`load` reads their files) also has ``node_weight`` and
    ``node_id`` per node and ``meta["dbow"]`` (k, L, scoring, weighting), and quantises as DBoW.
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        super().__init__(arrays, meta)
        self._embedding: HammingEmbedding | None = None
        self._codes: MatchCodes | None = None
        self._whole: WholeImage | None = None
        self._idf: np.ndarray | None = None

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
        collection need not fit in memory. Unreadable images are skipped, their one-line reasons
        listed in ``meta["skipped"]``. Same data
        and seed give the same tree, bit for bit.
        """
        config = updated(config, TreeConfig, changes)
        if isinstance(feature, FeatureConfig):
            feat = feature
        else:
            feat = FeatureConfig() if feature is None else FeatureConfig(kind=feature)
        arrays, meta, sample = training.fit(data, config, feat, show_progress)
        voc = cls(arrays, meta)
        voc.node_weight = training_weights(voc, sample.sample(), sample.owners[: sample.filled],
                                           meta["n_train_items"])
        return voc

    # ------------------------------------------------------------------ use

    def quantize(self, descriptors: np.ndarray, beam: int = BEAM) -> np.ndarray:
        """Word id (int32) of each descriptor row, by tree descent; ``descriptors`` ``(n, d)``
        float32 or uint8 as the vocabulary's feature kind has them.

        The default beam is a database's (:class:`IndexConfig`), so words quantised by hand are
        those a database stores. ``beam=1`` is greedy descent (b comparisons a level), the first
        of equally near children winning, as in DBoW2 (an imported tree's word ids are DBoW's;
        float ones compare DBoW3's integer-truncated distances). A wider beam expands the
        ``beam`` nearest nodes of every level and returns the nearest leaf reached: ``beam``
        times the work, fewer descent errors (on the corridor frames beam 3 lifted recall@1 by
        about 0.1).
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
            if self.dbow is not None and not self.binary:
                return kernels.descend_dbow(*args)
            return kernels.descend(*args)
        return kernels.descend_beam(*args, beam, int(self.n_children.max()))

    def transform(self, descriptors: np.ndarray) -> dict[int, float]:
        """DBoW2's ``transform``: the bag-of-words vector of an image's descriptors as
        ``{word_id: weight}``, with this tree's node weights, weighting and normalisation (an
        imported tree; a vocabtree-trained one has no word weights)."""
        if self.node_weight is None:
            raise ParameterError("this vocabulary has no word weights (DBoW's idf): transform needs "
                                 "one imported from DBoW2/DBoW3/ORB-SLAM, or exported with a "
                                 "database's idf (vocabtree export-vocab --database)")
        _, _, scoring, weighting = self._dbow_header()
        word_weight = self.node_weight[self._leaves()]
        return dbow.bow_vector(self.quantize(descriptors, beam=1), word_weight, weighting, scoring)

    def score(self, a: dict[int, float], b: dict[int, float]) -> float:
        """DBoW2's score of two :meth:`transform` vectors, with this tree's scoring type."""
        return dbow.score(a, b, self._dbow_header()[2])

    @property
    def idf(self) -> np.ndarray | None:
        """The word weights this vocabulary carries (float32, one per tree node: the idf over its
        training images, or a DBoW file's; :mod:`vocabtree.vocab.weights`), or None (a
        vocabulary trained on one image, or saved before it kept them). Made once, read-only."""
        if self._idf is None and self.node_weight is not None:
            self._idf = node_idf(self)
            if self._idf is not None:
                self._idf.setflags(write=False)
        return self._idf

    @property
    def embedding(self) -> HammingEmbedding | None:
        """The Hamming embedding of this vocabulary's float descriptors (None for binary ones)."""
        if self._embedding is None and HammingEmbedding.supports(self):
            self._embedding = HammingEmbedding(self)
        return self._embedding

    @property
    def codes(self) -> MatchCodes | None:
        """The match codes of this vocabulary's float descriptors (None for binary ones)."""
        if self._codes is None and MatchCodes.supports(self) and self.embedding is not None:
            self._codes = MatchCodes(self, self.embedding.rotation)
        return self._codes

    @property
    def whole(self) -> WholeImage:
        """How this vocabulary's databases describe whole images (:mod:`vocabtree.features.whole`):
        HOG, and for float descriptors DenseVLAD over the tree's second level (b² centres; the
        first level's b = 10 gave Stromovka 0.14 against the second's 0.29)."""
        if self._whole is None:
            level = min(WHOLE_LEVEL, int(self.level.max()))
            self._whole = WholeImage() if self.binary else WholeImage(
                np.ascontiguousarray(self.centres[self.level == level], np.float32),
                self.feature.kind == "rootsift")
        return self._whole

    def terms(self, words: np.ndarray, levels: int = default(IndexConfig, "score_levels")) -> np.ndarray:
        """Index terms of features with leaf ``words``: tree node ids, as Nistér & Stewénius score.

        Each feature contributes the nodes on its path that lie in the deepest ``levels`` levels
        of the tree (its leaf, the leaf's parent, ...), so that near misses of the greedy descent
        still meet at a coarser node. ``levels=1`` scores leaves only; the default is a
        database's (:class:`IndexConfig` ``score_levels``).
        """
        node = self.nodes_at(words, 0)
        lowest = max(1, self.depth - levels + 1)
        out = [node]
        for _ in range(levels - 1):
            node = node[self.level[node] > lowest]  # the root (level 0) is never a term
            node = self.parent[node]
            out.append(node)
        return np.concatenate(out).astype(np.int32)

    def bag(self, words: np.ndarray, levels: int = default(IndexConfig, "score_levels")
            ) -> tuple[np.ndarray, np.ndarray]:
        """The bag of words of features with leaf ``words``: their index terms (:meth:`terms`)
        and how often each occurs, what the inverted file stores and a query votes with."""
        return bag_of_words(self.terms(np.asarray(words, np.int32), levels))

    def nodes_at(self, words: np.ndarray, levels_up: int) -> np.ndarray:
        """Node of each leaf word at tree level ``max(1, depth - levels_up)`` (the leaf itself when
        it is shallower): the direct index that verification matches features within."""
        return self.node_table(levels_up)[np.asarray(words)]

    def node_table(self, levels_up: int) -> np.ndarray:
        """:meth:`nodes_at` of every word (int32, by word id; made once a level, read-only): what
        the embedding and the match codes keep instead of the vocabulary itself, which holds them
        (no reference cycle, so a vocabulary is freed as soon as it is dropped, not at the next
        full garbage collection: a service's writer loads one at every upload)."""
        target = max(1, self.depth - levels_up)
        table = self._node_at.get(target)
        if table is None:  # once per level: every word's node, climbed in at most depth steps
            table = self._leaves().copy()
            while (up := self.level[table] > target).any():
                table = np.where(up, self.parent[table], table).astype(np.int32)
            table.setflags(write=False)
            self._node_at[target] = table
        return table

    # ------------------------------------------------------------------ files








