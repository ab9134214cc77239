"""DBoW2/DBoW3 trees as vocabtree arrays and back, and DBoW's bag-of-words vectors and scores.

A DBoW node has an id, a parent and an ordered list of children; a vocabtree tree stores each
node's children contiguously. Conversion keeps every child list in its order (DBoW's descent
takes the first of equally near children), the word ids, the node weights (the idf DBoW's
``transform`` multiplies by) and the original node ids, so exporting gives the same tree back.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import SCORES
from ..config import WEIGHTINGS as CONFIG_WEIGHTINGS
from ..errors import FormatError, ParameterError
from ..features import EXTRACTORS
from .dbow_files import Nodes

#: DBoW's ScoringType and WeightingType enums, by value: vocabtree's scores and weightings are
#: listed in DBoW's order, so the names are the config's.
SCORINGS, WEIGHTINGS = SCORES, CONFIG_WEIGHTINGS
TF_IDF, TF, IDF, BINARY = range(len(WEIGHTINGS))
L1, L2, CHI2, KL, BHATTACHARYYA, DOT = range(len(SCORINGS))
#: log of double epsilon, DBoW's stand-in for log(0) in the KL score.
LOG_EPS = math.log(np.finfo(np.float64).eps)
#: Feature kind of binary descriptors by length in bytes (float ones of 128 values are SIFT).
KIND_OF_BYTES = {e.size: e.name for e in EXTRACTORS.values() if e.binary}


def feature_kind(descriptors: np.ndarray) -> str:
    """The vocabtree feature kind whose descriptors look like these."""
    d = descriptors.shape[1]
    if descriptors.dtype == np.uint8:
        if d in KIND_OF_BYTES:
            return KIND_OF_BYTES[d]
    elif d == 128:
        return "sift"
    raise FormatError(f"descriptors of {d} {'bytes' if descriptors.dtype == np.uint8 else 'floats'} "
                      "match no feature vocabtree extracts (ORB 32 bytes, BRISK 64, AKAZE 61, SIFT "
                      "128 floats); name one with --feature")


def to_arrays(nodes: Nodes) -> dict[str, np.ndarray]:
    """The tree arrays of :class:`~vocabtree.vocab.tree.Vocabulary` (plus ``node_weight`` and
    ``node_id``) from a DBoW tree; children grouped by parent, in file order."""
    ids, parents = nodes.ids.astype(np.int64), nodes.parents.astype(np.int64)
    n = len(ids)
    if n == 0:
        raise FormatError("a tree without nodes")
    if (ids <= 0).any() or (np.diff(np.sort(ids)) == 0).any():
        raise FormatError("node ids must be distinct and above 0 (0 is the root)")
    pos = np.full(int(ids.max()) + 1, -1, dtype=np.int64)
    order = np.argsort(parents, kind="stable")  # siblings contiguous, in file order
    pos[ids[order]] = np.arange(1, n + 1)
    pos[0] = 0
    if (parents > ids.max()).any() or (pos[parents] < 0).any():
        raise FormatError("a node names a parent that is not in the tree")
    parent = np.concatenate([[-1], pos[parents[order]]]).astype(np.int32)
    own = np.concatenate([[0], ids[order]])  # DBoW id of each node, in array order
    count = np.bincount(parents, minlength=len(pos))  # children blocks: by parent DBoW id
    start = np.cumsum(count) - count
    n_children = count[own].astype(np.int32)
    first_child = np.where(n_children > 0, 1 + start[own], -1).astype(np.int32)
    level = _levels(parent)
    word_of = np.full(n + 1, -1, dtype=np.int32)
    words = nodes.words.astype(np.int64)
    if (words > ids.max()).any() or (words <= 0).any() or (pos[words] < 0).any():
        raise FormatError("a word names a node that is not in the tree")
    word_of[pos[words]] = np.arange(len(words), dtype=np.int32)
    leaves = n_children[1:] == 0
    if (word_of[1:] >= 0).sum() != len(words) or not np.array_equal(leaves, word_of[1:] >= 0):
        raise FormatError("the words are not exactly the leaves of the tree")
    d = nodes.descriptors[order]
    centres = np.concatenate([np.zeros((1, d.shape[1]), d.dtype), d])
    weight = np.concatenate([[0.0], nodes.weights[order]])
    node_id = np.concatenate([[0], ids[order]])
    return {"centres": np.ascontiguousarray(centres), "first_child": first_child, "n_children": n_children,
            "word_of": word_of, "parent": parent, "level": level,
            "node_weight": weight.astype(np.float64), "node_id": node_id.astype(np.int64)}


def _levels(parent: np.ndarray) -> np.ndarray:
    level = np.full(len(parent), -1, dtype=np.int64)
    level[0] = 0
    todo = np.arange(1, len(parent))
    while len(todo):
        known = level[parent[todo]] >= 0
        if not known.any():
            raise FormatError("the parent links form a cycle")
        level[todo[known]] = level[parent[todo[known]]] + 1
        todo = todo[~known]
    if level.max() > 127:
        raise FormatError(f"a tree {level.max()} levels deep; vocabtree holds at most 127")
    return level.astype(np.int8)


def to_nodes(arrays: dict[str, np.ndarray], header: tuple[int, int, int, int],
             node_weight: np.ndarray, binary: bool) -> Nodes:
    """The DBoW tree of vocabtree arrays (``header``: k, L, scoring, weighting), nodes in array
    order; node ids are the original ones when the arrays carry them, else node indices."""
    n = len(arrays["centres"])
    node_id = arrays.get("node_id")
    if node_id is None:
        node_id = np.arange(n, dtype=np.int64)
    parent = arrays["parent"].astype(np.int64)
    word_of = arrays["word_of"]
    leaves = np.nonzero(word_of >= 0)[0]
    words = np.empty(len(leaves), np.int64)
    words[word_of[leaves]] = node_id[leaves]
    centres = arrays["centres"][1:]  # every node but the root, siblings contiguous and in order
    return Nodes(*header, ids=node_id[1:], parents=node_id[parent[1:]],
                 weights=np.asarray(node_weight, dtype=np.float64)[1:],
                 descriptors=np.ascontiguousarray(centres if binary else centres.astype(np.float32)),
                 words=words)


# ------------------------------------------------------------------------------ bag of words

def bow_vector(words: np.ndarray, word_weight: np.ndarray, weighting: int, scoring: int) -> dict[int, float]:
    """DBoW's ``transform``: the BowVector of features with these word ids, as ``{word: value}``
    sorted by word. tf-idf and tf sum the word weight per occurrence, idf and binary take it once;
    words of weight 0 are left out; the vector is L1-normalised (L2 for the L2 score, none for
    the dot product), or divided by its number of words for tf weightings without normalisation."""
    words = np.asarray(words, dtype=np.int64)
    w = word_weight[words]
    keep = w > 0
    words, w = words[keep], w[keep]
    uniq, inverse = np.unique(words, return_inverse=True)
    if weighting in (TF_IDF, TF):
        values = np.zeros(len(uniq))
        np.add.at(values, inverse, w)  # in feature order, as DBoW adds them
    else:
        values = word_weight[uniq].astype(np.float64)
    norm = {L1: 1, CHI2: 1, KL: 1, BHATTACHARYYA: 1, L2: 2}.get(scoring)
    if norm is None:
        if weighting in (TF_IDF, TF) and len(values):
            values = values / float(len(values))
    elif len(values):
        total = 0.0
        for v in values.tolist():  # DBoW sums in word order
            total += abs(v) if norm == 1 else v * v
        if norm == 2:
            total = math.sqrt(total)
        if total > 0:
            values = values / total
    return dict(zip(uniq.tolist(), values.tolist(), strict=True))


def score(a: dict[int, float], b: dict[int, float], scoring: int) -> float:
    """DBoW's score of two BowVectors (as :func:`bow_vector` makes them)."""
    if scoring not in range(6):
        raise ParameterError(f"unknown DBoW scoring {scoring} (0..5: {', '.join(SCORINGS)})")
    common = sorted(a.keys() & b.keys())
    s = 0.0
    if scoring == KL:
        for word in sorted(a):
            v = a[word]
            if word in b:
                if v != 0 and b[word] != 0:
                    s += v * math.log(v / b[word])
            elif v != 0:
                s += v * (math.log(v) - LOG_EPS)
        return s
    for word in common:
        v, w = a[word], b[word]
        if scoring == L1:
            s += abs(v - w) - abs(v) - abs(w)
        elif scoring in (L2, DOT):
            s += v * w
        elif scoring == CHI2:
            if v + w != 0:
                s += v * w / (v + w)
        else:
            s += math.sqrt(v * w)
    if scoring == L1:
        return -s / 2.0
    if scoring == L2:
        return 1.0 if s >= 1 else 1.0 - math.sqrt(1.0 - s)
    if scoring == CHI2:
        return 2.0 * s
    return s
