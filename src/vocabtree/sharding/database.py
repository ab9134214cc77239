"""``ShardedDatabase``: K ordinary databases (shards) behind the :class:`~vocabtree.Database` interface.

- **Ids are global and stable**: the image of local id ``i`` in shard ``s`` of ``K`` has id
  ``i * K + s``; no table to keep, no id ever reused.
- **Scores are global**: the document frequencies and image counts of all shards give one idf,
  and every shard's image norms are computed with it (:meth:`Database.set_idf`), so a query
  returns what one database holding all the images returns (scores equal to float rounding: the
  votes are summed in another order).
- **Writers**: new images go to the shard with the fewest images (ties: the lowest); a changed
  file goes to the shard that holds it, and is replaced there in one commit. A writer takes a
  shard's lock only to write to it; when that shard is busy it uses the next free one, so K
  writers (on K machines sharing the directory) ingest in parallel.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..config import AddConfig, IndexConfig, QueryConfig, VerifyConfig, default, updated
from ..database import AddReport, Database, Hit, ImageIndex, new_content
from ..errors import Busy, FormatError, NotFound, ParameterError, ReadOnly, describe
from ..features import Extracted, Features, extract_many
from ..features.decode import ImageSources, image_list, is_file
from ..index import weights
from ..storage.manifest import read_manifest, shard_name, share_file, write_manifest
from ..storage.store import VOCABULARY, Exists, disk_usage, now, remove_dir
from ..verify import Verification
from ..vocab import Vocabulary
from ..vocab.embedding import Signatures


def split_ids(ids: Iterable[int], n_shards: int) -> dict[int, list[int]]:
    """Global ids as local ids by shard (id ``i * K + s`` is local ``i`` of shard ``s``)."""
    out: dict[int, list[int]] = {}
    for i in ids:
        out.setdefault(int(i) % n_shards, []).append(int(i) // n_shards)
    return out


def local_max_id(max_id: int | None, shard: int, n_shards: int) -> int | None:
    """The largest local id of ``shard`` whose global id is at most ``max_id`` (-1: none)."""
    return None if max_id is None else (int(max_id) - shard) // n_shards


class ShardedDatabase(ImageIndex):
    """A sharded database. Make one with :meth:`create`, reopen it with :meth:`open`."""

    def __init__(self, root: Path, shards: list[Database], writable: bool, wait: float) -> None:
        self.root, self.shards = root, shards
        self.writable, self.wait = writable, wait
        self.vocabulary = shards[0].vocabulary
        self.config = shards[0].config
        digests = {s.vocabulary_digest for s in shards}
        if len(digests) != 1:
            raise FormatError(describe(root, "its shards have different vocabularies"))
        self._globalise()

    # ------------------------------------------------------------------ life cycle

    @classmethod
    def create(cls, path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike, shards: int,
               config: IndexConfig | None = None, **changes) -> ShardedDatabase:
        """Create an empty sharded database of ``shards`` shards at ``path`` (a new directory),
        built under a temporary name and renamed: nothing is left behind in any outcome."""
        config = updated(config, IndexConfig, changes)
        if shards < 1:
            raise ParameterError(f"shards must be >= 1 (got {shards})")
        root = Path(path)
        if root.exists() or root.is_symlink():
            raise Exists(describe(root, "already exists"))
        tmp = root.with_name(f".{root.name}.creating-{os.getpid()}-{os.urandom(4).hex()}")
        try:
            tmp.mkdir(parents=True)
            vocab_file = tmp / VOCABULARY
            if isinstance(vocabulary, Vocabulary):
                vocabulary.save(vocab_file)
            else:
                shutil.copyfile(vocabulary, vocab_file)
            names = [shard_name(i) for i in range(shards)]
            for name in names:
                Database.create(tmp / name, vocab_file, config).close()
                share_file(vocab_file, tmp / name / VOCABULARY)
            write_manifest(tmp, names, now())
            try:
                os.rename(tmp, root)
            except OSError as e:
                raise Exists(describe(root, "already exists")) from e
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls.open(root, writable=True)

    @classmethod
    def open(cls, path: str | os.PathLike, writable: bool = False,
             wait: float | None = None) -> ShardedDatabase:
        """Open a sharded database. ``writable`` allows adds and removes; each takes the lock of
        the shards it writes to, waiting up to ``wait`` seconds (default :class:`AddConfig`'s)."""
        root = Path(path)
        manifest = read_manifest(root)
        shards: list[Database] = []
        try:
            for name in manifest["shards"]:
                shards.append(Database.open(root / name))
            return cls(root, shards, writable, default(AddConfig, "wait") if wait is None else wait)
        except BaseException:
            for s in shards:
                s.close()
            raise

    def close(self) -> None:
        """Close every shard; any later call raises :class:`vocabtree.Error`."""
        for s in self.shards:
            s.close()

    def destroy(self) -> None:
        """Delete the sharded database from disk and close it (a writer only)."""
        self._need_writable()
        remove_dir(self.root, self.close)

    def __enter__(self) -> ShardedDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def path(self) -> Path:
        return self.root

    @property
    def n_shards(self) -> int:
        return len(self.shards)

    def __len__(self) -> int:
        return sum(len(s) for s in self.shards)

    def __repr__(self) -> str:
        return (f"ShardedDatabase({str(self.root)!r}, shards={self.n_shards}, images={len(self)}, "
                f"words={self.vocabulary.n_words}, feature={self.vocabulary.feature.kind!r})")

    def _globalise(self) -> None:
        """One idf from all shards' document frequencies; every shard scores with it."""
        n = sum(len(s) for s in self.shards)
        df = np.sum([s.index.df.astype(np.int64) for s in self.shards], axis=0)
        self._idf = weights.idf(df, n)
        for s in self.shards:
            s.set_idf(self._idf)

    def refresh(self) -> bool:
        """Pick up what other processes committed to any shard; returns whether anything changed."""
        changed = [s.refresh() for s in self.shards]
        if any(changed):
            self._globalise()
        return any(changed)

    def differences(self, vocabulary: Vocabulary | str | os.PathLike | None = None,
                    **settings) -> list[tuple[str, object, object]]:
        """As :meth:`Database.differences` (every shard was created alike)."""
        return self.shards[0].differences(vocabulary, **settings)

    @property
    def vocabulary_digest(self) -> str:
        return self.shards[0].vocabulary_digest

    # ------------------------------------------------------------------ ids

    def _gid(self, shard: int, local: int) -> int:
        return int(local) * self.n_shards + shard

    def _shard_of(self, image_id: int) -> tuple[Database, int]:
        if int(image_id) < 0:
            raise NotFound(f"{self.root}: no image with id {image_id}")
        return self.shards[int(image_id) % self.n_shards], int(image_id) // self.n_shards

    # ------------------------------------------------------------------ writing

    def _need_writable(self) -> None:
        if not self.writable:
            raise ReadOnly(describe(self.root, "opened read-only; use "
                                               "ShardedDatabase.open(path, writable=True)"))

    @contextmanager
    def _writers(self) -> Iterator[dict[int, Database]]:
        """Writers opened on demand (see :meth:`_writer`), all closed at the end."""
        open_: dict[int, Database] = {}
        try:
            yield open_
        finally:
            for w in open_.values():
                w.close()
            self.refresh()

    def _writer(self, writers: dict[int, Database], shard: int, wait: float) -> Database:
        if shard not in writers:
            writers[shard] = self.shards[shard].writer(wait)
        return writers[shard]

    def _free_shard(self, writers: dict[int, Database], sizes: list[int], wait: float) -> int:
        """The least filled shard whose lock this process has or can take now; when every one is
        busy, the least filled after waiting ``wait`` seconds for it."""
        order = sorted(range(self.n_shards), key=lambda s: (sizes[s], s))
        for s in order:
            if s in writers:
                return s
            try:
                self._writer(writers, s, 0.0)
                return s
            except Busy:
                continue
        self._writer(writers, order[0], wait)
        return order[0]

    def add(self, images: ImageSources, config: AddConfig | None = None, *,
            show_progress: bool | None = None, extract: Callable | None = None, **changes) -> AddReport:
        """As :meth:`Database.add`, over the shards (ids are global)."""
        config = updated(config, AddConfig, changes)
        self._need_writable()
        images = image_list(images)
        known: dict[str, int | str] = {}
        for s, shard in enumerate(self.shards):
            known.update((h, self._gid(s, i)) for h, i in shard.hashes().items())
        report = AddReport()
        results = (extract or extract_many)(images, self.vocabulary.feature, config.workers,
                                            known.__contains__)
        with self._writers() as writers:
            sizes = [len(s) for s in self.shards]
            for batch in new_content(results, known, report, config.batch_size, len(images), show_progress):
                self._index(batch, report, writers, sizes, config.wait)
        return report

    def _index(self, batch: list[tuple[str, Extracted, object]], report: AddReport,
               writers: dict[int, Database], sizes: list[int], wait: float) -> None:
        """Deal a batch over the shards and commit each shard's part; ids in input order."""
        files = [n for n, _, src in batch if is_file(src)]
        holder = {p: s for s, shard in enumerate(self.shards)
                  for p, ids in shard.ids_of(files).items() if ids}
        parts: dict[int, list[int]] = {}
        for k, (name, _, _) in enumerate(batch):
            s = holder.get(name)
            if s is None:
                s = self._free_shard(writers, sizes, wait)
            else:
                self._writer(writers, s, wait)
            sizes[s] += 1
            parts.setdefault(s, []).append(k)
        new: dict[int, int] = {}
        for s, ks in sorted(parts.items()):
            ids, changed = writers[s].index_batch([batch[k] for k in ks])
            new.update((k, self._gid(s, i)) for k, i in zip(ks, ids, strict=True))
            report.updated += [(n, self._gid(s, o), self._gid(s, i)) for n, o, i in changed]
        report.ids += [new[k] for k in range(len(batch))]

    def add_features(self, features: Sequence[Features], paths: Sequence[str],
                     sha256: Sequence[str] | None = None,
                     words: Sequence[np.ndarray] | None = None) -> list[int]:
        """As :meth:`Database.add_features`, dealt over the shards; returns global ids."""
        self._need_writable()
        if len(features) != len(paths) or (words is not None and len(words) != len(paths)):
            raise ParameterError("add_features: features, paths (and words) differ in length")
        hashes = sha256 or [""] * len(paths)
        out: dict[int, int] = {}
        with self._writers() as writers:
            sizes = [len(s) for s in self.shards]
            parts: dict[int, list[int]] = {}
            for k in range(len(paths)):
                s = self._free_shard(writers, sizes, self.wait)
                sizes[s] += 1
                parts.setdefault(s, []).append(k)
            for s, ks in sorted(parts.items()):
                ids = writers[s].add_features([features[k] for k in ks], [paths[k] for k in ks],
                                              [hashes[k] for k in ks],
                                              None if words is None else [words[k] for k in ks])
                out.update((k, self._gid(s, i)) for k, i in zip(ks, ids, strict=True))
        return [out[k] for k in range(len(paths))]

    def remove(self, ids: Iterable[int]) -> None:
        """Remove images by global id."""
        self._need_writable()
        ids = sorted({int(i) for i in ids})
        missing = [i for i in ids if i < 0]
        for s, local in split_ids((i for i in ids if i >= 0), self.n_shards).items():
            have = self.shards[s].paths(local)
            missing += [self._gid(s, i) for i in local if i not in have]
        if missing:
            raise NotFound(f"{self.root}: no image with id {', '.join(map(str, sorted(missing)))}")
        with self._writers() as writers:
            for s, local in split_ids(ids, self.n_shards).items():
                self._writer(writers, s, self.wait).remove(local)

    # ------------------------------------------------------------------ reading

    def hashes(self) -> dict[str, int]:
        """sha256 -> global id of every image."""
        return {h: self._gid(s, i) for s, shard in enumerate(self.shards) for h, i in shard.hashes().items()}

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]:
        shard, local = self._shard_of(image_id)
        return shard.keypoints(local)

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        return [self.keypoints(int(i))["words"] for i in ids]

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        out: dict[int, Signatures] = {}
        for s, local in split_ids(ids, self.n_shards).items():
            out.update(zip((self._gid(s, i) for i in local), self.shards[s].signatures(local), strict=True))
        return [out[int(i)] for i in ids]

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        """By the shard that holds each image (every shard scores with the global idf)."""
        out: dict[int, float] = {}
        for s, local in split_ids(ids, self.n_shards).items():
            out.update((self._gid(s, i), v) for i, v in self.shards[s].embedding_scores(query, local).items())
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
        for s, shard in enumerate(self.shards):
            for p, ids in shard.ids_of(paths).items():
                out[p] += [self._gid(s, i) for i in ids]
        return {p: sorted(v) for p, v in out.items()}

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        out: dict[int, str] = {}
        for s, local in split_ids((i for i in ids if int(i) >= 0), self.n_shards).items():
            out.update((self._gid(s, i), p) for i, p in self.shards[s].paths(local).items())
        return out

    def list(self, offset: int = 0, limit: int | None = None) -> list[dict]:
        """Catalogue rows of every shard, by global id."""
        rows = [{**r, "id": self._gid(s, r["id"])}
                for s, shard in enumerate(self.shards) for r in shard.list()]
        rows.sort(key=lambda r: r["id"])
        return rows[offset: None if limit is None else offset + limit]

    def idf(self) -> np.ndarray:
        """The idf of every index term over all shards (what every shard scores with)."""
        return self._idf.copy()

    def info(self) -> dict:
        """Counts, sizes and parameters, JSON-ready (and each shard's)."""
        per = [s.info() for s in self.shards]
        first = per[0]
        return {
            "path": str(self.root), "format_version": first["format_version"], "shards": self.n_shards,
            "images": sum(p["images"] for p in per), "words": first["words"],
            "score_levels": first["score_levels"], "beam": first["beam"],
            "postings": sum(p["postings"] for p in per), "segments": sum(p["segments"] for p in per),
            "bytes_on_disk": disk_usage(self.root),
            "weighting": first["weighting"], "score": first["score"], "vocabulary": first["vocabulary"],
            "per_shard": [{"name": shard_name(i), "images": p["images"], "postings": p["postings"],
                           "bytes_on_disk": p["bytes_on_disk"]} for i, p in enumerate(per)],
        }

    # ------------------------------------------------------------------ querying

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        """As :meth:`Database.scores`, indexed by global id."""
        parts = [s.scores(words, score=score, stop_words=stop_words, unmatched=unmatched,
                          max_id=local_max_id(max_id, k, self.n_shards)) for k, s in enumerate(self.shards)]
        out = np.full(max(len(p) for p in parts) * self.n_shards, -np.inf, np.float32)
        for k, p in enumerate(parts):
            out[np.arange(len(p)) * self.n_shards + k] = p
        return out

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None, **changes) -> list[Hit]:
        """Each shard's best ``top``, merged (score descending, then id)."""
        config = updated(config, QueryConfig, changes)
        hits = []
        for k, s in enumerate(self.shards):
            part = s.query_words(words, config, max_id=local_max_id(config.max_id, k, self.n_shards))
            hits += [Hit(self._gid(k, h.id), h.path, h.score) for h in part]
        hits.sort(key=lambda h: (-h.score, h.id))
        return hits[: config.top]

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        """Verification by the shard that holds each candidate's keypoints."""
        out: dict[int, Verification] = {}
        for s, local in split_ids(ids, self.n_shards).items():
            done = self.shards[s].verify(features, words, local, config)
            out.update((self._gid(s, i), v) for i, v in done.items())
        return {int(i): out[int(i)] for i in ids}
