"""``Database``: images in, ranked images out — features, vocabulary, inverted file and store tied up."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import scoring, store
from .errors import Error, FormatError, ImageError, ParameterError, describe
from .features import Extracted, Features, extract, extract_many, work_scale
from .invfile import InvertedFile, Segment, top_k
from .progress import progress
from .verify import Side, Verification, VerifyConfig, rerank, storable, verify_pair
from .vocabulary import Vocabulary, vocabulary_info

log = logging.getLogger(__name__)

#: Bytes stored per feature besides its descriptor, for geometric verification: x, y (float32),
#: size and angle (float16), word id (int32). The descriptor adds its own size as uint8 (SIFT and
#: RootSIFT 128, ORB 32, BRISK 64, AKAZE 61).
KEYPOINT_BYTES = 16
#: Default number of top candidates that ``query(..., verify=True)`` verifies.
DEFAULT_VERIFY_TOP = 20
#: Default index terms per feature: the leaf and its 3 ancestors (Nistér & Stewénius score every
#: level; the coarser ones forgive descent errors). Measured in docs/tuning.md.
DEFAULT_SCORE_LEVELS = 4
#: Default beam width of the tree descent (3 nearest nodes expanded per level).
DEFAULT_BEAM = 3


@dataclass(frozen=True)
class Hit:
    """One query result: database image id, its path as given to ``add``, its score, and with
    ``verify=True`` the :class:`~vocabtree.verify.Verification` (None when not verified)."""

    id: int
    path: str
    score: float
    verification: Verification | None = None


@dataclass
class AddReport:
    """What :meth:`Database.add` did: new ids, and the inputs it skipped with the reason."""

    ids: list[int] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    duplicates: list[tuple[str, int | str]] = field(default_factory=list)


class Database:
    """An image database on disk. Make one with :meth:`create`, reopen it with :meth:`open`."""

    def __init__(self, st: store.Store, vocabulary: Vocabulary) -> None:
        self._store = st
        self.vocabulary = vocabulary
        self.weighting: str = st.header["weighting"]
        self.score: str = st.header["score"]
        self.score_levels: int = int(st.header.get("score_levels", 1))
        self.beam: int = int(st.header.get("beam", 1))
        self._keypoint_files: dict[str, dict[str, np.ndarray]] = {}
        self._load_index()

    # ------------------------------------------------------------------ life cycle

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        vocabulary: Vocabulary | str | os.PathLike,
        *,
        weighting: str = "tf-idf",
        score: str = "l1",
        score_levels: int = DEFAULT_SCORE_LEVELS,
        beam: int = DEFAULT_BEAM,
    ) -> Database:
        """Create an empty database at ``path`` (a new directory) with ``vocabulary``.

        ``score_levels``: how many of the tree's deepest levels are index terms (see
        :meth:`Vocabulary.terms`); 1 scores leaves only. ``beam``: width of the tree descent that
        quantises database and query features alike (:meth:`Vocabulary.quantize`).
        """
        scoring.check(weighting, score)
        if not 1 <= score_levels <= 12:
            raise ParameterError(f"score_levels must be in 1..12 (got {score_levels})")
        if not 1 <= beam <= 64:
            raise ParameterError(f"beam must be in 1..64 (got {beam})")
        source = None
        if not isinstance(vocabulary, Vocabulary):
            source = Path(vocabulary)
            vocabulary = Vocabulary.load(source)
        header = {
            "weighting": weighting,
            "score": score,
            "score_levels": score_levels,
            "beam": beam,
            "feature": vocabulary.feature.to_dict(),
            "vocabulary": vocabulary_info(vocabulary),
            "created_at": store.now(),
        }

        def write_vocabulary(dest: Path) -> None:
            if source is not None:
                dest.write_bytes(source.read_bytes())
            else:
                vocabulary.save(dest)

        st = store.Store.create(path, header, write_vocabulary)
        return cls(st, Vocabulary.load(st.root / store.VOCABULARY))

    @classmethod
    def open(cls, path: str | os.PathLike, writable: bool = False) -> Database:
        """Open an existing database; ``writable`` takes the writer lock."""
        st = store.Store.open(path, writable=writable)
        try:
            return cls(st, Vocabulary.load(st.root / store.VOCABULARY))
        except Error:
            st.close()
            raise

    def close(self) -> None:
        self._store.close()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def path(self) -> Path:
        return self._store.root

    def __len__(self) -> int:
        return self.index.n_images

    def _load_index(self) -> None:
        """Map the current generation's arrays; a reader racing a writer's commit retries."""
        for attempt in range(3):
            try:
                return self._map_generation()
            except FormatError:
                if self._store.writable or attempt == 2:
                    raise
                latest = self._store.read_generation()
                if latest == self._store.generation:
                    raise  # really damaged, not superseded
                self._store.generation = latest

    def _map_generation(self) -> None:
        st = self._store
        gen = st.generation
        self._segment_names = list(gen["segments"])
        segments = [Segment(**st.read_arrays(n)[1]) for n in self._segment_names]
        n_words = self.vocabulary.n_nodes
        if gen["state"] is None:
            self.index = InvertedFile(n_words, self.weighting, segments)
            return
        _, a = st.read_arrays(gen["state"])
        try:
            self.index = InvertedFile(
                n_words, self.weighting, segments, a["n_features"], a["alive"], a["df"],
                norms=(a["norm1"], a["norm2"]),
            )
        except (KeyError, ValueError):
            raise FormatError(describe(st.path(gen["state"]), "damaged state file")) from None
        if len(self.index.df) != n_words or any(len(s.offsets) != n_words + 1 for s in segments):
            raise FormatError(describe(st.root, "index does not match its vocabulary"))

    def _writable(self) -> None:
        if not self._store.writable:
            raise Error(describe(self.path, "opened read-only; use Database.open(path, writable=True)"))

    # ------------------------------------------------------------------ adding

    def add(
        self,
        images: Iterable[str | os.PathLike | bytes],
        *,
        batch_size: int = 256,
        show_progress: bool | None = None,
    ) -> AddReport:
        """Index images (paths or bytes). Bad files are skipped with a warning, never fatal.

        Work is committed every ``batch_size`` images; if the process dies, completed batches
        stay and re-running the same call skips what is already indexed (same sha256).
        """
        self._writable()
        images = list(images)
        report = AddReport()
        known = {
            r[0]: r[1] for r in self._store.conn.execute("SELECT sha256, id FROM images")
        }
        pending: list[tuple[str, Extracted]] = []
        # already indexed content is recognised by its hash before any decoding
        results = extract_many(images, self.vocabulary.feature, skip=known.__contains__)
        for src, res in progress(results, total=len(images), desc="adding", enabled=show_progress):
            name = "<bytes>" if isinstance(src, bytes) else os.fspath(src)
            if isinstance(res, ImageError):
                log.warning("skipped %s", res)
                report.skipped.append((name, str(res)))
                continue
            if res.features is None or res.sha256 in known:
                log.warning("%s: already indexed as image %s, skipped", name, known[res.sha256])
                report.duplicates.append((name, known[res.sha256]))
                continue
            known[res.sha256] = f"(this batch: {name})"
            pending.append((name, res))
            if len(pending) >= batch_size:
                report.ids += self._commit_batch(pending)
                pending = []
        if pending:
            report.ids += self._commit_batch(pending)
        return report

    def add_features(
        self, features: Sequence[Features], paths: Sequence[str], sha256: Sequence[str] | None = None
    ) -> list[int]:
        """Index precomputed features (one commit); ``paths`` are what query results report."""
        self._writable()
        if len(features) != len(paths):
            raise ParameterError("add_features: features and paths differ in length")
        hashes = sha256 or [""] * len(paths)
        return self._commit_batch(
            [(p, Extracted(f, h)) for p, f, h in zip(paths, features, hashes, strict=True)]
        )

    def _commit_batch(self, batch: list[tuple[str, Extracted]]) -> list[int]:
        st, inv = self._store, self.index
        words = [self.vocabulary.quantize(e.features.descriptors, self.beam) for _, e in batch]
        bows = [self._bag(w) for w in words]
        try:
            ids = inv.add(bows)
            compacted = inv.maybe_compact()
            inv.refresh()
            if compacted:
                names = [st.write_arrays("seg", inv.segments[0].arrays())]
            else:
                names = self._segment_names + [st.write_arrays("seg", inv.segments[-1].arrays())]
            feats = [e.features for _, e in batch]
            kp_name = st.write_arrays("kp", {
                "xy": np.concatenate([f.xy for f in feats]).astype(np.float32),
                "size": np.concatenate([f.size for f in feats]).astype(np.float16),
                "angle": np.concatenate([f.angle for f in feats]).astype(np.float16),
                "words": np.concatenate(words).astype(np.int32),
                "desc": np.concatenate([storable(f.descriptors, self.vocabulary.feature.kind)
                                        for f in feats]),
            })
            state = st.write_arrays("state", inv.state_arrays())
            offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])[:-1]])
            added = store.now()
            rows = [
                (int(i), p, e.features.width, e.features.height, len(e.features), e.sha256,
                 added, kp_name, int(o))
                for i, (p, e), o in zip(ids, batch, offsets, strict=True)
            ]
            st.commit(names, state, insert=rows)
        except BaseException:
            self._load_index()  # back to what is on disk
            raise
        self._segment_names = names
        return [int(i) for i in ids]

    def _bag(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return scoring.bag_of_words(self.vocabulary.terms(words, self.score_levels))

    # ------------------------------------------------------------------ removing

    def remove(self, ids: Iterable[int]) -> None:
        """Remove images by id (their postings are dropped at the next merge)."""
        self._writable()
        ids = sorted({int(i) for i in ids})
        known = {r[0] for r in self._store.conn.execute(
            f"SELECT id FROM images WHERE id IN ({','.join('?' * len(ids))})", ids)}
        missing = [i for i in ids if i not in known]
        if missing:
            raise ParameterError(f"{self.path}: no image with id {', '.join(map(str, missing))}")
        if not ids:
            return
        bows = [self._bag(self.keypoints(i)["words"]) for i in ids]
        st, inv = self._store, self.index
        try:
            inv.remove(np.array(ids), bows)
            if inv.maybe_compact(force=inv.n_slots > 2 * max(inv.n_images, 1)):
                self._segment_names = [st.write_arrays("seg", inv.segments[0].arrays())]
            inv.refresh()
            st.commit(self._segment_names, st.write_arrays("state", inv.state_arrays()), delete=ids)
        except BaseException:
            self._load_index()
            raise

    # ------------------------------------------------------------------ reading

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]:
        """Stored ``xy``, ``size``, ``angle``, ``words`` and ``desc`` (uint8) of an image's
        features (``desc`` is missing in databases of format version 1)."""
        row = self._store.conn.execute(
            "SELECT keypoints, kp_offset, n_features FROM images WHERE id=?", (int(image_id),)
        ).fetchone()
        if row is None:
            raise ParameterError(f"{self.path}: no image with id {image_id}")
        name, off, n = row
        if name not in self._keypoint_files:
            self._keypoint_files[name] = self._store.read_arrays(name)[1]
        arrays = self._keypoint_files[name]
        return {k: v[off : off + n] for k, v in arrays.items()}

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        """Path (as given to add) of each id."""
        ids = [int(i) for i in ids]
        out: dict[int, str] = {}
        for chunk in range(0, len(ids), 500):
            part = ids[chunk : chunk + 500]
            out.update(self._store.conn.execute(
                f"SELECT id, path FROM images WHERE id IN ({','.join('?' * len(part))})", part))
        return out

    def images(self) -> list[dict]:
        """Every catalogue row, by id."""
        cur = self._store.conn.execute(
            "SELECT id, path, width, height, n_features, sha256, added_at FROM images ORDER BY id")
        cols = [c[0] for c in cur.description]
        return [dict(zip(cols, r, strict=True)) for r in cur]

    # ------------------------------------------------------------------ querying

    def query(
        self,
        image: str | os.PathLike | bytes | Features,
        *,
        top: int = 10,
        score: str | None = None,
        stop_words: int = 0,
        verify: bool = False,
        verify_top: int = DEFAULT_VERIFY_TOP,
        verify_config: VerifyConfig | None = None,
    ) -> list[Hit]:
        """The ``top`` most similar database images, best first.

        With ``verify``, the ``verify_top`` best candidates are verified geometrically
        (:mod:`vocabtree.verify`) and re-ranked: verified ones first, by inliers, then the rest in
        score order. Each verified-or-tried hit carries its ``verification``.
        """
        feats = image if isinstance(image, Features) else extract(image, self.vocabulary.feature)
        words = self.vocabulary.quantize(feats.descriptors, self.beam)
        if not verify:
            return self.query_words(words, top=top, score=score, stop_words=stop_words)
        if verify_top < 1:
            raise ParameterError(f"verify_top must be >= 1 (got {verify_top})")
        cfg = verify_config or VerifyConfig()
        hits = self.query_words(words, top=max(top, verify_top), score=score,
                                stop_words=stop_words)
        q = Side(feats.xy, storable(feats.descriptors, self.vocabulary.feature.kind),
                 self.vocabulary.nodes_at(words, cfg.match_levels),
                 work_scale(feats.width, feats.height, self.vocabulary.feature))
        sides = [self.side(h.id, cfg) for h in hits[:verify_top]]  # SQLite: this thread only
        with ThreadPoolExecutor(os.cpu_count() or 1) as pool:  # OpenCV and the kernel drop the GIL
            done = pool.map(lambda d: verify_pair(q, d, cfg, self.vocabulary.binary), sides)
            results = {h.id: v for h, v in zip(hits, done, strict=False)}  # hits may be longer
        by_id = {h.id: h for h in hits}
        order = rerank([h.id for h in hits], results)
        return [Hit(i, by_id[i].path, by_id[i].score, results.get(i)) for i in order[:top]]

    def side(self, image_id: int, cfg: VerifyConfig | None = None) -> Side:
        """The stored data verification needs of one database image (no image is read)."""
        cfg = cfg or VerifyConfig()
        kp = self.keypoints(image_id)
        if "desc" not in kp:
            raise Error(describe(self.path, "made by an older vocabtree without stored descriptors; "
                                            "rebuild it to verify"))
        w, h = self._store.conn.execute(
            "SELECT width, height FROM images WHERE id=?", (int(image_id),)).fetchone()
        return Side(kp["xy"], kp["desc"], self.vocabulary.nodes_at(kp["words"], cfg.match_levels),
                    work_scale(w, h, self.vocabulary.feature))

    def query_words(
        self, words: np.ndarray, *, top: int = 10, score: str | None = None, stop_words: int = 0
    ) -> list[Hit]:
        """Like :meth:`query`, for a query already quantised to word ids."""
        if top < 1:
            raise ParameterError(f"top must be >= 1 (got {top})")
        uw, cnt = self._bag(words)
        scores = self.index.scores(uw, cnt, score or self.score, stop_words)
        best = top_k(scores, top)
        paths = self.paths(best)
        return [Hit(int(i), paths[int(i)], float(scores[i])) for i in best]

    def info(self) -> dict:
        """Counts, sizes and parameters, JSON-ready."""
        return {
            "path": str(self.path),
            "format_version": self._store.header["format_version"],
            "images": self.index.n_images,
            "words": self.vocabulary.n_words,
            "score_levels": self.score_levels,
            "beam": self.beam,
            "postings": self.index.n_postings,
            "segments": len(self.index.segments),
            "bytes_on_disk": self._store.bytes_on_disk(),
            "weighting": self.weighting,
            "score": self.score,
            "vocabulary": vocabulary_info(self.vocabulary, self.path / store.VOCABULARY),
        }
