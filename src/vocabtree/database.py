"""``Database``: the one façade. Images in, ranked images out — features, vocabulary, inverted file
and store tied up. The CLI, evaluation, loop detection and every later wing use only this."""

from __future__ import annotations

import logging
import os
import threading
import time
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .config import AddConfig, IndexConfig, QueryConfig, TreeConfig, VerifyConfig, default, from_dict, updated
from .errors import Error, FormatError, ImageError, NotFound, ParameterError, ReadOnly, describe
from .features import Extracted, Features, extract_many, extractor, work_scale
from .features.decode import ImageSources, Upload, image_list, is_file, read_bytes, source_name
from .features.views import View, extract_views
from .index import InvertedFile, Segment, bag_of_words, top_k
from .progress import progress
from .storage import ImageRow, Store
from .storage.store import VOCABULARY, Exists, kind_of, now
from .verify import Side, Verification, contrast, rerank, verify_pair
from .verify.views import better, through_view
from .vocab import Vocabulary
from .vocab.embedding import HammingEmbedding, Signatures, blend

log = logging.getLogger(__name__)

#: Bytes stored per feature besides its descriptor, for geometric verification: x, y (float32),
#: size and angle (float16), word id (int32). The descriptor adds its own size as uint8 (SIFT and
#: RootSIFT 128, ORB 32, BRISK 64, AKAZE 61), and float descriptors 12 for their embedding signature
#: (8) and its twins (4).
KEYPOINT_BYTES = 16
#: Keypoint files kept mapped at once (least recently used ones are dropped).
KEYPOINT_CACHE = 64
#: Significant digits of scores in JSON (float32 arithmetic has no more).
SCORE_DIGITS = 6


@dataclass(frozen=True, repr=False)
class Hit:
    """One query result: database image id, its path as given to ``add``, its score, and with
    ``verify`` the :class:`~vocabtree.verify.Verification` (None when not verified)."""

    id: int
    path: str
    score: float
    verification: Verification | None = None

    def __repr__(self) -> str:
        v = "" if self.verification is None else f", {self.verification!r}"
        return f"Hit({self.id}, {self.path!r}, {self.score:.4f}{v})"

    def to_json(self, verify: bool) -> dict:
        """The result as ``query --json`` and the service give it: id, path, score (6 significant
        digits); with ``verify`` also inliers, verified and model (its matrix maps query pixels to
        the result's; null when no model was fitted or tried)."""
        out = {"id": self.id, "path": self.path, "score": float(f"{self.score:.{SCORE_DIGITS}g}")}
        if verify:
            v = self.verification
            out.update({"inliers": 0 if v is None else v.inliers,
                        "verified": v is not None and v.verified,
                        "model": None if v is None or v.model is None else
                        {"type": v.model, "matrix": np.asarray(v.matrix).tolist()}})
        return out


def reranked(hits: Sequence[Hit]) -> list[str | None]:
    """Why each hit ranks above a later one that scores more, or None where it does not:
    ``"inliers"`` (verified: verified hits come first, by inliers) or ``"consensus"`` (tried and
    not verified: ranked by score and spatial consensus, :mod:`vocabtree.verify.rerank`)."""
    out: list[str | None] = []
    best_after = -np.inf
    for h in reversed(hits):
        v = h.verification
        out.append(None if h.score >= best_after or v is None else "inliers" if v.verified else "consensus")
        best_after = max(best_after, h.score)
    return out[::-1]


@dataclass(repr=False)
class AddReport:
    """What :meth:`Database.add` did: new ids, and the inputs it skipped with the reason (the
    errors themselves, in the same order, in ``errors``)."""

    ids: list[int] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    errors: list[ImageError] = field(default_factory=list)
    duplicates: list[tuple[str, int | str]] = field(default_factory=list)
    #: (path, old id, new id) of paths whose file changed: the old entry was replaced
    updated: list[tuple[str, int, int]] = field(default_factory=list)

    def __repr__(self) -> str:
        return (f"AddReport({len(self.ids)} added, {len(self.updated)} updated, "
                f"{len(self.duplicates)} duplicates, {len(self.skipped)} skipped)")


