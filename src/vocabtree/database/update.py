"""Vocabulary update: retrain on the database's descriptors (those it stores, with ``keypoints="full"``
or binary features: no image is read; the default compact store keeps match codes instead, so its
images are read again, checked by sha256), re-quantise every feature, and switch to the new
vocabulary and index in one commit. Readers keep the
previous generation until they refresh; a crash before the commit leaves the database as it was.

Also whole-image descriptors for a database made without them (``vocabtree add-whole``): every
image read again (where ``add`` found it, or its kept bytes) and described, each keypoint file
written again with the descriptors beside its arrays, and one commit that switches the rows to
the new files and marks the generation as holding them."""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..config import AddConfig, FeatureConfig, TreeConfig, default, updated
from ..errors import Error, FormatError, ImageError, ParameterError, describe
from ..features import Features, decode, extract_many, extractor, read_bytes
from ..index import InvertedFile
from ..progress import progress
from ..storage import ImageRow
from ..storage.manifest import share_file
from ..vocab import Vocabulary
from .catalogue import Catalogue
from .core import Core
from .stored import WHOLE_ARRAYS, StoredFeatures, keypoint_arrays, with_signatures

#: Where each image's keypoint rows are after a re-quantisation: (id, file name, offset).
Moved = list[tuple[int, str, int]]


def tree_config(old: Vocabulary, config: TreeConfig | None, changes: dict) -> TreeConfig:
    """The retraining's settings: ``config`` with ``changes``, by default the current tree's
    branching and depth."""
    return updated(config or TreeConfig(branching=old.branching, depth=old.depth), TreeConfig, changes)


def train_on(descriptors: Iterable[np.ndarray], total: int, config: TreeConfig, feature: FeatureConfig,
             show_progress: bool | None) -> tuple[Vocabulary, float]:
    """A vocabulary trained on a stream of stored descriptor arrays, and the seconds it took."""
    t0 = time.perf_counter()
    voc = Vocabulary.train(progress(descriptors, total=total, desc="sample", enabled=show_progress),
                           config, feature=feature, show_progress=show_progress)
    return voc, time.perf_counter() - t0


def figures(images: int, old: Vocabulary, voc: Vocabulary, train_s: float, requantise_s: float,
            read_images: bool) -> dict:
    """What an update reports; ``descriptors``: where they came from, ``"stored"`` or ``"images"``
    (a compact store's, extracted again)."""
    return {"images": images, "words_before": old.n_words, "words": voc.n_words,
            "sample": voc.meta["n_train_descriptors"], "train_s": round(train_s, 2),
            "requantise_s": round(requantise_s, 2), "descriptors": "images" if read_images else "stored"}


