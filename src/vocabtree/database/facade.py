"""``Database``: the one façade. Images in, ranked images out — features, vocabulary, inverted file
and store tied up. It is also the shard a :class:`~vocabtree.sharding.ShardedDatabase` holds.

A database is composed of parts, each given only the parts it uses: :attr:`Database.core` (store,
vocabulary, settings and the inverted file: life cycle and scoring), :attr:`~Database.catalogue`,
:attr:`~Database.stored` (stored features and verification), :attr:`~Database.writes` and
:attr:`~Database.updater` (the vocabulary update). The façade forwards the roles' calls to them
(:func:`forwarded`) and adds the query."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import AddConfig, IndexConfig, QueryConfig, default, updated
from ..errors import FormatError, NotFound, ParameterError, describe
from ..features import Features
from ..index import InvertedFile
from ..search import Hit, Query, Trace, ranked, search
from ..storage import Store
from ..storage.store import VOCABULARY, Exists, kind_of
from ..vocab import Vocabulary
from .catalogue import Catalogue
from .core import Core, differences, header, info, open_store
from .stored import StoredFeatures, VocabularyMoved
from .update import VocabularyUpdate
from .writes import Writer


def forwarded(part: str, cls: type, name: str) -> Callable[..., Any]:
    """A façade method that calls the method ``name`` of the part ``part`` (a ``cls``), with that
    method's signature and docstring."""
    @functools.wraps(getattr(cls, name))
    def call(self: Database, *args: Any, **kwargs: Any) -> Any:
        return getattr(getattr(self, part), name)(*args, **kwargs)

    return call


def shown(part: str, cls: type, name: str) -> property:
    """A façade property that reads the property ``name`` of the part ``part`` (a ``cls``)."""
    return property(lambda self: getattr(getattr(self, part), name), doc=getattr(cls, name).__doc__)