class ImageIndex(ABC):
    """What answers image queries — :class:`Database`, and
    :class:`~vocabtree.sharding.ShardedDatabase` — with :meth:`query` written once over
    :meth:`query_words` and :meth:`verify`."""

    vocabulary: Vocabulary
    config: IndexConfig

    @abstractmethod
    def query_words(self, words: np.ndarray, config: QueryConfig | None = None, **changes) -> list[Hit]:
        """The best images for a query given as word ids (no verification)."""

    @abstractmethod
    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        """Verify a query against images by id."""

    @abstractmethod
    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        """The word ids of the features of each image (as indexed), in ``ids`` order."""

    @abstractmethod
    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        """The Hamming embedding signatures of each image's features, in ``ids`` order."""

    @abstractmethod
    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        """Hamming embedding similarity of a query's signatures to images by id."""

    def query(self, image: str | os.PathLike | bytes | Features, config: QueryConfig | None = None,
              timings: dict[str, float] | None = None, **changes) -> list[Hit]:
        """The ``top`` most similar database images, best first (:class:`QueryConfig`; keyword
        ``changes`` such as ``top=5, verify=True`` are applied to it).

        With float descriptors the ``embed_top`` best candidates by bag-of-words score are
        scored again with their Hamming embedding similarity (:mod:`vocabtree.vocab.embedding`,
        :class:`QueryConfig`), and every hit's ``score`` is then the new one. With ``verify``,
        the ``verify_top`` best candidates are then verified geometrically
        (:mod:`vocabtree.verify`) and re-ranked: verified ones first, by inliers, then the other
        tried ones by score and spatial consensus, then the rest in order. Each tried hit
        carries its ``verification``. ``timings``,
        when given, receives the milliseconds of each stage (extract, quantize, score, embed,
        verify, expand).
        """
        config = updated(config, QueryConfig, changes)
        clock = _Stages(timings)
        feats = self._features(image, config)
        if not isinstance(image, Features):
            clock.done("extract")
        words = self.vocabulary.quantize(feats.descriptors, self.config.beam)
        clock.done("quantize")
        embedded = self._embeds(config)
        shortlist = max(config.embed_top if embedded else 0, config.verify_top if config.verify else 0)
        # with the embedding, min_score applies to the new scores (in _ranked)
        bags = replace(config, min_score=None) if embedded else config
        hits = self.query_words(words, bags, top=max(config.top, shortlist))
        clock.done("score")
        sig = self.vocabulary.embedding.signatures(feats.descriptors, words) if embedded else None
        hits, ranks = self._ranked(sig, hits, shortlist, config)
        if embedded:
            clock.done("embed")
        if not config.verify:
            return hits[: config.top]
        results = self.verify(feats, words, [h.id for h in hits[: config.verify_top]], config.verify_config)
        if feats.views and config.affine_views:
            results = self._verify_views(feats.views[: config.affine_views], results, config.verify_config)
        results = contrast(results, config.verify_config)
        clock.done("verify")
        by_id = {h.id: h for h in hits}
        order = rerank([h.id for h in hits], results, ranks)
        verified = [i for i in order if results.get(i) is not None and results[i].verified]
        if config.expand and verified:
            # average query expansion (Chum et al. 2007): the query's words (and signatures) and
            # those of its best verified results score the database again; the verified stay
            # first, the rest are re-ranked by the expanded scores
            best = verified[: config.expand]
            more = self.query_words(np.concatenate([words, *self.words(best)]), bags,
                                    top=max(config.top, shortlist) + len(verified))
            if sig is not None:
                sig = self.vocabulary.embedding.joined([sig, *self.signatures(best)])
            more, ranks = self._ranked(sig, more, shortlist, config)
            by_id = {**by_id, **{h.id: h for h in more if h.id not in results or not results[h.id].verified}}
            order = rerank([h.id for h in more], results, ranks)
            clock.done("expand")
        return [Hit(i, by_id[i].path, by_id[i].score, results.get(i)) for i in order[: config.top]]

    def _features(self, image: str | os.PathLike | bytes | Features, config: QueryConfig) -> Features:
        """The query's features, with its affine views when verification asks for them."""
        views = config.affine_views if config.verify else 0
        if isinstance(image, Features):
            if views and not image.views:
                raise ParameterError("affine_views needs the query image, or its features from "
                                     "features.views.extract_views")
            return image
        return extract_views(image, self.vocabulary.feature, views)

    def _verify_views(self, views: Sequence[View], results: dict[int, Verification],
                      cfg: VerifyConfig) -> dict[int, Verification]:
        """The candidates the query itself did not verify, verified against each affine view in
        turn until verified; each keeps its best outcome (:func:`~vocabtree.verify.views.better`)."""
        out = dict(results)
        for k, view in enumerate(views, 1):
            todo = [i for i, v in out.items() if not v.verified]
            if not todo:
                break
            words = self.vocabulary.quantize(view.features.descriptors, self.config.beam)
            for i, v in self.verify(view.features, words, todo, cfg).items():
                v = through_view(v, view, k)
                if better(v, out[i]):
                    out[i] = v
        return out

    def _embeds(self, config: QueryConfig) -> bool:
        return bool(config.embed_top) and self.vocabulary.embedding is not None

    def _ranked(self, sig: Signatures | None, hits: list[Hit], shortlist: int,
                config: QueryConfig) -> tuple[list[Hit], dict[int, float]]:
        """``hits`` scored again, given the query's signatures ``sig``: the first ``shortlist``
        by :func:`blend`, the rest as if no signature matched (``w * s / (1 + w)``, below every
        blended score), in score order, without those under ``min_score``; and the score of
        each hit (what verification re-ranks by)."""
        if sig is None or not hits:
            return hits, {h.id: h.score for h in hits}
        w = config.embed_weight
        ids = [h.id for h in hits[:shortlist]]
        new = {h.id: w * h.score / (1.0 + w) for h in hits}
        new |= blend(self.embedding_scores(sig, ids), {h.id: h.score for h in hits}, w)
        out = sorted((Hit(h.id, h.path, new[h.id]) for h in hits), key=lambda h: (-h.score, h.id))
        if config.min_score is not None:
            out = [h for h in out if h.score >= config.min_score]
        return out, {h.id: h.score for h in out}


