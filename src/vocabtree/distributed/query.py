"""Queries through Dask: each shard is opened once on a worker and kept there (a Dask actor).

The query is extracted and quantised here; its words go to every shard, each returns its best
``top`` (scored with the idf of all shards together, as :class:`ShardedDatabase` scores), and the
lists are merged here. Verification runs on the worker that holds the candidate's keypoints.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..config import QueryConfig, VerifyConfig, updated
from ..database import Database, Hit, ImageIndex
from ..errors import FormatError
from ..features import Features
from ..index import weights
from ..sharding.database import local_max_id, split_ids
from ..storage.manifest import read_manifest
from ..storage.store import kind_of, not_a
from ..verify import Verification
from ..vocab.embedding import Signatures


class ShardActor:
    """One shard, opened read-only on the worker that hosts the actor."""

    def __init__(self, path: str) -> None:
        self.db = Database.open(path)

    def frequencies(self) -> tuple[int, np.ndarray]:
        """Images and document frequency of every term (for the global idf)."""
        self.db.refresh()
        return len(self.db), self.db.index.df.astype(np.int64)

    def set_idf(self, idf: np.ndarray) -> None:
        self.db.set_idf(idf)

    def top(self, words: np.ndarray, config: QueryConfig) -> list[tuple[int, str, float]]:
        return [(h.id, h.path, h.score) for h in self.db.query_words(words, config)]

    def verify(self, features: Features, words: np.ndarray, ids: list[int],
               config: VerifyConfig | None) -> dict[int, Verification]:
        return self.db.verify(features, words, ids, config)

    def words(self, ids: list[int]) -> list[np.ndarray]:
        return self.db.words(ids)

    def signatures(self, ids: list[int]) -> list[Signatures]:
        return self.db.signatures(ids)

    def embedding_scores(self, query: Signatures, ids: list[int]) -> dict[int, float]:
        return self.db.embedding_scores(query, ids)

    def close(self) -> None:
        self.db.close()


class DaskDatabase(ImageIndex):
    """A database (plain or sharded) queried through actors on a Dask cluster; ids as
    :class:`ShardedDatabase` gives them (a plain database is one shard: its own ids)."""

    def __init__(self, path: str | os.PathLike, client) -> None:
        root = Path(path)
        kind = kind_of(root)
        if kind == "sharded":
            shard_paths = [root / n for n in read_manifest(root)["shards"]]
        elif kind == "database":
            shard_paths = [root]
        else:
            raise FormatError(not_a(root, "database"))
        self.root, self.client = root, client
        with Database.open(shard_paths[0]) as first:  # the vocabulary stays mapped after close
            self.config, self.vocabulary = first.config, first.vocabulary
        futures = [client.submit(ShardActor, str(p), actor=True, pure=False) for p in shard_paths]
        self.actors = [f.result() for f in futures]
        self._globalise()

    @property
    def n_shards(self) -> int:
        return len(self.actors)

    def _globalise(self) -> None:
        counts = [f.result() for f in [a.frequencies() for a in self.actors]]
        idf = weights.idf(np.sum([df for _, df in counts], axis=0), sum(n for n, _ in counts))
        for f in [a.set_idf(idf) for a in self.actors]:
            f.result()
        self._images = sum(n for n, _ in counts)

    def __len__(self) -> int:
        return self._images

    def refresh(self) -> None:
        """Pick up commits made since (every shard's, and the global idf)."""
        self._globalise()

    def close(self) -> None:
        for f in [a.close() for a in self.actors]:
            f.result()
        self.actors = []

    def __enter__(self) -> DaskDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None, **changes) -> list[Hit]:
        config = updated(config, QueryConfig, changes)
        futures = [a.top(words, updated(config, QueryConfig,
                                        {"max_id": local_max_id(config.max_id, k, self.n_shards)}))
                   for k, a in enumerate(self.actors)]
        hits = [Hit(i * self.n_shards + k, p, s) for k, f in enumerate(futures) for i, p, s in f.result()]
        hits.sort(key=lambda h: (-h.score, h.id))
        return hits[: config.top]

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        futures = {k: self.actors[k].verify(features, words, local, config)
                   for k, local in split_ids(ids, self.n_shards).items()}
        out = {i * self.n_shards + k: v for k, f in futures.items() for i, v in f.result().items()}
        return {int(i): out[int(i)] for i in ids}

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        return self._per_image(ids, "words")

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        return self._per_image(ids, "signatures")

    def _per_image(self, ids: Sequence[int], method: str) -> list:
        """``method`` of the actors holding ``ids`` (a list in their order), in ``ids`` order."""
        local = split_ids(ids, self.n_shards)
        futures = {k: getattr(self.actors[k], method)(ls) for k, ls in local.items()}
        out = {i * self.n_shards + k: w for k, f in futures.items()
               for i, w in zip(local[k], f.result(), strict=True)}
        return [out[int(i)] for i in ids]

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        futures = {k: self.actors[k].embedding_scores(query, local)
                   for k, local in split_ids(ids, self.n_shards).items()}
        out = {i * self.n_shards + k: v for k, f in futures.items() for i, v in f.result().items()}
        return {int(i): out[int(i)] for i in ids}

