"""``Database``: the one façade. Images in, ranked images out — features, vocabulary, inverted file
and store tied up. It is also the shard a :class:`~vocabtree.sharding.ShardedDatabase` holds."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..config import AddConfig, IndexConfig, QueryConfig, default, updated
from ..errors import FormatError, ParameterError, describe
from ..features import Features
from ..search import Hit, Query, Trace, ranked, search
from ..storage import Store
from ..storage.store import VOCABULARY, Exists, kind_of
from ..vocab import Vocabulary
from .core import header, open_store
from .stored import VocabularyMoved
from .update import VocabularyUpdate


class Database(VocabularyUpdate):
    """An image database. Make one with :meth:`create` (on disk) or :meth:`memory`, reopen one
    with :meth:`open`."""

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
        if self._st.root is None:
            raise ParameterError("an in-memory database is its own writer")
        st = Store.open(self._st.root, writable=True, wait=wait)
        if st.header.get("vocabulary") != self._st.header.get("vocabulary"):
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
        except VocabularyMoved:  # an update committed during this query: answer from it
            self.refresh()
            return search(self, image, config, timings, trace)

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None,
                    **changes) -> list[Hit]:
        """Like :meth:`query` (without verification), for a query already quantised to word ids."""
        config = updated(config, QueryConfig, changes)
        # an image that shares no term with the query is no match, whatever its score
        scores = self.scores(words, score=config.score, stop_words=config.stop_words,
                             max_id=config.max_id, unmatched=-np.inf)
        return ranked(self, scores, config.top, config.min_score)

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """Similarity (float32) of a query given as word ids to every image id; ``-inf`` for
        removed ids and, with ``max_id``, for the ids after it; ``unmatched`` (when given) for
        the images that share no term with the query."""
        self._alive()
        query = updated(None, QueryConfig, {"score": score, "stop_words": stop_words})
        return self.inverted.scores(*self._bag(words), query.score or self.config.score,
                                 query.stop_words, max_id, unmatched)