class Database(ImageIndex):
    """An image database. Make one with :meth:`create` (on disk) or :meth:`memory`, reopen one
    with :meth:`open`."""

    def __init__(self, st: Store, vocabulary: Vocabulary, idf: np.ndarray | None = None) -> None:
        self._store: Store | None = st
        self.vocabulary = vocabulary
        # headers older than score levels and beams scored leaves only, with a greedy descent
        self.config = from_dict(IndexConfig, {"score_levels": 1, "beam": 1, **st.header})
        self._idf = idf
        self._keypoint_files: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._keypoint_lock = threading.Lock()  # readers share the cache across threads
        self._pool: ThreadPoolExecutor | None = None
        self._vocabulary_name = st.generation.get("vocabulary")
        self._load_index()

    # ------------------------------------------------------------------ life cycle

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

        def write_vocabulary(dest: Path) -> None:
            if source is not None:
                dest.write_bytes(source.read_bytes())
            else:
                vocabulary.save(dest)

        st = Store.create(path, _header(vocabulary, config), write_vocabulary)
        return cls(st, Vocabulary.load(st.root / VOCABULARY))

    @classmethod
    def memory(cls, vocabulary: Vocabulary, config: IndexConfig | None = None, *,
               idf: np.ndarray | None = None, **changes) -> Database:
        """An in-memory database (nothing on disk). ``idf`` (one weight per tree node) fixes the
        word weights instead of following the indexed images: adding an image then changes no
        other image's weights, and each add costs the same however many came before."""
        config = updated(config, IndexConfig, changes)
        return cls(Store.memory(_header(vocabulary, config)), vocabulary, idf)

    @classmethod
    def open(cls, path: str | os.PathLike, writable: bool = False, wait: float | None = None) -> Database:
        """Open an existing database; ``writable`` takes the writer lock, waiting up to ``wait``
        seconds (default :class:`AddConfig`'s) for another writer to finish."""
        wait = default(AddConfig, "wait") if wait is None else wait
        st = Store.open(path, writable=writable, wait=wait)
        try:
            return cls(st, _current_vocabulary(st))
        except Error:
            st.close()
            raise

    def writer(self, wait: float | None = None) -> Database:
        """A writable database on this one's directory that shares its (loaded) vocabulary: a
        long-lived reader, such as the service, takes the writer lock only while it writes.
        Close it (or use ``with``) to release the lock; then :meth:`refresh` this one. It scores
        with the database's own idf (what its stored norms follow), whatever :meth:`set_idf` set here."""
        wait = default(AddConfig, "wait") if wait is None else wait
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

    def differences(self, vocabulary: Vocabulary | str | os.PathLike | None = None,
                    **settings) -> list[tuple[str, object, object]]:
        """``(setting, this database's value, given value)`` for each given :class:`IndexConfig`
        setting (and ``vocabulary``, compared by content hash) that differs from what this
        database was created with; None values are not compared."""
        out = [(k, getattr(self.config, k), v) for k, v in settings.items()
               if v is not None and v != getattr(self.config, k)]
        if vocabulary is not None:
            other = vocabulary if isinstance(vocabulary, Vocabulary) else Vocabulary.load(vocabulary)
            if other.digest != self.vocabulary_digest:
                out.append(("vocabulary", self.vocabulary_digest, other.digest))
        return out

    @property
    def vocabulary_digest(self) -> str:
        """The content hash of this database's vocabulary (as recorded at creation, or of the
        one an update made)."""
        if self._st.generation.get("vocabulary"):
            return self.vocabulary.digest
        return self._st.header.get("vocabulary", {}).get("sha256") or self.vocabulary.digest

    def close(self) -> None:
        """Release files, lock and threads; any later call raises :class:`vocabtree.Error`."""
        if self._store is not None:
            self._store.close()
            self._store = None
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._keypoint_files.clear()

    def destroy(self) -> None:
        """Delete this database from disk and close it (a writer only; an in-memory one is
        just closed): what an ``add`` that created a database and indexed nothing does."""
        if self._st.root is not None:
            self._st.destroy()
        self.close()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def _st(self) -> Store:
        self._alive()
        return self._store

    @property
    def path(self) -> Path | str:
        """The database directory (``"<memory>"`` for an in-memory database)."""
        return self._st.where

    def __len__(self) -> int:
        self._alive()
        return self.index.n_images

    def _alive(self) -> None:
        if self._store is None:
            raise ReadOnly("database is closed")

    def __repr__(self) -> str:
        if self._store is None:
            return "Database(closed)"
        return (f"Database({str(self.path)!r}, images={len(self)}, words={self.vocabulary.n_words}, "
                f"feature={self.vocabulary.feature.kind!r})")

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
        if generation.get("vocabulary") != self._vocabulary_name:
            self.vocabulary = _current_vocabulary(st)
            self._vocabulary_name = st.generation.get("vocabulary")
            self._forget_keypoints()

    def _forget_keypoints(self) -> None:
        """Drop the mapped keypoint files (their word ids belong to a vocabulary left behind)."""
        with self._keypoint_lock:
            self._keypoint_files.clear()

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
            self.index = InvertedFile(n_words, self.config.weighting, segments, idf=self._idf)
            return
        a = st.files.read(gen["state"])
        try:
            # stored norms follow the database's own idf; with another one they are recomputed
            norms = (a["norm1"], a["norm2"]) if self._idf is None else None
            self.index = InvertedFile(n_words, self.config.weighting, segments, a["n_features"],
                                      a["alive"], a["df"], norms=norms, idf=self._idf)
        except (KeyError, ValueError):
            raise FormatError(describe(st.files.path(gen["state"]), "damaged state file")) from None
        if len(self.index.df) != n_words:
            raise FormatError(describe(st.where, "index does not match its vocabulary"))

    def _writable(self) -> Store:
        st = self._st
        if not st.writable:
            raise ReadOnly(describe(st.where, "opened read-only; use Database.open(path, writable=True)"))
        return st

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="vocabtree")
        return self._pool

    # ------------------------------------------------------------------ adding

    def add(self, images: ImageSources, config: AddConfig | None = None, *,
            show_progress: bool | None = None, extract: Callable | None = None, **changes) -> AddReport:
        """Index images (paths or bytes). Bad files are skipped and reported, never fatal.

        Work is committed every ``batch_size`` images (:class:`AddConfig`); if the process dies,
        completed batches stay and re-running the same call skips what is already indexed (same
        sha256). A path indexed before whose file has changed is replaced (old id removed, new id
        given, in the same commit) and reported in ``updated``. ``extract`` replaces the local
        threads of :func:`~vocabtree.features.extract_many` (same arguments, results in input
        order): :func:`vocabtree.distributed.dask_extract` runs it on a Dask cluster.
        """
        config = updated(config, AddConfig, changes)
        st = self._writable()
        images = image_list(images)
        report = AddReport()
        known: dict[str, int | str] = dict(st.catalog.hashes())
        # already indexed content is recognised by its hash before any decoding
        results = (extract or extract_many)(images, self.vocabulary.feature, config.workers,
                                            known.__contains__)
        for batch in new_content(results, known, report, config.batch_size, len(images), show_progress):
            ids, changed = self.index_batch(batch)
            report.ids += ids
            report.updated += changed
        return report

    def index_batch(self, batch: list[tuple[str, Extracted, object]]) -> tuple[list[int], list[tuple]]:
        """Commit one batch of new content (:func:`new_content`): the new ids, and ``(path, old id,
        new id)`` of the file paths whose earlier entries it replaced in the same commit. Uploads
        are kept (their bytes, their metadata) and never replace another entry."""
        st = self._writable()
        files = [n for n, _, src in batch if is_file(src)]
        old = st.catalog.ids_of_paths(files)
        replace = sorted({i for ids in old.values() for i in ids})
        for _, res, src in batch:
            if isinstance(src, Upload):
                st.keep_original(res.sha256, read_bytes(src))
        metadata = [src.metadata if isinstance(src, Upload) else None for _, _, src in batch]
        ids = self._commit_batch([(n, e) for n, e, _ in batch], replace=replace, metadata=metadata)
        changed = [(name, o, new) for (name, _, _), new in zip(batch, ids, strict=True)
                   for o in old.get(name, [])]
        return ids, changed

    def add_features(self, features: Sequence[Features], paths: Sequence[str],
                     sha256: Sequence[str] | None = None,
                     words: Sequence[np.ndarray] | None = None) -> list[int]:
        """Index precomputed features (one commit); ``paths`` are what query results report.
        ``words``: the features' word ids when already quantised (with this database's beam)."""
        self._writable()
        if len(features) != len(paths) or (words is not None and len(words) != len(paths)):
            raise ParameterError("add_features: features, paths (and words) differ in length")
        hashes = sha256 or [""] * len(paths)
        batch = [(p, Extracted(f, h)) for p, f, h in zip(paths, features, hashes, strict=True)]
        return self._commit_batch(batch, words)

    def _commit_batch(self, batch: list[tuple[str, Extracted]], words: Sequence[np.ndarray] | None = None,
                      replace: Sequence[int] = (), metadata: Sequence[dict | None] = ()) -> list[int]:
        st, inv, voc = self._st, self.index, self.vocabulary
        feats = [e.features for _, e in batch]
        if words is None:
            beam = self.config.beam
            words = [e.words if e.words is not None else voc.quantize(e.features.descriptors, beam)
                     for _, e in batch]
        old_bows = [self._bag(self.keypoints(i)["words"]) for i in replace]
        try:
            if replace:
                inv.remove(np.asarray(replace), old_bows)
            ids = inv.add([self._bag(w) for w in words])
            compacted = inv.maybe_compact()
            inv.refresh()
            if compacted:
                names = [st.write_arrays("seg", inv.segments[0].arrays())]
            else:
                names = self._segment_names + [st.write_arrays("seg", inv.segments[-1].arrays())]
            kp_name = st.write_arrays("kp", _keypoint_arrays(feats, words, voc))
            state = st.write_arrays("state", inv.state_arrays())
            offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])[:-1]])
            added = now()
            rows = [ImageRow(int(i), p, e.features.width, e.features.height, len(e.features), e.sha256,
                             added, kp_name, int(o))
                    for i, (p, e), o in zip(ids, batch, offsets, strict=True)]
            st.commit(names, state, insert=rows, delete=list(replace),
                      cwd=os.getcwd() if st.root is not None else None,
                      metadata={int(i): m for i, m in zip(ids, metadata, strict=False) if m is not None})
        except BaseException:
            self._load_index()  # back to what is on disk
            raise
        self._segment_names = names
        return [int(i) for i in ids]

    def _bag(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return bag_of_words(self.vocabulary.terms(words, self.config.score_levels))

    # ------------------------------------------------------------------ vocabulary update

    def update_vocabulary(self, config: TreeConfig | None = None, *, show_progress: bool | None = None,
                          quantize: Callable | None = None, **changes) -> dict:
        """Retrain the vocabulary on the descriptors the database stores (no image is read),
        re-quantise every stored feature and switch to the new vocabulary and index in one commit.

        ``config`` (:class:`TreeConfig`; keyword ``changes`` such as ``sample=``, ``seed=``)
        defaults to the current tree's branching and depth. Readers keep querying the previous
        generation until they refresh; a crash before the commit leaves the database as it was.
        Image ids, paths and everything else stay. ``quantize(voc)`` gives a function from a list
        of descriptor arrays to their word ids that runs elsewhere
        (:func:`vocabtree.distributed.dask_quantize`); default: here. Returns the figures.
        """
        st = self._writable()
        old = self.vocabulary
        if st.root is None:
            raise ParameterError("an in-memory database cannot update its vocabulary")
        rows = st.catalog.rows()
        if not any(r.n_features for r in rows):
            raise Error(f"{st.where}: the database holds no features to train on")
        if "desc" not in self.keypoints(rows[0].id):
            raise FormatError(describe(st.where, "format version 1 stores no descriptors; rebuild it"))
        base = TreeConfig(branching=old.branching, depth=old.depth)
        config = updated(config or base, TreeConfig, changes)
        ex = extractor(old.feature.kind)
        t0 = time.perf_counter()
        stream = (ex.restored(self.keypoints(r.id)["desc"]) for r in rows if r.n_features)
        voc = Vocabulary.train(progress(stream, total=len(rows), desc="sample", enabled=show_progress),
                               config, feature=old.feature, show_progress=show_progress)
        t1 = time.perf_counter()
        inv, names, moved = self._requantised(voc, rows, show_progress, quantize and quantize(voc))
        vocab_name = st.write_vocabulary(voc.save)
        try:
            st.commit(names, st.write_arrays("state", inv.state_arrays()), moved=moved,
                      vocabulary=vocab_name)
        except BaseException:
            self._load_index()
            raise
        self.vocabulary, self.index, self._segment_names = voc, inv, names
        self._vocabulary_name = vocab_name
        self._forget_keypoints()
        return {"images": len(rows), "words_before": old.n_words, "words": voc.n_words,
                "sample": voc.meta["n_train_descriptors"], "train_s": round(t1 - t0, 2),
                "requantise_s": round(time.perf_counter() - t1, 2)}

    def _requantised(self, voc: Vocabulary, rows: list[ImageRow], show_progress: bool | None,
                     quantize: Callable | None = None
                     ) -> tuple[InvertedFile, list[str], list[tuple[int, str, int]]]:
        """Every stored feature quantised by ``voc``: the new index (same ids, dead slots stay
        dead), the names of its segment, and where each image's keypoint rows now are."""
        st, inv = self._st, self.index
        empty = (np.zeros(0, np.int32), np.zeros(0, np.uint16))
        bows = [empty] * inv.n_slots
        ex, beam, size = extractor(voc.feature.kind), self.config.beam, default(AddConfig, "batch_size")
        moved: list[tuple[int, str, int]] = []
        for start in progress(range(0, len(rows), size), total=-(-len(rows) // size), desc="re-quantise",
                              enabled=show_progress):
            part = rows[start:start + size]
            kps = [dict(self.keypoints(r.id)) for r in part]
            descs = [ex.restored(kp["desc"]) for kp in kps]
            words = quantize(descs) if quantize else [voc.quantize(d, beam) for d in descs]
            for r, kp, w in zip(part, kps, words, strict=True):
                kp["words"] = np.asarray(w, np.int32)
                bows[r.id] = bag_of_words(voc.terms(kp["words"], self.config.score_levels))
            kps = [_with_signatures(kp, voc) for kp in kps]
            name = st.write_arrays("kp", {k: np.concatenate([kp[k] for kp in kps]) for k in kps[0]})
            offsets = np.concatenate([[0], np.cumsum([len(kp["words"]) for kp in kps])[:-1]])
            moved += [(r.id, name, int(o)) for r, o in zip(part, offsets, strict=True)]
        new = InvertedFile(voc.n_nodes, self.config.weighting)
        new.add(bows)
        dead = np.flatnonzero(~inv.alive)
        if len(dead):
            new.remove(dead, [empty] * len(dead))
        new.refresh()
        return new, [st.write_arrays("seg", new.segments[0].arrays())], moved

    # ------------------------------------------------------------------ removing

    def remove(self, ids: Iterable[int]) -> None:
        """Remove images by id (their postings are dropped at the next merge)."""
        st = self._writable()
        ids = sorted({int(i) for i in ids})
        rows = st.catalog.rows(ids)
        known = {r.id for r in rows}
        missing = [i for i in ids if i not in known]
        if missing:
            raise NotFound(f"{st.where}: no image with id {', '.join(map(str, missing))}")
        if not ids:
            return
        bows = [self._bag(self.keypoints(i)["words"]) for i in ids]
        inv = self.index
        try:
            inv.remove(np.array(ids), bows)
            if inv.maybe_compact(force=inv.n_slots > 2 * max(inv.n_images, 1)):
                self._segment_names = [st.write_arrays("seg", inv.segments[0].arrays())]
            inv.refresh()
            st.commit(self._segment_names, st.write_arrays("state", inv.state_arrays()), delete=ids)
        except BaseException:
            self._load_index()
            raise
        st.drop_originals({r.sha256 for r in rows})

    # ------------------------------------------------------------------ reading

    def _row(self, image_id: int) -> ImageRow:
        rows = self._st.catalog.rows([int(image_id)])
        if not rows:
            raise NotFound(f"{self.path}: no image with id {image_id}")
        return rows[0]

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]:
        """Stored ``xy``, ``size``, ``angle``, ``words`` and ``desc`` (uint8) of an image's
        features (``desc`` is missing in databases of format version 1), and for float
        descriptors their embedding signatures ``sig`` and ``twins`` (docs/formats.md)."""
        return self._keypoints_of(self._row(image_id))

    def _keypoints_many(self, ids: Sequence[int]) -> list[dict[str, np.ndarray]]:
        """:meth:`keypoints` of many images, their rows read in one catalogue query."""
        return [self._keypoints_of(row) for row in self._rows(ids)]

    def _rows(self, ids: Sequence[int]) -> list[ImageRow]:
        """The catalogue rows of ``ids``, in that order, read in one query."""
        rows = {r.id: r for r in self._st.catalog.rows(ids)}
        missing = [int(i) for i in ids if int(i) not in rows]
        if missing:
            raise NotFound(f"{self.path}: no image with id {missing[0]}")
        return [rows[int(i)] for i in ids]

    def _keypoints_of(self, row: ImageRow) -> dict[str, np.ndarray]:
        cache = self._keypoint_files
        with self._keypoint_lock:
            arrays = cache.get(row.keypoints)
            if arrays is None:
                self._check_vocabulary()  # the row's words may be those of a newer vocabulary
                try:
                    arrays = self._st.files.read(row.keypoints)
                except Error:
                    self._check_vocabulary()  # the update that moved on deleted the file
                    raise
                cache[row.keypoints] = arrays
                if len(cache) > KEYPOINT_CACHE:
                    cache.popitem(last=False)
            else:
                cache.move_to_end(row.keypoints)
        n, off = row.n_features, row.kp_offset
        return {k: v[off: off + n] for k, v in arrays.items()}

    def _check_vocabulary(self) -> None:
        """Raise :class:`_VocabularyMoved` when another process updated the vocabulary since this
        one read: its stored word ids are no longer this reader's."""
        if not self._st.writable and self._st.catalog.generation().get("vocabulary") != self._vocabulary_name:
            raise _VocabularyMoved

    def query(self, image: str | os.PathLike | bytes | Features, config: QueryConfig | None = None,
              timings: dict[str, float] | None = None, **changes) -> list[Hit]:
        try:
            return super().query(image, config, timings, **changes)
        except _VocabularyMoved:  # an update committed during this query: answer from it
            self.refresh()
            return super().query(image, config, timings, **changes)

    query.__doc__ = ImageIndex.query.__doc__

    def hashes(self) -> dict[str, int]:
        """sha256 -> id of every image (the content :meth:`add` recognises as already indexed)."""
        return self._st.catalog.hashes()

    def ids_of(self, paths: Iterable[str]) -> dict[str, list[int]]:
        """The ids of the images added under each path (a path added once has one)."""
        return self._st.catalog.ids_of_paths(paths)

    def locate(self, image_id: int, image_root: str | os.PathLike | None = None) -> Path:
        """Where an image's file should be now: its path as given to ``add``, resolved against
        ``image_root`` when given (also by file name), else against the directory ``add`` ran in;
        the database's own copy when it keeps the bytes (uploads)."""
        row = self._row(image_id)
        kept = self._st.original(row.sha256)
        if kept is not None:
            return kept
        path = Path(row.path)
        if image_root is not None:
            root = Path(image_root)
            candidates = [root / path.name] if path.is_absolute() else [root / path, root / path.name]
            return next((c for c in candidates if c.exists()), candidates[0])
        if path.is_absolute():
            return path
        cwd = self._st.catalog.origins([row.id]).get(row.id)
        return Path(cwd) / path if cwd else path

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        """Path (as given to add) of each id."""
        return {r.id: r.path for r in self._st.catalog.rows(ids)}

    def list(self, offset: int = 0, limit: int | None = None) -> list[dict]:
        """Catalogue rows (id, path, width, height, n_features, sha256, added_at) by id."""
        return [r.public() for r in self._st.catalog.rows(None, offset, limit)]

    def entry(self, image_id: int) -> dict:
        """One image's catalogue row with its ``metadata`` (None when it has none) and whether the
        database keeps its bytes (``kept``); raises :class:`NotFound`."""
        row = self._row(image_id)
        return {**row.public(), "metadata": self._st.catalog.metadata([row.id]).get(row.id),
                "kept": self._st.original(row.sha256) is not None}

    # ------------------------------------------------------------------ querying

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None, **changes) -> list[Hit]:
        """Like :meth:`query` (without verification), for a query already quantised to word ids."""
        config = updated(config, QueryConfig, changes)
        # an image that shares no term with the query is no match, whatever its score
        scores = self.scores(words, score=config.score, stop_words=config.stop_words,
                             max_id=config.max_id, unmatched=-np.inf)
        best = top_k(scores, config.top)
        if config.min_score is not None:
            best = best[scores[best] >= config.min_score]
        paths = self.paths(best)
        # an id without a row was removed by another writer since the index was read
        return [Hit(int(i), paths[int(i)], float(scores[i])) for i in best if int(i) in paths]

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """Similarity (float32) of a query given as word ids to every image id; ``-inf`` for
        removed ids and, with ``max_id``, for the ids after it; ``unmatched`` (when given) for
        the images that share no term with the query."""
        self._alive()
        query = updated(None, QueryConfig, {"score": score, "stop_words": stop_words})
        return self.index.scores(*self._bag(words), query.score or self.config.score,
                                 query.stop_words, max_id, unmatched)

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        """Verify a query (its features and their word ids) against database images, in parallel
        on the database's threads (OpenCV and the match kernel release the GIL)."""
        cfg = config or VerifyConfig()
        voc = self.vocabulary
        q = Side(features.xy, extractor(voc.feature.kind).storable(features.descriptors),
                 voc.nodes_at(words, cfg.match_levels),
                 work_scale(features.width, features.height, voc.feature), features.size, features.angle)
        sides = self.sides(ids, cfg)  # SQLite: this thread only
        done = self._executor().map(lambda d: verify_pair(q, d, cfg, voc.binary), sides)
        return dict(zip([int(i) for i in ids], done, strict=True))

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        """The word ids of each image's features (as indexed), in ``ids`` order."""
        return [self.keypoints(int(i))["words"] for i in ids]

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        """The embedding signatures of each image's features (stored, or computed from the stored
        descriptors in databases made before signatures were stored)."""
        emb, ex = self._embedding(), extractor(self.vocabulary.feature.kind)
        return [emb.signatures(None, kp["words"], kp["sig"], kp["twins"]) if "twins" in kp
                else emb.signatures(ex.restored(self._desc(kp)), kp["words"])
                for kp in self._keypoints_many(ids)]

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        """Hamming embedding similarity of a query's signatures to images by id."""
        sims = self._embedding().similarities(query, self.signatures(ids), self.index.g)
        return {int(i): float(v) for i, v in zip(ids, sims, strict=True)}

    def _embedding(self) -> HammingEmbedding:
        emb = self.vocabulary.embedding
        if emb is None:
            raise ParameterError(f"{self.path}: binary descriptors have no Hamming embedding")
        return emb

    def _desc(self, kp: dict[str, np.ndarray]) -> np.ndarray:
        if "desc" not in kp:
            raise FormatError(describe(self.path, "made by an older vocabtree without stored descriptors; "
                                                  "rebuild it to verify"))
        return kp["desc"]

    def sides(self, ids: Sequence[int], cfg: VerifyConfig | None = None) -> list[Side]:
        """The stored data verification needs of database images (no image is read), their rows
        read in one catalogue query."""
        cfg = cfg or VerifyConfig()
        voc, out = self.vocabulary, []
        for row in self._rows(ids):
            kp = self._keypoints_of(row)
            out.append(Side(kp["xy"], self._desc(kp), voc.nodes_at(kp["words"], cfg.match_levels),
                            work_scale(row.width, row.height, voc.feature), kp["size"], kp["angle"]))
        return out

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
        return self.index.idf.copy()

    def info(self) -> dict:
        """Counts, sizes and parameters, JSON-ready."""
        st = self._st
        vocab_file = st.vocabulary_path() if st.root is not None else None
        return {
            "path": str(st.where),
            "format_version": st.header["format_version"],
            "images": self.index.n_images,
            "words": self.vocabulary.n_words,
            "score_levels": self.config.score_levels,
            "beam": self.config.beam,
            "postings": self.index.n_postings,
            "segments": len(self.index.segments),
            "bytes_on_disk": st.bytes_on_disk(),
            "weighting": self.config.weighting,
            "score": self.config.score,
            "vocabulary": {**self.vocabulary.info(vocab_file), "sha256": self.vocabulary_digest,
                           "updated": bool(st.generation.get("vocabulary"))},
        }