class VocabularyUpdate:
    """The vocabulary-update part: ``update_vocabulary``, the two halves a sharded database runs
    shard by shard, and ``add_whole``."""

    def __init__(self, core: Core, catalogue: Catalogue, stored: StoredFeatures) -> None:
        self.core, self.catalogue, self.stored = core, catalogue, stored

    def update_vocabulary(self, config: TreeConfig | None = None, *, show_progress: bool | None = None,
                          quantize: Callable | None = None, **changes) -> dict:
        """Retrain the vocabulary on the descriptors the database stores (a compact store's: its
        images read again), re-quantise every feature and switch to the new vocabulary and index
        in one commit.

        ``config`` (:class:`TreeConfig`; keyword ``changes`` such as ``sample=``, ``seed=``)
        defaults to the current tree's branching and depth. Readers keep querying the previous
        generation until they refresh; a crash before the commit leaves the database as it was.
        Image ids, paths and everything else stay. ``quantize(voc)`` gives a function from a list
        of descriptor arrays to their word ids that runs elsewhere
        (:func:`vocabtree.distributed.dask_quantize`); default: here. Returns the figures.
        """
        self.core.writable()
        old = self.core.vocabulary
        rows = self.training_rows()
        voc, train_s = train_on(self.stored_descriptors(rows), len(rows), tree_config(old, config, changes),
                                old.feature, show_progress)
        t1 = time.perf_counter()
        self.switch_vocabulary(voc, show_progress=show_progress, quantize=quantize and quantize(voc))
        return figures(len(rows), old, voc, train_s, time.perf_counter() - t1, self.stored.compact)

    def training_rows(self) -> list[ImageRow]:
        """The rows of the images with features, checked to store their descriptors."""
        st = self.core.writable()
        if st.root is None:
            raise ParameterError("an in-memory database cannot update its vocabulary")
        rows = [r for r in st.catalog.rows() if r.n_features]
        if not rows:
            raise Error(f"{st.where}: the database holds no features to train on")
        if "desc" not in self.stored.keypoints_of(rows[0]) and not self.stored.compact:
            raise FormatError(describe(st.where, "format version 1 stores no descriptors; rebuild it"))
        return rows

    def stored_descriptors(self, rows: Iterable[ImageRow]) -> Iterator[np.ndarray]:
        """The stored descriptors of each row's image, restored to the extractor's form (a
        compact store's from its images, read again)."""
        if self.stored.compact:
            return (f.descriptors for _, f in self.reextracted(list(rows)))
        ex = extractor(self.core.vocabulary.feature.kind)
        return (ex.restored(self.stored.keypoints_of(r)["desc"]) for r in rows)

    def reextracted(self, rows: list[ImageRow]) -> Iterator[tuple[ImageRow, Features]]:
        """Each row's features extracted again from its image (on all cores): what a compact
        store, which keeps no descriptors, re-quantises. The image must be where ``add`` found
        it (or kept by the database) and unchanged, giving the features it gave then."""
        sources = [self.catalogue.locate(row.id) for row in rows]
        for row, (src, r) in zip(rows, extract_many(sources, self.core.vocabulary.feature), strict=True):
            if isinstance(r, ImageError):
                raise Error(f"{r}; a compact database reads its images again to update its vocabulary")
            if r.sha256 != row.sha256:
                raise Error(describe(src, "changed since it was added (a compact database reads its images "
                                          "again to update its vocabulary)"))
            n = 0 if r.features is None else len(r.features)
            if r.features is None or n != row.n_features:
                raise Error(describe(src, f"gives {n} features, the database holds {row.n_features} "
                                          "(extracted by another OpenCV?)"))
            yield row, r.features

    def clone(self, dest: Path) -> None:
        """A copy of this database at ``dest`` (a new directory; a writer's), its files hard-linked:
        what a sharded update re-quantises while the original stays as it was."""
        self.core.writable().clone(dest)

    def switch_vocabulary(self, voc: Vocabulary, *, show_progress: bool | None = None,
                          quantize: Callable | None = None, vocabulary_file: Path | None = None) -> None:
        """Re-quantise every stored feature with ``voc`` and commit the new index and vocabulary
        in one generation (``vocabulary_file``: an existing file of ``voc`` to link instead of
        writing another copy)."""
        st = self.core.writable()
        rows = st.catalog.rows()
        inv, names, moved = self._requantised(voc, rows, show_progress, quantize)
        vocab_name = st.write_vocabulary(voc.save if vocabulary_file is None else
                                         lambda dest: share_file(vocabulary_file, dest))
        try:
            st.commit(names, st.write_arrays("state", inv.state_arrays()), moved=moved,
                      vocabulary=vocab_name)
        except BaseException:
            self.core.load_index()
            raise
        self.core.vocabulary, self.core.inverted, self.core.segment_names = voc, inv, names
        self.core.vocabulary_name = vocab_name
        self.core.caches.forget()

    def _requantised(self, voc: Vocabulary, rows: list[ImageRow], show_progress: bool | None,
                     quantize: Callable | None = None) -> tuple[InvertedFile, list[str], Moved]:
        """Every stored feature quantised by ``voc``: the new index (same ids, dead slots stay
        dead), the names of its segment, and where each image's keypoint rows now are."""
        st, inv = self.core.st, self.core.inverted
        empty = (np.zeros(0, np.int32), np.zeros(0, np.uint16))
        bows = [empty] * inv.n_slots
        ex, beam, size = extractor(voc.feature.kind), self.core.config.beam, default(AddConfig, "batch_size")
        moved: Moved = []
        for start in progress(range(0, len(rows), size), total=-(-len(rows) // size), desc="re-quantise",
                              enabled=show_progress):
            part = rows[start:start + size]
            if self.stored.compact:  # no descriptors kept: the images' features again
                feats = [f for _, f in self.reextracted(part)]
                descs = [f.descriptors for f in feats]
            else:
                kps = [dict(self.stored.keypoints_of(r)) for r in part]
                descs = [ex.restored(kp["desc"]) for kp in kps]
            words = quantize(descs) if quantize else [voc.quantize(d, beam) for d in descs]
            for r, w in zip(part, words, strict=True):
                bows[r.id] = voc.bag(w, self.core.config.score_levels)
            if self.stored.compact:
                arrays = keypoint_arrays(feats, words, voc, True)
            else:
                for kp, w in zip(kps, words, strict=True):
                    kp["words"] = np.asarray(w, np.int32)
                kps = [with_signatures(kp, voc) for kp in kps]
                arrays = {k: np.concatenate([kp[k] for kp in kps]) for k in kps[0]}
            name = st.write_arrays("kp", arrays)
            offsets = np.concatenate([[0], np.cumsum([r.n_features for r in part])[:-1]])
            moved += [(r.id, name, int(o)) for r, o in zip(part, offsets, strict=True)]
        new = InvertedFile(voc.n_nodes, self.core.config.weighting)
        new.add(bows)
        dead = np.flatnonzero(~inv.alive)
        if len(dead):
            new.remove(dead, [empty] * len(dead))
        new.refresh()
        return new, [st.write_arrays("seg", new.segments[0].arrays())], moved

    def add_whole(self, *, image_root: str | os.PathLike | None = None,
                  show_progress: bool | None = None) -> int:
        """Give every image its whole-image descriptor (``IndexConfig.whole``), its file looked up
        as :meth:`locate` does; returns how many were described (0 when the database holds them
        already). Raises :class:`Error` naming an
        image that can no longer be read or has changed since it was added."""
        st = self.core.writable()
        if self.core.config.whole:
            return 0
        whole = self.core.vocabulary.whole
        by_file: dict[str, list[ImageRow]] = {}
        for r in st.catalog.rows():
            by_file.setdefault(r.keypoints, []).append(r)
        moved = []
        with ThreadPoolExecutor() as pool:
            for name, rows in progress(by_file.items(), total=len(by_file), desc="describe",
                                       enabled=show_progress):
                vectors = list(pool.map(lambda r: whole.describe(self._gray_again(r, image_root)), rows))
                arrays = {k: v for k, v in self.stored.keypoint_file(name).items() if k not in WHOLE_ARRAYS}
                arrays |= {"whole_ids": np.array([r.id for r in rows], np.int64), "whole": np.stack(vectors)}
                new = st.write_arrays("kp", arrays)
                moved += [(r.id, new, r.kp_offset) for r in rows]
        st.commit(self.core.segment_names, st.generation["state"], moved=moved, whole=True)
        self.core.follow(st.generation)
        self.core.caches.forget()
        return len(moved)

    def _gray_again(self, row: ImageRow, image_root: str | os.PathLike | None) -> np.ndarray:
        """An indexed image read again, refused when its bytes changed since it was added."""
        src = self.catalogue.locate(row.id, image_root)
        data = read_bytes(src)
        if row.sha256 and hashlib.sha256(data).hexdigest() != row.sha256:
            raise Error(describe(src, "changed since it was added; its whole-image descriptor would "
                                      "describe another picture"))
        try:
            return decode(data, src, self.core.vocabulary.feature.max_pixels)
        except ImageError as e:
            raise Error(str(e)) from None
