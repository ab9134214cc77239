"""A database's life cycle: create, open, close, follow other processes' commits, map the current
generation's index, and its idf and figures. The other jobs (:mod:`.catalogue`, :mod:`.stored`,
:mod:`.writes`, :mod:`.update`) build on this class; :class:`~vocabtree.database.Database` joins them."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..config import AddConfig, IndexConfig, default, from_dict
from ..errors import Error, FormatError, ParameterError, ReadOnly, describe
from ..index import InvertedFile, Segment
from ..storage import Store
from ..storage.store import disk_usage, now
from ..vocab import Vocabulary
from .caches import FeatureCaches


class DatabaseCore:
    """One database directory (or an in-memory one) opened: its store, vocabulary and index."""

    index: InvertedFile

    def __init__(self, st: Store, vocabulary: Vocabulary, idf: np.ndarray | None = None) -> None:
        self._store: Store | None = st
        self.vocabulary = vocabulary
        # headers older than score levels and beams scored leaves only, with a greedy descent
        self.config = from_dict(IndexConfig, {"score_levels": 1, "beam": 1, "keypoints": "full", **st.header,
                                              **({"whole": True} if st.generation.get("whole") else {})})
        self._idf = idf
        self._caches = FeatureCaches()
        self._pool: ThreadPoolExecutor | None = None
        self._vocabulary_name = st.generation.get("vocabulary")
        self._segment_names: list[str] = []
        self._load_index()

    # ------------------------------------------------------------------ state

    @property
    def _st(self) -> Store:
        if self._store is None:
            raise ReadOnly("database is closed")
        return self._store

    def _alive(self) -> None:
        self._st  # noqa: B018 - raises when closed

    def _writable(self) -> Store:
        st = self._st
        if not st.writable:
            raise ReadOnly(describe(st.where, "opened read-only; use Database.open(path, writable=True)"))
        return st

    @property
    def path(self) -> Path | str:
        """The database directory (``"<memory>"`` for an in-memory database)."""
        return self._st.where

    @property
    def n_shards(self) -> int:
        """One: a plain database is its own single shard."""
        return 1

    def __len__(self) -> int:
        self._alive()
        return self.inverted.n_images

    def __repr__(self) -> str:
        if self._store is None:
            return f"{type(self).__name__}(closed)"
        return (f"{type(self).__name__}({str(self.path)!r}, images={len(self)}, "
                f"words={self.vocabulary.n_words}, feature={self.vocabulary.feature.kind!r})")

    @property
    def vocabulary_digest(self) -> str:
        """The content hash of this database's vocabulary (as recorded at creation, or of the
        one an update made)."""
        if self._st.generation.get("vocabulary"):
            return self.vocabulary.digest
        return self._st.header.get("vocabulary", {}).get("sha256") or self.vocabulary.digest

    def differences(self, vocabulary: Vocabulary | str | os.PathLike | None = None,
                    **settings) -> list[tuple[str, object, object]]:
        """``(setting, this database's value, given value)`` for each given :class:`IndexConfig`
        setting (and ``vocabulary``, compared by content hash) that differs from what this
        database was created with; None values are not compared."""
        return differences(self.config, self.vocabulary_digest, vocabulary, settings)

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Release files, lock and threads; any later call raises :class:`vocabtree.Error`."""
        if self._store is not None:
            self._store.close()
            self._store = None
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._caches.forget()

    def destroy(self) -> None:
        """Delete this database from disk and close it (a writer only; an in-memory one is
        just closed): what an ``add`` that created a database and indexed nothing does."""
        if self._st.root is not None:
            self._st.destroy()
        self.close()

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="vocabtree")
        return self._pool

    # ------------------------------------------------------------------ following commits

    def refresh(self) -> bool:
        """Pick up what other processes committed since this one read; returns whether it changed."""
        st = self._st
        latest = st.catalog.generation()
        if latest["number"] == st.generation["number"]:
            return False
        self._follow(latest)
        self._load_index()
        return True

    def _follow(self, generation: dict) -> None:
        """Take ``generation`` as current, with its vocabulary when an update changed it."""
        st = self._st
        st.generation = generation
        if generation.get("whole") and not self.config.whole:  # add-whole described every image
            self.config = replace(self.config, whole=True)
        if generation.get("vocabulary") != self._vocabulary_name:
            self.vocabulary = current_vocabulary(st)
            self._vocabulary_name = st.generation.get("vocabulary")
            self._caches.forget()

    def _load_index(self) -> None:
        """Map the current generation's arrays; a reader racing a writer's commit retries."""
        st = self._st
        for attempt in range(3):
            try:
                return self._map_generation()
            except FormatError:
                if st.writable or attempt == 2:
                    raise
                latest = st.catalog.generation()
                if latest == st.generation:
                    raise  # really damaged, not superseded
                self._follow(latest)

    def _map_generation(self) -> None:
        st = self._st
        gen = st.generation
        self._segment_names = list(gen["segments"])
        n_words = self.vocabulary.n_nodes
        segments = []
        for name in self._segment_names:
            try:
                segments.append(Segment.from_arrays(st.files.read(name), n_words))
            except ValueError as e:
                raise FormatError(describe(st.files.path(name), str(e))) from None
        if gen["state"] is None:
            self.inverted = InvertedFile(n_words, self.config.weighting, segments, idf=self._idf)
            return
        a = st.files.read(gen["state"])
        try:
            # stored norms follow the database's own idf; with another one they are recomputed
            norms = (a["norm1"], a["norm2"]) if self._idf is None else None
            self.inverted = InvertedFile(n_words, self.config.weighting, segments, a["n_features"],
                                      a["alive"], a["df"], norms=norms, idf=self._idf)
        except (KeyError, ValueError):
            raise FormatError(describe(st.files.path(gen["state"]), "damaged state file")) from None
        if len(self.inverted.df) != n_words:
            raise FormatError(describe(st.where, "index does not match its vocabulary"))

    def _bag(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.vocabulary.bag(words, self.config.score_levels)

    # ------------------------------------------------------------------ weights and figures

    def frequencies(self) -> tuple[int, np.ndarray]:
        """The images indexed and the document frequency of every index term (int64): what a
        collection of shards sums for its one idf."""
        self._alive()
        return self.inverted.n_images, self.inverted.df.astype(np.int64)

    def set_idf(self, idf: np.ndarray | None) -> None:
        """Score with this idf (one weight per tree node) instead of the one this database's own
        images give — a shard of a larger collection scores with the collection's; None goes back
        to its own. The image norms are recomputed from the postings (which are read once)."""
        self._alive()
        self._idf = None if idf is None else np.asarray(idf, np.float32)
        self._load_index()

    def idf(self) -> np.ndarray:
        """The current idf of every index term (tree node), float32: ``ln(N / N_t)`` over the N
        images indexed, N_t of which contain term t (or the fixed idf the database was made with)."""
        self._alive()
        return self.inverted.idf.copy()

    def info(self) -> dict:
        """Counts, sizes and parameters, JSON-ready."""
        st = self._st
        vocab_file = st.vocabulary_path() if st.root is not None else None
        cfg, inv = self.config, self.inverted
        return {
            "path": str(st.where), "format_version": st.header["format_version"], "images": inv.n_images,
            "words": self.vocabulary.n_words, "score_levels": cfg.score_levels, "beam": cfg.beam,
            "postings": inv.n_postings, "segments": len(inv.segments),
            "bytes_on_disk": 0 if st.root is None else disk_usage(st.root),
            "weighting": cfg.weighting, "score": cfg.score,
            "vocabulary": {**self.vocabulary.info(vocab_file), "sha256": self.vocabulary_digest,
                           "updated": bool(st.generation.get("vocabulary"))},
        }


def differences(config: IndexConfig, digest: str, vocabulary: Vocabulary | str | os.PathLike | None,
                settings: dict) -> list[tuple[str, object, object]]:
    """``(setting, value in config, given value)`` for each given setting that differs (None values
    are not compared), and the vocabulary by content hash against ``digest``."""
    out = [(k, getattr(config, k), v) for k, v in settings.items()
           if v is not None and v != getattr(config, k)]
    if vocabulary is not None:
        other = vocabulary if isinstance(vocabulary, Vocabulary) else Vocabulary.load(vocabulary)
        if other.digest != digest:
            out.append(("vocabulary", digest, other.digest))
    return out


def current_vocabulary(st: Store) -> Vocabulary:
    """The vocabulary of the store's generation; a reader racing an update's commit rereads the
    generation (the superseded vocabulary file is deleted by the commit)."""
    attempt = 0
    while True:
        try:
            return Vocabulary.load(st.vocabulary_path())
        except FormatError:
            latest, attempt = st.catalog.generation(), attempt + 1
            if st.writable or attempt == 3 or latest == st.generation:
                raise
            st.generation = latest


def open_store(path: str | os.PathLike, writable: bool, wait: float | None) -> tuple[Store, Vocabulary]:
    """A database directory's store and current vocabulary (``wait``: seconds for the writer lock,
    default :class:`AddConfig`'s)."""
    st = Store.open(path, writable=writable, wait=default(AddConfig, "wait") if wait is None else wait)
    try:
        return st, current_vocabulary(st)
    except Error:
        st.close()
        raise


def header(vocabulary: Vocabulary, config: IndexConfig) -> dict:
    """A new database's header: its index settings, feature settings and vocabulary summary.
    Score levels beyond the tree's depth are refused (the default is capped on shallower trees)."""
    if config.score_levels > max(vocabulary.depth, default(IndexConfig, "score_levels")):
        raise ParameterError(f"score_levels {config.score_levels} is more than the vocabulary tree's "
                             f"depth {vocabulary.depth}")
    return {
        "weighting": config.weighting,
        "score": config.score,
        "score_levels": config.score_levels,
        "beam": config.beam,
        "keypoints": config.keypoints,
        "whole": config.whole,
        "feature": vocabulary.feature.to_dict(),
        "vocabulary": {**vocabulary.info(), "sha256": vocabulary.digest},
        "created_at": now(),
    }