class _VocabularyMoved(Exception):
    """A reader found stored words of a vocabulary newer than its own (see ``_check_vocabulary``)."""


def _current_vocabulary(st: Store) -> Vocabulary:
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


def new_content(results: Iterable[tuple[object, Extracted | ImageError]], known: dict[str, int | str],
                report: AddReport, batch_size: int, total: int | None = None,
                show_progress: bool | None = None) -> Iterator[list[tuple[str, Extracted, object]]]:
    """The new content among extraction results (:func:`~vocabtree.features.extract_many`'s, in
    input order), in batches of ``batch_size`` ``(name, extracted, source)``; unreadable inputs
    go to ``report.skipped``, content already in ``known`` (sha256 -> id, extended as it goes)
    to ``report.duplicates``."""
    pending: list[tuple[str, Extracted, object]] = []
    for src, res in progress(results, total=total, desc="adding", enabled=show_progress):
        name = os.fspath(source_name(src))
        if isinstance(res, ImageError):
            report.skipped.append((name, str(res)))
            report.errors.append(res)
        elif res.features is None or res.sha256 in known:
            report.duplicates.append((name, known[res.sha256]))
        else:
            known[res.sha256] = f"(this batch: {name})"
            pending.append((name, res, src))
        if len(pending) >= batch_size:
            yield pending
            pending = []
    if pending:
        yield pending


