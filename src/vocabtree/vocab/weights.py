"""The word weights a vocabulary carries: the idf of every tree node over the vocabulary's own
training images, as DBoW2's vocabularies carry theirs (Gálvez-López & Tardós 2012). A loop
detector scoring with them weighs each word the same from its first frame to its last, so no frame
re-reads the postings when another comes (:class:`~vocabtree.loops.LoopDetector`'s default)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..index.weights import idf

if TYPE_CHECKING:
    from .tree import Vocabulary


def training_weights(vocabulary: Vocabulary, rows: np.ndarray, owners: np.ndarray,
                     n_items: int) -> np.ndarray | None:
    """``ln(N / N_t)`` of every node ``t`` over the ``N = n_items`` training images, ``N_t`` of
    which have a descriptor in ``rows`` (the training sample; ``owners``: the image of each row)
    whose path, quantised as a database quantises, passes through ``t``: float64, one per node
    (the root 0; a node no sampled row reaches ``ln N``). Exact when the sample kept every
    descriptor; otherwise counted on the sampled ones. None with fewer than two images."""
    if n_items < 2 or len(rows) == 0:
        return None
    n = vocabulary.n_nodes
    node = vocabulary.nodes_at(vocabulary.quantize(rows), 0).astype(np.int64)
    owner = np.asarray(owners, np.int64)
    met = []  # (image, node) of every step of every path; leaves lie at several depths
    while len(node):
        met.append(np.unique(owner * n + node))
        up = vocabulary.level[node] > 1
        node, owner = vocabulary.parent[node[up]].astype(np.int64), owner[up]
    df = np.bincount(np.unique(np.concatenate(met)) % n, minlength=n)
    out = idf(df, n_items).astype(np.float64)
    out[0] = 0.0
    return out


def node_idf(vocabulary: Vocabulary) -> np.ndarray | None:
    """The vocabulary's idf of every node (float32) as a database or a loop detector scores with
    it, or None when it carries no weights. A DBoW file weighs its leaves only (inner nodes 0):
    an inner node gets the least weight of its children (it is at least as common as the most
    common of them)."""
    w = vocabulary.node_weight
    if w is None or not np.any(w[1:] > 0):
        return None
    out = np.asarray(w, np.float64).copy()
    inner = vocabulary.n_children > 0
    if not np.any(out[1:][inner[1:]] > 0):  # DBoW's: fill the inner nodes from the leaves up
        out[inner] = np.inf
        for level in range(int(vocabulary.level.max()), 1, -1):
            nodes = np.nonzero(vocabulary.level == level)[0]
            np.minimum.at(out, vocabulary.parent[nodes], out[nodes])
        out[0] = 0.0
    return out.astype(np.float32)
