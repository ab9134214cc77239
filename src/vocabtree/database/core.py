"""A database's core part: its store, vocabulary and settings, and the inverted file of the current
generation — the life cycle (open, close, follow other processes' commits, map the generation's
index) and the scoring role (document frequencies, idf, every image's score). The other parts
(:mod:`.catalogue`, :mod:`.stored`, :mod:`.writes`, :mod:`.update`) are given this one;
:class:`~vocabtree.database.Database` holds them all."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..config import AddConfig, IndexConfig, QueryConfig, default, from_dict, updated
from ..errors import Error, FormatError, ParameterError, ReadOnly, describe
from ..index import InvertedFile, Segment, weights
from ..storage import Store
from ..storage.store import disk_usage, now
from ..vocab import Vocabulary
from .caches import FeatureCaches


class Core:
    """One database directory (or an in-memory one) opened: its store, vocabulary and index, and
    what its parts share (the feature caches, the thread pool)."""

    inverted: InvertedFile

    def __init__(self, st: Store, vocabulary: Vocabulary, idf: np.ndarray | None = None) -> None:
        self._store: Store | None = st
        self.vocabulary = vocabulary
        # headers older than score levels and beams scored leaves only, with a greedy descent
        self.config = from_dict(IndexConfig, {"score_levels": 1, "beam": 1, "keypoints": "full", **st.header,
                                              **({"whole": True} if st.generation.get("whole") else {})})
        #: the fixed idf of a database weighed by its vocabulary (None: its images' own)
        self.own_idf = vocabulary_idf(vocabulary, st.where) if self.config.idf == "vocabulary" else None
        self._idf = self.own_idf if idf is None else idf
        self.caches = FeatureCaches()
        self._pool: ThreadPoolExecutor | None = None
        #: the vocabulary file of the generation read (None: the one the database was made with)
        self.vocabulary_name = st.generation.get("vocabulary")
        #: the segment files of the index as mapped
        self.segment_names: list[str] = []
        self.load_index()

    # ------------------------------------------------------------------ state

    @property
    def st(self) -> Store:
        """The open store; raises :class:`ReadOnly` once closed."""
        if self._store is None:
            raise ReadOnly("database is closed")
        return self._store

    def alive(self) -> None:
        """Raise :class:`ReadOnly` when the database is closed."""
        self.st  # noqa: B018 - raises when closed

    def writable(self) -> Store:
        """The store, which must hold the writer lock."""
        st = self.st
        if not st.writable:
            raise ReadOnly(describe(st.where, "opened read-only; use Database.open(path, writable=True)"))
        return st

    @property
    def path(self) -> Path | str:
        """The database directory (``"<memory>"`` for an in-memory database)."""
        return self.st.where

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._store is None

    def __len__(self) -> int:
        self.alive()
        return self.inverted.n_images

    @property
    def vocabulary_digest(self) -> str:
        """The content hash of this database's vocabulary (as recorded at creation, or of the
        one an update made)."""
        if self.st.generation.get("vocabulary"):
            return self.vocabulary.digest
        return self.st.header.get("vocabulary", {}).get("sha256") or self.vocabulary.digest

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Release files, lock and threads; any later call raises :class:`vocabtree.Error`."""
        if self._store is not None:
            self._store.close()
            self._store = None
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self.caches.forget()

    def destroy(self) -> None:
        """Delete this database from disk and close it (a writer only; an in-memory one is
        just closed): what an ``add`` that created a database and indexed nothing does."""
        if self.st.root is not None:
            self.st.destroy()
        self.close()

    def executor(self) -> ThreadPoolExecutor:
        """The threads verification runs on (made at first use, one a core)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="vocabtree")
        return self._pool

    # ------------------------------------------------------------------ following commits

    def refresh(self) -> bool:
        """Pick up what other processes committed since this one read; returns whether it changed."""
        st = self.st
        latest = st.catalog.generation()
        if latest["number"] == st.generation["number"]:
            return False
        self.follow(latest)
        self.load_index()
        return True

    def follow(self, generation: dict) -> None:
        """Take ``generation`` as current, with its vocabulary when an update changed it."""
        st = self.st
        st.generation = generation
        if generation.get("whole") and not self.config.whole:  # add-whole described every image
            self.config = replace(self.config, whole=True)
        if generation.get("vocabulary") != self.vocabulary_name:
            self.vocabulary = current_vocabulary(st)
            self.vocabulary_name = st.generation.get("vocabulary")
            self.caches.forget()

    def load_index(self) -> None:
        """Map the current generation's arrays; a reader racing a writer's commit retries."""
        st = self.st
        for attempt in range(3):
            try:
                return self._map_generation()
            except FormatError:
                if st.writable or attempt == 2:
                    raise
                latest = st.catalog.generation()
                if latest == st.generation:
                    raise  # really damaged, not superseded
                self.follow(latest)

    def _map_generation(self) -> None:
        st = self.st
        gen = st.generation
        self.segment_names = list(gen["segments"])
        n_words = self.vocabulary.n_nodes
        segments = []
        for name in self.segment_names:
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
            # (a collection's idf that is this database's own, one shard's, reads no postings)
            own = self._idf is None or same(self._idf, self.own_idf) or \
                np.array_equal(self._idf, weights.idf(a["df"], int(a["alive"].sum())))
            norms = (a["norm1"], a["norm2"]) if own else None
            self.inverted = InvertedFile(n_words, self.config.weighting, segments, a["n_features"],
                                      a["alive"], a["df"], norms=norms, idf=self._idf)
        except (KeyError, ValueError):
            raise FormatError(describe(st.files.path(gen["state"]), "damaged state file")) from None
        if len(self.inverted.df) != n_words:
            raise FormatError(describe(st.where, "index does not match its vocabulary"))

    def bag(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The index terms of a feature list's word ids and their counts (the score levels')."""
        return self.vocabulary.bag(words, self.config.score_levels)

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """Similarity (float32) of a query given as word ids to every image id; ``-inf`` for
        removed ids and, with ``max_id``, for the ids after it; ``unmatched`` (when given) for
        the images that share no term with the query."""
        self.alive()
        query = updated(None, QueryConfig, {"score": score, "stop_words": stop_words})
        return self.inverted.scores(*self.bag(words), query.score or self.config.score,
                                    query.stop_words, max_id, unmatched)

    # ------------------------------------------------------------------ weights and figures

    def frequencies(self) -> tuple[int, np.ndarray]:
        """Images indexed, and the document frequency of every index term (int64)."""
        self.alive()
        return self.inverted.n_images, self.inverted.df.astype(np.int64)

    def set_idf(self, idf: np.ndarray | None) -> None:
        """Score with this idf (one weight per tree node) instead of the one this database's own
        images give — a shard of a larger collection scores with the collection's; None goes back
        to its own. The image norms are recomputed from the postings (read once) unless it is the
        idf scored with already."""
        self.alive()
        new = self.own_idf if idf is None else np.asarray(idf, np.float32)
        if not same(new, self._idf):
            self._idf = new
            self.load_index()

    def idf(self) -> np.ndarray:
        """The current idf of every index term (tree node), float32: ``ln(N / N_t)`` over the N
        images indexed, N_t of which contain term t (or the fixed idf the database was made with)."""
        self.alive()
        return self.inverted.idf.copy()


