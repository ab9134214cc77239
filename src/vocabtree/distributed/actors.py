"""Shards held on a Dask cluster: each shard is opened once on a worker and kept there (a Dask
actor), and :class:`ActorShard` is the thin proxy that makes it a
:class:`~vocabtree.database.Shard`. A :class:`~vocabtree.sharding.ShardedDatabase` over these
proxies is the Dask layout: the query is extracted and quantised in the caller, its words go to
every shard at once, each answers its best (scored with the idf of all shards together), and the
lists are merged there; verification runs on the worker that holds the candidate's keypoints, and
writes on the worker that holds the shard (its directory must be visible to that worker).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import IndexConfig, QueryConfig, VerifyConfig
from ..database import BatchItem, Database, Hit
from ..errors import FormatError
from ..features import Features
from ..features.whole import WholeImage
from ..sharding import ShardedDatabase
from ..sharding.files import open_all
from ..storage.manifest import read_manifest
from ..storage.store import kind_of, not_a
from ..verify import Verification
from ..vocab import Vocabulary
from ..vocab.embedding import Signatures


class ShardActor:
    """One shard on the worker that hosts the actor: a reader kept open, and a writer while a
    write holds the shard's lock."""

    def __init__(self, path: str) -> None:
        self.reader = Database.open(path)
        self.writer: Database | None = None

    def call(self, writer: bool, method: str, *args: Any, **kwargs: Any) -> Any:
        """``method(*args, **kwargs)`` of the reader (or of the open writer)."""
        target = self.writer if writer else self.reader
        if target is None:
            raise FormatError(f"{self.reader.path}: no writer is open on this shard")
        return getattr(target, method)(*args, **kwargs)

    def described(self) -> tuple[Vocabulary, IndexConfig, str]:
        """The shard's vocabulary (sent once), settings and vocabulary digest."""
        return self.reader.vocabulary, self.reader.config, self.reader.vocabulary_digest

    def digest(self) -> str:
        return self.reader.vocabulary_digest

    def open_writer(self, wait: float | None) -> None:
        self.close_writer()
        self.writer = self.reader.writer(wait)

    def close_writer(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def close(self) -> None:
        self.close_writer()
        self.reader.close()


class ActorShard:
    """A :class:`~vocabtree.database.Shard` whose calls run on a :class:`ShardActor`."""

    def __init__(self, actor: Any, writer: bool = False) -> None:
        self._actor, self._is_writer = actor, writer
        self._describe()

    @classmethod
    def start(cls, client: Any, path: str | os.PathLike) -> ActorShard:
        """Open the shard at ``path`` on a worker of ``client``."""
        return cls(client.submit(ShardActor, str(path), actor=True, pure=False).result())

    def _describe(self) -> None:
        self.vocabulary, self.config, self._digest = self._actor.described().result()

    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        return self._actor.call(self._is_writer, method, *args, **kwargs).result()

    def __len__(self) -> int:
        return int(self._call("__len__"))

    @property
    def vocabulary_digest(self) -> str:
        return self._digest

    def refresh(self) -> bool:
        changed = bool(self._call("refresh"))
        if changed and self._actor.digest().result() != self._digest:
            self._describe()  # another process updated the vocabulary
        return changed

    def close(self) -> None:
        (self._actor.close_writer() if self._is_writer else self._actor.close()).result()

    def writer(self, wait: float | None = None) -> ActorShard:
        self._actor.open_writer(wait).result()
        return ActorShard(self._actor, writer=True)

    def frequencies(self) -> tuple[int, np.ndarray]:
        return self._call("frequencies")

    def set_idf(self, idf: np.ndarray | None) -> None:
        self._call("set_idf", idf)

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray:
        return self._call("scores", words, score=score, stop_words=stop_words, max_id=max_id,
                          unmatched=unmatched)

    def query_words(self, words: np.ndarray, config: QueryConfig | None = None,
                    **changes: Any) -> list[Hit]:
        return self._call("query_words", words, config, **changes)

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        return self._call("verify", features, words, list(ids), config)

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        return self._call("words", list(ids))

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        return self._call("signatures", list(ids))

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        return self._call("embedding_scores", query, list(ids))

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]:
        return self._call("keypoints", image_id)

    def whole_cosines(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._call("whole_cosines", query)

    @property
    def whole(self) -> WholeImage | None:
        return self.vocabulary.whole if self.config.whole else None

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        return self._call("paths", list(ids))

    def hashes(self) -> dict[str, int]:
        return self._call("hashes")

    def ids_of(self, paths: Iterable[str]) -> dict[str, list[int]]:
        return self._call("ids_of", list(paths))

    def entry(self, image_id: int) -> dict:
        return self._call("entry", image_id)

    def locate(self, image_id: int, image_root: str | os.PathLike | None = None) -> Path:
        return self._call("locate", image_id, image_root)

    def rows_from(self, start: int, limit: int) -> list[dict]:
        return self._call("rows_from", start, limit)

    def count_below(self, image_id: int) -> int:
        return self._call("count_below", image_id)

    def info(self) -> dict:
        return self._call("info")

    def index_batch(self, batch: list[BatchItem]
                    ) -> tuple[list[int], list[tuple[str, int, int]]]:
        return self._call("index_batch", batch)

    def add_features(self, features: Sequence[Features], paths: Sequence[str],
                     sha256: Sequence[str] | None = None,
                     words: Sequence[np.ndarray] | None = None) -> list[int]:
        return self._call("add_features", list(features), list(paths),
                          None if sha256 is None else list(sha256),
                          None if words is None else list(words))

    def remove(self, ids: Iterable[int]) -> None:
        self._call("remove", list(ids))

    def add_whole(self, *, image_root: str | os.PathLike | None = None,
                  show_progress: bool | None = None) -> int:
        done = int(self._call("add_whole", image_root=image_root, show_progress=False))
        self.vocabulary, self.config, self._digest = self._actor.described().result()
        return done


def dask_database(path: str | os.PathLike, client: Any, writable: bool = False,
                  wait: float | None = None) -> ShardedDatabase:
    """The database at ``path`` (plain: one shard, its own ids; or sharded) with its shards held
    by actors on ``client``'s workers."""
    root = Path(path)
    kind = kind_of(root)
    if kind not in ("sharded", "database"):
        raise FormatError(not_a(root, "database"))

    def opener(p: Path) -> ActorShard:
        return ActorShard.start(client, p)

    names = read_manifest(root)["shards"] if kind == "sharded" else []
    shards = open_all([root / n for n in names] if names else [root], opener, ActorShard.close)
    try:
        return ShardedDatabase(shards, root, names=names, opener=opener, writable=writable, wait=wait)
    except BaseException:
        for s in shards:
            s.close()
        raise