class _Stages:
    """Milliseconds per stage into ``out`` (when there is one)."""

    def __init__(self, out: dict[str, float] | None) -> None:
        self.out, self.t = out, time.perf_counter()

    def done(self, stage: str) -> None:
        if self.out is not None:
            t = time.perf_counter()
            self.out[stage] = round((t - self.t) * 1000, 2)
            self.t = t


def _keypoint_arrays(feats: Sequence[Features], words: Sequence[np.ndarray], voc: Vocabulary) -> dict:
    """What a batch stores per feature for verification and the embedding (docs/formats.md)."""
    ex = extractor(voc.feature.kind)
    images = [_with_signatures({
        "xy": f.xy.astype(np.float32), "size": f.size.astype(np.float16),
        "angle": f.angle.astype(np.float16), "words": np.asarray(w, np.int32),
        "desc": ex.storable(f.descriptors)}, voc) for f, w in zip(feats, words, strict=True)]
    return {k: np.concatenate([kp[k] for kp in images]) for k in images[0]}


def _with_signatures(kp: dict, voc: Vocabulary) -> dict:
    """One image's ``kp`` with the signatures (``sig``) of its stored descriptors and their
    ``twins``, when ``voc`` embeds them: computed from the stored descriptors, so a database
    that lacks them computes the same ones."""
    if voc.embedding is None:
        return kp
    sig = voc.embedding.signatures(extractor(voc.feature.kind).restored(kp["desc"]), kp["words"])
    return {**kp, "sig": sig.bits, "twins": sig.twins}


def _header(vocabulary: Vocabulary, config: IndexConfig) -> dict:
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
        "feature": vocabulary.feature.to_dict(),
        "vocabulary": {**vocabulary.info(), "sha256": vocabulary.digest},
        "created_at": now(),
    }