def info(core: Core) -> dict:
    """A database's counts, sizes and parameters, JSON-ready."""
    st = core.st
    vocab_file = st.vocabulary_path() if st.root is not None else None
    cfg, inv = core.config, core.inverted
    return {
        "path": str(st.where), "format_version": st.header["format_version"], "images": inv.n_images,
        "words": core.vocabulary.n_words, "score_levels": cfg.score_levels, "beam": cfg.beam,
        "postings": inv.n_postings, "segments": len(inv.segments),
        "bytes_on_disk": 0 if st.root is None else disk_usage(st.root),
        "weighting": cfg.weighting, "score": cfg.score, "idf": cfg.idf,
        "vocabulary": {**core.vocabulary.info(vocab_file), "sha256": core.vocabulary_digest,
                       "updated": bool(st.generation.get("vocabulary"))},
    }


def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Whether two given idfs (None: the database's own) are the same."""
    return a is b or (a is not None and b is not None and np.array_equal(a, b))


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


def vocabulary_idf(vocabulary: Vocabulary, where: object) -> np.ndarray:
    """The word weights of a database weighed by its vocabulary (``IndexConfig.idf``)."""
    idf = vocabulary.idf
    if idf is None:
        raise ParameterError(describe(where, "idf 'vocabulary' needs a vocabulary that carries word "
                                             "weights (trained on two images or more since 2026-12-24, "
                                             "or a DBoW file's); train it again, or use idf 'images'"))
    return idf


def header(vocabulary: Vocabulary, config: IndexConfig) -> dict:
    """A new database's header: its index settings, feature settings and vocabulary summary.
    Score levels beyond the tree's depth are refused (the default is capped on shallower trees)."""
    if config.score_levels > max(vocabulary.depth, default(IndexConfig, "score_levels")):
        raise ParameterError(f"score_levels {config.score_levels} is more than the vocabulary tree's "
                             f"depth {vocabulary.depth}")
    if config.idf == "vocabulary":
        vocabulary_idf(vocabulary, "idf")
    return {
        "weighting": config.weighting,
        "score": config.score,
        "score_levels": config.score_levels,
        "beam": config.beam,
        "keypoints": config.keypoints,
        "whole": config.whole,
        "idf": config.idf,
        "feature": vocabulary.feature.to_dict(),
        "vocabulary": {**vocabulary.info(), "sha256": vocabulary.digest},
        "created_at": now(),
    }
