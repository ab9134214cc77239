"""A vocabulary tree's arrays and what is read from them alone: its file (vocabtree's own,
memory-mapped, and DBoW2/DBoW3/ORB-SLAM's), its content digest and its description.
:class:`~vocabtree.vocab.tree.Vocabulary` adds what uses the tree (quantisation, terms, the
embedding)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TypeVar

import numpy as np

from ..config import FeatureConfig
from ..errors import FormatError, ParameterError, describe
from ..features import extractor
from ..storage import container
from ..storage.store import kind_of, not_a
from . import dbow, dbow_files

MAGIC = container.VOCABULARY_MAGIC
T = TypeVar("T", bound="TreeArrays")


class TreeArrays:
    """The arrays of a trained tree (see :class:`~vocabtree.vocab.tree.Vocabulary` for their
    meaning) and its training metadata, and their files."""

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        #: float16 on disk (half the room), float32 for the descent kernels
        self.stored_centres = arrays["centres"]
        self.centres = arrays["centres"]
        if self.centres.dtype == np.float16:
            self.centres = self.centres.astype(np.float32)
        self.first_child = arrays["first_child"]
        self.n_children = arrays["n_children"]
        self.word_of = arrays["word_of"]
        self.parent = arrays["parent"]
        self.level = arrays["level"]
        #: DBoW's node weights (the idf of words) and original node ids, for imported trees
        self.node_weight: np.ndarray | None = arrays.get("node_weight")
        self.node_id: np.ndarray | None = arrays.get("node_id")
        self.meta = meta
        self.feature = FeatureConfig.stored(meta["feature"])
        self.branching = int(meta["branching"])
        self.depth = int(meta["depth"])
        self.n_words = int(meta["n_words"])
        self._leaf_node: np.ndarray | None = None
        self._node_at: dict[int, np.ndarray] = {}  # per target level: node of each word
        self._digest: str | None = None

    @property
    def binary(self) -> bool:
        """Binary descriptors (Hamming distance)."""
        return self.feature.binary

    @property
    def n_nodes(self) -> int:
        return int(len(self.centres))

    def _leaves(self) -> np.ndarray:
        """Node of each word id."""
        if self._leaf_node is None:
            leaf = np.empty(self.n_words, dtype=np.int32)
            nodes = np.nonzero(self.word_of >= 0)[0]
            leaf[self.word_of[nodes]] = nodes
            self._leaf_node = leaf
        return self._leaf_node

    def arrays(self) -> dict[str, np.ndarray]:
        out = {
            "centres": self.stored_centres, "first_child": self.first_child,
            "n_children": self.n_children, "word_of": self.word_of,
            "parent": self.parent, "level": self.level,
        }
        for name in ("node_weight", "node_id"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def save(self, path: str | os.PathLike) -> int:
        """Write the vocabulary to ``path`` (atomic); returns the size in bytes."""
        return container.write(path, MAGIC, self.arrays(), self.meta)

    @classmethod
    def load(cls: type[T], path: str | os.PathLike, feature: str | None = None) -> T:
        """Open a vocabulary file, recognised by content: vocabtree's own (memory-mapped: opening
        costs no parsing) or DBoW2/DBoW3/ORB-SLAM's (text, YAML, ``.yml.gz``, ``.dbow3``), whose
        feature kind is read from the descriptors unless ``feature`` names it."""
        if kind_of(path) != "vocabulary":
            if kind_of(path) == "other" and dbow_files.sniff(path) is not None:
                return cls.load_dbow(path, feature)
            raise FormatError(not_a(path, "vocabulary"))
        meta, arrays = container.read(path, MAGIC)
        try:
            voc = cls(arrays, meta)
        except (KeyError, TypeError, ValueError, ParameterError):
            raise FormatError(describe(path, "damaged vocabulary (missing arrays or parameters)")) from None
        if len(voc.first_child) != len(voc.centres) or voc.n_words != int((voc.word_of >= 0).sum()):
            raise FormatError(describe(path, "damaged vocabulary (inconsistent tree arrays)"))
        return voc

    @property
    def digest(self) -> str:
        """sha256 of the tree's content (arrays and feature settings): databases record it, and
        two vocabularies are the same when their digests are."""
        if self._digest is None:
            h = hashlib.sha256(json.dumps(self.feature.identity(), sort_keys=True).encode())
            for name, a in self.arrays().items():
                h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
                h.update(np.ascontiguousarray(a).data.cast("B"))
            self._digest = h.hexdigest()
        return self._digest

    def info(self, path: str | Path | None = None) -> dict:
        """Parameters of the vocabulary as a JSON-ready dict (with its file size, given ``path``)."""
        out = {
            "feature": self.feature.kind,
            "branching": self.branching,
            "depth": self.depth,
            "words": self.n_words,
            "nodes": self.n_nodes,
            "descriptor": f"{self.centres.shape[1]}x{'uint8' if self.binary else 'float32'}",
            "centres": str(self.stored_centres.dtype),
            "trained_on": self.meta.get("n_train_descriptors"),
            "seed": self.meta.get("seed"),
        }
        if self.dbow is not None:
            out["dbow"] = {"k": self.dbow["k"], "L": self.dbow["L"],
                           "scoring": dbow.SCORINGS[self.dbow["scoring"]],
                           "weighting": dbow.WEIGHTINGS[self.dbow["weighting"]]}
        if path is not None:
            out["bytes"] = os.path.getsize(path)
        return out

    @property
    def dbow(self) -> dict | None:
        """``{"k", "L", "scoring", "weighting"}`` (DBoW's enums) of an imported tree, else None."""
        return self.meta.get("dbow")

    def _dbow_header(self) -> tuple[int, int, int, int]:
        h = self.dbow or {}
        return (int(h.get("k", self.branching)), int(h.get("L", self.depth)),
                int(h.get("scoring", dbow.L1)), int(h.get("weighting", dbow.TF_IDF)))

    @classmethod
    def load_dbow(cls: type[T], path: str | os.PathLike, feature: str | None = None) -> T:
        """A DBoW2/DBoW3/ORB-SLAM vocabulary file (:func:`~vocabtree.vocab.dbow_files.read`) as
        a vocabulary; a tree that does not hold together is named with its file."""
        nodes = dbow_files.read(path)
        try:
            return cls.from_dbow(nodes, feature)
        except FormatError as e:
            raise FormatError(describe(path, f"{e}: a truncated or damaged file? (compare its size with "
                                             "the original's)")) from None

    @classmethod
    def from_dbow(cls: type[T], nodes: dbow_files.Nodes, feature: str | None = None) -> T:
        """A vocabulary of a DBoW tree (as :func:`vocabtree.vocab.dbow_files.read` gives it)."""
        arrays = dbow.to_arrays(nodes)
        kind = feature or dbow.feature_kind(nodes.descriptors)
        feat = FeatureConfig(kind=kind)
        if feat.binary != (nodes.descriptors.dtype == np.uint8):
            raise FormatError(f"{kind} descriptors are {'binary' if feat.binary else 'float'}, the "
                              f"vocabulary's are {nodes.descriptors.dtype}")
        size, have = extractor(kind).size, nodes.descriptors.shape[1]
        if size != have:
            unit = "bytes" if feat.binary else "values"
            raise FormatError(f"--feature {kind}: {kind} descriptors are {size} {unit}, this vocabulary's "
                              f"are {have}")
        meta = {"feature": feat.to_dict(), "branching": int(arrays["n_children"].max()),
                "depth": int(arrays["level"].max()), "n_words": len(nodes.words),
                "dbow": {"k": nodes.k, "L": nodes.L, "scoring": nodes.scoring,
                         "weighting": nodes.weighting}}
        return cls(arrays, meta)

    def save_dbow(self, path: str | os.PathLike, node_weight: np.ndarray | None = None,
                  compressed: bool = True) -> None:
        """Write the tree in DBoW's formats: ORB-SLAM text for a ``.txt`` path, else DBoW3
        binary. ``node_weight`` (the idf of each node, e.g. a database's) replaces the tree's own."""
        weight = self.node_weight if node_weight is None else np.asarray(node_weight, np.float64)
        if weight is None:
            raise ParameterError("this vocabulary has no word weights (idf), which DBoW needs: give "
                                 "a database's (vocabtree export-vocab --database DB)")
        if weight.shape != (self.n_nodes,):
            raise ParameterError(f"node weights of shape {weight.shape} for {self.n_nodes} nodes")
        nodes = dbow.to_nodes(self.arrays(), self._dbow_header(), weight, self.binary)
        if str(path).endswith(".txt"):
            dbow_files.write_text(nodes, path)
        else:
            dbow_files.write_binary(nodes, path, compressed)
