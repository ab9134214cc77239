"""Shards held on a Dask cluster: each shard is opened once on a worker and kept there (a Dask
actor), and :class:`ActorShard` is the thin proxy that makes it a
:class:`~vocabtree.database.Shard`. A :class:`~vocabtree.sharding.ShardedDatabase` over these
proxies is the Dask layout: the query is extracted and quantised in the caller, its words go to
every shard at once, each answers its best (scored with the idf of all shards together), and the
lists are merged there; verification runs on the worker that holds the candidate's keypoints, and
writes on the worker that holds the shard (its directory must be visible to that worker).

When the worker holding a shard is lost, the proxy opens the shard again on a live worker (from
its files, which every worker sees), gives it the collection's idf again and retries the call in
flight once; a write in flight is not retried (it may have committed: the caller tries again,
and the image's content hash makes a second try add nothing twice). While no worker can take
the shard it is :class:`~vocabtree.errors.Unavailable`, and the next call after
:data:`~vocabtree.config.SHARD_REOPEN_EVERY` seconds tries again.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import IndexConfig
from ..database import Database
from ..errors import FormatError, Unavailable
from ..features.whole import WholeImage
from ..sharding import ShardedDatabase
from ..sharding.files import open_all
from ..storage.manifest import read_manifest
from ..storage.store import kind_of, not_a
from ..vocab import Vocabulary
from .replicas import Replicas, lost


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


def forwarded(method: str, *listed: int) -> Callable[..., Any]:
    """A proxy method that runs ``method`` on the shard's actor, the positional arguments at
    ``listed`` sent as lists (a range, an array or a generator pickles as the list it holds)."""
    def call(self: ActorShard, *args: Any, **kwargs: Any) -> Any:
        sent = tuple(list(a) if k in listed and a is not None else a for k, a in enumerate(args))
        return self._call(method, *sent, **kwargs)

    call.__name__ = call.__qualname__ = method
    return call


class ActorShard:
    """A :class:`~vocabtree.database.Shard` whose calls run on the :class:`ShardActor` replicas
    of :class:`Replicas` (reads in turn; a writer's on one actor)."""

    def __init__(self, replicas: Replicas, writer: bool = False) -> None:
        self._replicas, self._is_writer = replicas, writer
        self.path = replicas.path
        self._describe()

    @classmethod
    def start(cls, client: Any, path: str | os.PathLike, replicas: int = 1) -> ActorShard:
        """Open the shard at ``path`` on ``replicas`` workers of ``client`` (distinct ones while
        there are enough)."""
        return cls(Replicas(client, str(path), replicas))

    def _describe(self) -> None:
        self.vocabulary, self.config, self._digest = self._run(lambda a: a.described().result())

    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        return self._run(lambda a: a.call(self._is_writer, method, *args, **kwargs).result())

    def _run(self, fn: Callable[[Any], Any]) -> Any:
        """``fn(replica)``; when the replica's worker is lost, ``fn`` retried once on another (the
        shard opened again when it was the last), and :class:`Unavailable` when that one is lost
        too. A writer's call is not retried: it may have committed."""
        actor = self._replicas.pick()
        for retried in (False, True):
            try:
                return fn(actor)
            except Exception as e:
                if not lost(actor, e):
                    raise
                if self._is_writer:
                    raise Unavailable(f"{self.path}: the worker writing to this shard was lost; the "
                                      "write may not have committed (try again)") from None
            self._replicas.failed(actor)  # (raises Unavailable itself when no worker takes the shard)
            if not retried:
                actor = self._replicas.pick()
        raise Unavailable(f"{self.path}: shard unavailable (its workers were lost twice in one call)")

    def __len__(self) -> int:
        return int(self._call("__len__"))

    @property
    def vocabulary_digest(self) -> str:
        return self._digest

    def refresh(self) -> bool:
        """Every replica follows the shard's commits (and a missing replica is made again)."""
        if self._is_writer:
            changed = bool(self._call("refresh"))
        else:
            self._replicas.top_up()
            changed = any(self._replicas.every(lambda a: a.call(False, "refresh")))
        if changed and self._run(lambda a: a.digest().result()) != self._digest:
            self._describe()  # another process updated the vocabulary
        # a replica opened since may be at a newer generation: the collection's idf is made again
        return changed or self._replicas.reopened()

    def set_idf(self, idf: np.ndarray | None) -> None:
        self._replicas.idf = None if idf is None else np.asarray(idf, np.float32)
        self._replicas.every(lambda a: a.call(self._is_writer, "set_idf", self._replicas.idf))

    def close(self) -> None:
        for actor in list(self._replicas.actors):
            try:
                (actor.close_writer() if self._is_writer else actor.close()).result()
            except Exception as e:
                if not lost(actor, e):  # a lost worker closed everything it held
                    raise

    def writer(self, wait: float | None = None) -> ActorShard:
        """A writer on one replica's worker; the other replicas follow its commits on refresh."""
        def opened(actor: Any) -> Any:
            actor.open_writer(wait).result()
            return actor

        actor = self._run(opened)  # a lost replica's worker: opened on another
        return ActorShard(Replicas(self._replicas.client, self.path, actors=[actor]), writer=True)

    @property
    def whole(self) -> WholeImage | None:
        return self.vocabulary.whole if self.config.whole else None

    # every other call of the Shard roles, forwarded as it is (test_architecture checks that none
    # is missing): the sequences among their arguments sent as lists
    frequencies = forwarded("frequencies")
    scores = forwarded("scores")
    query_words = forwarded("query_words")
    verify = forwarded("verify", 2)
    words = forwarded("words", 0)
    signatures = forwarded("signatures", 0)
    embedding_scores = forwarded("embedding_scores", 1)
    keypoints = forwarded("keypoints")
    whole_cosines = forwarded("whole_cosines")
    paths = forwarded("paths", 0)
    hashes = forwarded("hashes")
    ids_of = forwarded("ids_of", 0)
    entry = forwarded("entry")
    locate = forwarded("locate")
    rows_from = forwarded("rows_from")
    count_below = forwarded("count_below")
    info = forwarded("info")
    index_batch = forwarded("index_batch")
    add_features = forwarded("add_features", 0, 1, 2, 3)
    remove = forwarded("remove", 0)

    def add_whole(self, *, image_root: str | os.PathLike | None = None,
                  show_progress: bool | None = None) -> int:
        done = int(self._call("add_whole", image_root=image_root, show_progress=False))
        self._describe()
        return done


def dask_database(path: str | os.PathLike, client: Any, writable: bool = False,
                  wait: float | None = None, replicas: int = 1) -> ShardedDatabase:
    """The database at ``path`` (plain: one shard, its own ids; or sharded) with its shards held
    by actors on ``client``'s workers, ``replicas`` of each on distinct workers while there are
    enough."""
    root = Path(path)
    kind = kind_of(root)
    if kind not in ("sharded", "database"):
        raise FormatError(not_a(root, "database"))

    def opener(p: Path) -> ActorShard:
        return ActorShard.start(client, p, replicas)

    names = read_manifest(root)["shards"] if kind == "sharded" else []
    shards = open_all([root / n for n in names] if names else [root], opener, ActorShard.close)
    try:
        return ShardedDatabase(shards, root, names=names, opener=opener, writable=writable, wait=wait)
    except BaseException:
        for s in shards:
            s.close()
        raise
