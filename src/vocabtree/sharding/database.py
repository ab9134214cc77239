"""``ShardedDatabase``: K shards (:class:`~vocabtree.database.Shard`) behind the one
:class:`~vocabtree.database.Index` interface, as faiss's ``IndexShards`` puts indexes behind its own.

- **Ids are global and stable**: the image of local id ``i`` in shard ``s`` of ``K`` has id
  ``i * K + s``; no table to keep, no id ever reused. This class is the only place that maps ids
  and merges the shards' answers, whatever the shards are: databases opened here, or proxies of
  shards held by Dask actors (:mod:`vocabtree.distributed.actors`).
- **Scores are global**: the document frequencies and image counts of all shards give one idf,
  and every shard scores with it (:meth:`Database.set_idf`), so a query returns what one database
  holding all the images returns (scores equal to float rounding: the votes are summed in another
  order).
- **Writers**: new images go to the shard with the fewest images (ties: the lowest); a changed
  file goes to the shard that holds it, and is replaced there in one commit. A writer takes a
  shard's lock only to write to it; when that shard is busy it uses the next free one, so K
  writers (on K machines sharing the directory) ingest in parallel.
- **Layout changes** (a vocabulary update switches every shard at once, :mod:`.update`) are
  followed by :meth:`refresh`, which reopens the shards the manifest names.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from ..config import INT64_MAX, IndexConfig, QueryConfig, VerifyConfig, updated
from ..database import Database, Hit, Shard, VocabularyMoved
from ..errors import NotFound, Unavailable
from ..features import Features
from ..search import Query, Trace, search
from ..storage.manifest import read_manifest, shard_name
from ..storage.store import disk_usage
from ..verify import Verification
from ..vocab import Vocabulary
from ..vocab.embedding import Signatures
from .files import make_sharded, open_all
from .writes import ShardedWrites


class ShardedDatabase(ShardedWrites):
    """Shards behind one index. Open one with :func:`vocabtree.open_database` or :meth:`open`,
    create one with :meth:`create`."""

    # ------------------------------------------------------------------ life cycle

    @classmethod
    def create(cls, path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike, shards: int,
               config: IndexConfig | None = None, **changes) -> ShardedDatabase:
        """Create an empty sharded database of ``shards`` shards at ``path`` (a new directory),
        built under a temporary name and renamed: nothing is left behind in any outcome."""
        make_sharded(path, vocabulary, shards, updated(config, IndexConfig, changes))
        return cls.open(path, writable=True)

    @classmethod
    def open(cls, path: str | os.PathLike, writable: bool = False,
             wait: float | None = None) -> ShardedDatabase:
        """Open a sharded database here. ``writable`` allows adds and removes; each takes the lock
        of the shards it writes to, waiting up to ``wait`` seconds (default :class:`AddConfig`'s)."""
        root = Path(path)
        names = read_manifest(root)["shards"]
        shards = open_all([root / n for n in names], Database.open, Database.close)
        try:
            return cls(shards, root, names=names, opener=Database.open, writable=writable, wait=wait)
        except BaseException:
            for s in shards:
                s.close()
            raise

    # ------------------------------------------------------------------ reading

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]:
        shard, local = self._shard_of(image_id)
        return shard.keypoints(local)

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        return self._per_image(ids, lambda s, local: s.words(local))

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        return self._per_image(ids, lambda s, local: s.signatures(local))

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        """By the shard that holds each image (every shard scores with the global idf)."""
        out = self._by_shard(ids, lambda s, local: s.embedding_scores(query, local))
        return {int(i): out[int(i)] for i in ids}

    def entry(self, image_id: int) -> dict:
        shard, local = self._shard_of(image_id)
        return {**shard.entry(local), "id": int(image_id)}

    def locate(self, image_id: int, image_root: str | os.PathLike | None = None) -> Path:
        shard, local = self._shard_of(image_id)
        return shard.locate(local, image_root)

    def ids_of(self, paths: Iterable[str]) -> dict[str, list[int]]:
        paths = list(paths)
        out: dict[str, list[int]] = {p: [] for p in paths}
        for s, found in enumerate(self._each(lambda _, sh: sh.ids_of(paths))):
            for p, ids in found.items():
                out[p] += [self.ids.gid(s, i) for i in ids]
        return {p: sorted(v) for p, v in out.items()}

    def count_below(self, image_id: int) -> int:
        """How many images have a global id below ``image_id``."""
        return sum(self._each(lambda k, s: s.count_below(self.ids.local_start(image_id, k))))

    def rows_from(self, start: int, limit: int) -> list[dict]:
        """At most ``limit`` catalogue rows of global ids ``start`` and up, by id: each shard's
        first ``limit`` from there, merged."""
        parts = self._each(lambda k, s: s.rows_from(self.ids.local_start(start, k), limit))
        rows = [{**r, "id": self.ids.gid(k, r["id"])} for k, part in enumerate(parts) for r in part]
        return sorted(rows, key=lambda r: r["id"])[:limit]

    def rows(self, offset: int = 0, limit: int | None = None) -> list[dict]:
        """Catalogue rows by global id, from the ``offset``-th, at most ``limit``: the first id of
        the page is found by bisection on :meth:`count_below` (no shard reads a row before it)."""
        limit = INT64_MAX if limit is None else int(limit)
        if offset <= 0:
            return self.rows_from(0, limit)
        hi = 1
        while self.count_below(hi) <= offset:
            if hi > INT64_MAX // 2:
                return []
            hi *= 2
        lo = 0  # count_below(lo) <= offset < count_below(hi)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if self.count_below(mid) <= offset else (lo, mid)
        return self.rows_from(lo, limit)

    def idf(self) -> np.ndarray:
        """The idf of every index term over all shards (what every shard scores with)."""
        return self._idf.copy()

    def frequencies(self) -> tuple[int, np.ndarray]:
        counts = self._each(lambda _, s: s.frequencies())
        return sum(n for n, _ in counts), np.sum([df for _, df in counts], axis=0)

    def set_idf(self, idf: np.ndarray | None) -> None:
        """Score every shard with this idf; None goes back to the shards' own global one."""
        if idf is None:
            self._globalise()
        else:
            self._idf = np.asarray(idf, np.float32)
            self._each(lambda _, s: s.set_idf(self._idf))

    def info(self) -> dict:
        """Counts, sizes and parameters, JSON-ready (and each shard's)."""
        per = self._each(lambda _, s: s.info())
        first = per[0]
        names = self._names or [shard_name(i) for i in range(self.n_shards)]
        return {
            "path": str(self.path), "format_version": first["format_version"], "shards": self.n_shards,
            "images": sum(p["images"] for p in per), "words": first["words"],
            "score_levels": first["score_levels"], "beam": first["beam"],
            "postings": sum(p["postings"] for p in per), "segments": sum(p["segments"] for p in per),
            "bytes_on_disk": disk_usage(self.root) if self.root is not None else
            sum(p["bytes_on_disk"] for p in per),
            "weighting": first["weighting"], "score": first["score"], "idf": first["idf"],
            "vocabulary": first["vocabulary"],
            "per_shard": [{"name": n, "images": p["images"], "postings": p["postings"],
                           "bytes_on_disk": p["bytes_on_disk"]} for n, p in zip(names, per, strict=True)],
        }

    # ------------------------------------------------------------------ querying

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """As :meth:`Database.scores`, indexed by global id."""
        ids = self.ids
        parts = self._each(lambda k, s: s.scores(words, score=score, stop_words=stop_words,
                                                 unmatched=unmatched, max_id=ids.local_max_id(max_id, k)))
        out = np.full(max(len(p) for p in parts) * self.n_shards, -np.inf, np.float32)
        for k, p in enumerate(parts):
            out[self.ids.gid(k, np.arange(len(p)))] = p
        return out

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None,
                    **changes) -> list[Hit]:
        """Each shard's best ``top``, merged (score descending, then id)."""
        config = updated(config, QueryConfig, changes)
        parts = self._each(lambda k, s: s.query_words(
            words, updated(config, QueryConfig, {"max_id": self.ids.local_max_id(config.max_id, k)})))
        hits = [Hit(self.ids.gid(k, h.id), h.path, h.score) for k, part in enumerate(parts) for h in part]
        hits.sort(key=lambda h: (-h.score, h.id))
        return hits[: config.top]

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        """Verification by the shard that holds each candidate's keypoints."""
        out = self._by_shard(ids, lambda s, local: s.verify(features, words, local, config))
        return {int(i): out[int(i)] for i in ids}

    def query(self, image: str | os.PathLike | bytes | Features | Query, config: QueryConfig | None = None,
              timings: dict[str, float] | None = None, trace: Trace | None = None,
              **changes) -> list[Hit]:
        """As :meth:`Database.query` (:mod:`vocabtree.search.pipeline`), over the shards; a query
        that a write overtook is answered again from the new shards (a new layout, a shard whose
        stored words moved on, :class:`VocabularyMoved`, or an image it scored that was removed)."""
        config = updated(config, QueryConfig, changes)
        try:
            return search(self, image, config, timings, trace)
        except Exception as e:
            if self._layout_changed():
                self._reopen()
            elif isinstance(e, VocabularyMoved | NotFound):  # a write committed meanwhile
                self.refresh()
            else:
                raise
            return search(self, image, config, timings, trace)

    def unavailable(self) -> list[str]:
        """One line for each shard that cannot answer now (its worker lost and none to take it),
        each asked once: what the service's health route lists."""
        def probe(_: int, shard: Shard) -> str | None:
            try:
                len(shard)
            except Unavailable as e:
                return str(e)
            return None

        return [m for m in self._each(probe) if m]