class Database:
    """An image database. Make one with :meth:`create` (on disk) or :meth:`memory`, reopen one
    with :meth:`open`."""

    def __init__(self, st: Store, vocabulary: Vocabulary, idf: np.ndarray | None = None) -> None:
        self.core = Core(st, vocabulary, idf)
        self.catalogue = Catalogue(self.core)
        self.stored = StoredFeatures(self.core, self.catalogue)
        self.writes = Writer(self.core, self.stored)
        self.updater = VocabularyUpdate(self.core, self.catalogue, self.stored)

    @property
    def vocabulary(self) -> Vocabulary:
        """The vocabulary the database quantises with (a new one after an update)."""
        return self.core.vocabulary

    @property
    def config(self) -> IndexConfig:
        """The index settings the database was made with."""
        return self.core.config

    @property
    def inverted(self) -> InvertedFile:
        """The inverted file of the generation read."""
        return self.core.inverted

    def __repr__(self) -> str:
        if self.core.closed:
            return f"{type(self).__name__}(closed)"
        return (f"{type(self).__name__}({str(self.path)!r}, images={len(self)}, "
                f"words={self.vocabulary.n_words}, feature={self.vocabulary.feature.kind!r})")

    @property
    def n_shards(self) -> int:
        """One: a plain database is its own single shard."""
        return 1

    # the roles' calls, forwarded to the part that holds each (test_architecture checks the roles)
    path = shown("core", Core, "path")
    vocabulary_digest = shown("core", Core, "vocabulary_digest")
    __len__ = forwarded("core", Core, "__len__")
    close = forwarded("core", Core, "close")
    destroy = forwarded("core", Core, "destroy")
    refresh = forwarded("core", Core, "refresh")
    frequencies = forwarded("core", Core, "frequencies")
    set_idf = forwarded("core", Core, "set_idf")
    idf = forwarded("core", Core, "idf")
    scores = forwarded("core", Core, "scores")
    hashes = forwarded("catalogue", Catalogue, "hashes")
    ids_of = forwarded("catalogue", Catalogue, "ids_of")
    locate = forwarded("catalogue", Catalogue, "locate")
    paths = forwarded("catalogue", Catalogue, "paths")
    rows = forwarded("catalogue", Catalogue, "rows")
    rows_from = forwarded("catalogue", Catalogue, "rows_from")
    count_below = forwarded("catalogue", Catalogue, "count_below")
    entry = forwarded("catalogue", Catalogue, "entry")
    whole = shown("stored", StoredFeatures, "whole")
    compact = shown("stored", StoredFeatures, "compact")
    keypoints = forwarded("stored", StoredFeatures, "keypoints")
    whole_cosines = forwarded("stored", StoredFeatures, "whole_cosines")
    words = forwarded("stored", StoredFeatures, "words")
    signatures = forwarded("stored", StoredFeatures, "signatures")
    embedding_scores = forwarded("stored", StoredFeatures, "embedding_scores")
    verify = forwarded("stored", StoredFeatures, "verify")
    add = forwarded("writes", Writer, "add")
    index_batch = forwarded("writes", Writer, "index_batch")
    add_features = forwarded("writes", Writer, "add_features")
    remove = forwarded("writes", Writer, "remove")
    update_vocabulary = forwarded("updater", VocabularyUpdate, "update_vocabulary")
    add_whole = forwarded("updater", VocabularyUpdate, "add_whole")

    @classmethod
    def create(cls, path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike,
               config: IndexConfig | None = None, **changes) -> Database:
        """Create an empty database at ``path`` (a new directory) with ``vocabulary``.

        ``config`` (:class:`IndexConfig`, with keyword ``changes`` such as ``score="l2"``) is
        fixed for the database's life: weighting, default score, score levels, descent beam.
        """
        config = updated(config, IndexConfig, changes)
        source = None
        if not isinstance(vocabulary, Vocabulary):
            source = Path(vocabulary)
            vocabulary = Vocabulary.load(source)
            if kind_of(source) != "vocabulary":  # imported from DBoW's formats: stored as ours
                source = None
        voc = vocabulary

        def write_vocabulary(dest: Path) -> None:
            if source is not None:
                dest.write_bytes(source.read_bytes())
            else:
                voc.save(dest)

        st = Store.create(path, header(voc, config), write_vocabulary)
        return cls(st, Vocabulary.load(Path(path) / VOCABULARY))

    @classmethod
    def memory(cls, vocabulary: Vocabulary, config: IndexConfig | None = None, *,
               idf: np.ndarray | None = None, **changes) -> Database:
        """An in-memory database (nothing on disk). ``idf`` (one weight per tree node) fixes the
        word weights instead of following the indexed images: adding an image then changes no
        other image's weights, and each add costs the same however many came before."""
        config = updated(config, IndexConfig, changes)
        return cls(Store.memory(header(vocabulary, config)), vocabulary, idf)

    @classmethod
    def open(cls, path: str | os.PathLike, writable: bool = False, wait: float | None = None) -> Database:
        """Open an existing database; ``writable`` takes the writer lock, waiting up to ``wait``
        seconds (default :class:`AddConfig`'s) for another writer to finish."""
        return cls(*open_store(path, writable, wait))

    def writer(self, wait: float | None = None) -> Database:
        """A writable database on this one's directory that shares its (loaded) vocabulary: a
        long-lived reader, such as the service, takes the writer lock only while it writes.
        Close it (or use ``with``) to release the lock; then :meth:`refresh` this one. It scores
        with the database's own idf (what its stored norms follow), whatever :meth:`set_idf` set here."""
        wait = default(AddConfig, "wait") if wait is None else wait
        own = self.core.st
        if own.root is None:
            raise ParameterError("an in-memory database is its own writer")
        st = Store.open(own.root, writable=True, wait=wait)
        if st.header.get("vocabulary") != own.header.get("vocabulary"):
            st.close()
            raise FormatError(describe(st.where, "its vocabulary changed since it was opened; reopen it"))
        return type(self)(st, self.vocabulary)

    @classmethod
    def open_or_create(cls, path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike | None,
                       config: IndexConfig | None = None, wait: float | None = None) -> Database:
        """Open ``path`` for writing, or create it with ``vocabulary`` and ``config`` when it does
        not exist. Two processes creating the same database at once: one creates it, the other
        opens it as a second writer would (waiting ``wait`` seconds for the lock)."""
        if kind_of(path) == "missing":
            if vocabulary is None:
                raise ParameterError(f"{path}: no such database; give a vocabulary to create it")
            try:
                return cls.create(path, vocabulary, config)
            except Exists:
                pass  # another process created it first
        return cls.open(path, writable=True, wait=wait)

    def differences(self, vocabulary: Vocabulary | str | os.PathLike | None = None,
                    **settings) -> list[tuple[str, object, object]]:
        """``(setting, this database's value, given value)`` for each given :class:`IndexConfig`
        setting (and ``vocabulary``, compared by content hash) that differs from what this
        database was created with; None values are not compared."""
        return differences(self.config, self.vocabulary_digest, vocabulary, settings)

    def info(self) -> dict:
        """Counts, sizes and parameters, JSON-ready."""
        return info(self.core)

    def unavailable(self) -> list[str]:
        """Nothing: a plain database has no shard elsewhere that could be lost."""
        self.core.alive()
        return []

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ querying

    def query(self, image: str | os.PathLike | bytes | Features | Query, config: QueryConfig | None = None,
              timings: dict[str, float] | None = None, trace: Trace | None = None,
              **changes) -> list[Hit]:
        """The ``top`` most similar database images to an image (a path, bytes, its features, or a
        :class:`~vocabtree.search.Query` whose words are known), best first (:class:`QueryConfig`; keyword
        ``changes`` such as ``top=5, verify=True`` are applied to it), through the stages of
        :mod:`vocabtree.search.pipeline`: the bag-of-words shortlist; with float descriptors the
        ``embed_top`` best scored again with their Hamming embedding similarity (every hit's
        ``score`` is then the new one); with ``verify`` the ``verify_top`` best verified
        geometrically and re-ranked (verified first, by inliers, then the other tried ones by
        score and spatial consensus, then the rest), each tried hit carrying its
        ``verification``; with ``expand`` average query expansion. ``timings``, when given,
        receives the milliseconds of each stage (extract, quantize, score, embed, verify, expand);
        ``trace``, what each stage scored (:class:`~vocabtree.search.Trace`).
        """
        config = updated(config, QueryConfig, changes)
        try:
            return search(self, image, config, timings, trace)
        except (VocabularyMoved, NotFound):  # a write committed during this query (the vocabulary
            self.refresh()  # moved on, or an image it scored was removed): answer from it
            return search(self, image, config, timings, trace)

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None,
                    **changes) -> list[Hit]:
        """Like :meth:`query` (without verification), for a query already quantised to word ids."""
        config = updated(config, QueryConfig, changes)
        # an image that shares no term with the query is no match, whatever its score
        scores = self.core.scores(words, score=config.score, stop_words=config.stop_words,
                                  max_id=config.max_id, unmatched=-np.inf)
        return ranked(self, scores, config.top, config.min_score)
