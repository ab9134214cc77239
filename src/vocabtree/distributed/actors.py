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

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import SHARD_REOPEN_EVERY, SHARD_REOPEN_WAIT, IndexConfig
from ..database import Database
from ..errors import FormatError, Unavailable
from ..features.whole import WholeImage
from ..sharding import ShardedDatabase
from ..sharding.files import open_all
from ..storage.manifest import read_manifest
from ..storage.store import kind_of, not_a
from ..vocab import Vocabulary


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


log = logging.getLogger("vocabtree.distributed")


def spawned(client: Any, path: str, wait: float | None) -> Any:
    """A :class:`ShardActor` of the shard at ``path`` on a worker of ``client``; raises
    :class:`Unavailable` when no worker takes it within ``wait`` seconds (None: no limit)."""
    future = client.submit(ShardActor, path, actor=True, pure=False)
    try:
        return future.result(timeout=wait)
    except TimeoutError:
        future.cancel()
        raise Unavailable(f"{path}: shard unavailable (its worker was lost and no worker took it "
                          f"within {wait:g} s)") from None


def lost(actor: Any, e: BaseException) -> bool:
    """Whether ``e``, raised by a call of ``actor``, means that its worker is gone (and not that
    the shard itself failed)."""
    if not isinstance(e, OSError | RuntimeError) or isinstance(e, FileNotFoundError | PermissionError):
        return False
    future = getattr(actor, "_future", None)
    return (future is not None and future.status != "finished") or "Actor was lost" in str(e) \
        or "Unable to contact" in str(e) or type(e).__name__ == "CommClosedError"


class ActorShard:
    """A :class:`~vocabtree.database.Shard` whose calls run on a :class:`ShardActor`, opened
    again on another worker when its own is lost."""

    def __init__(self, client: Any, path: str | os.PathLike, actor: Any, writer: bool = False) -> None:
        self._client, self.path, self._actor, self._is_writer = client, str(path), actor, writer
        self._lock = threading.Lock()
        self._idf: np.ndarray | None = None  # the collection's, given again to a reopened actor
        self._down_since: float | None = None
        self._tried = 0.0
        self._reopened = False
        self._describe()

    @classmethod
    def start(cls, client: Any, path: str | os.PathLike) -> ActorShard:
        """Open the shard at ``path`` on a worker of ``client``."""
        return cls(client, path, spawned(client, str(path), None))

    def _describe(self) -> None:
        self.vocabulary, self.config, self._digest = self._run(lambda a: a.described().result())

    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        return self._run(lambda a: a.call(self._is_writer, method, *args, **kwargs).result())

    def _run(self, fn: Callable[[Any], Any]) -> Any:
        """``fn(actor)``; when the actor's worker is lost, the shard opened again on a live
        worker and ``fn`` retried once (a writer's call is not: it may have committed)."""
        actor = self._actor
        try:
            return fn(actor)
        except Exception as e:
            if not lost(actor, e):
                raise
            if self._is_writer:
                raise Unavailable(f"{self.path}: the worker writing to this shard was lost; the write "
                                  "may not have committed (try again)") from None
        self._recover(actor)
        return fn(self._actor)

    def _recover(self, seen: Any) -> None:
        """Open the shard on a live worker in place of the lost actor ``seen`` (unless another
        thread did), with the collection's idf; raise :class:`Unavailable` when none takes it."""
        with self._lock:
            if self._actor is not seen:
                return
            now = time.monotonic()
            if self._down_since is not None and now - self._tried < SHARD_REOPEN_EVERY:
                raise Unavailable(f"{self.path}: shard unavailable (its worker was lost "
                                  f"{now - self._down_since:.0f} s ago; no worker has taken it yet)")
            self._tried = now
            try:
                actor = spawned(self._client, self.path, SHARD_REOPEN_WAIT)
                if self._idf is not None:
                    actor.call(False, "set_idf", self._idf).result()
            except Unavailable:
                self._down_since = self._down_since or now
                raise
            log.warning("%s: its worker was lost; opened again on another worker", self.path)
            self._actor, self._down_since, self._reopened = actor, None, True

    @property
    def available(self) -> bool:
        """False while the shard's worker is lost and no other has taken it."""
        return self._down_since is None

    def __len__(self) -> int:
        return int(self._call("__len__"))

    @property
    def vocabulary_digest(self) -> str:
        return self._digest

    def refresh(self) -> bool:
        changed = bool(self._call("refresh"))
        if changed and self._run(lambda a: a.digest().result()) != self._digest:
            self._describe()  # another process updated the vocabulary
        # a shard opened again may be at a newer generation: the collection's idf is made again
        changed, self._reopened = changed or self._reopened, False
        return changed

    def set_idf(self, idf: np.ndarray | None) -> None:
        self._idf = None if idf is None else np.asarray(idf, np.float32)
        self._call("set_idf", self._idf)

    def close(self) -> None:
        actor = self._actor
        try:
            (actor.close_writer() if self._is_writer else actor.close()).result()
        except Exception as e:
            if not lost(actor, e):  # a lost worker closed everything it held
                raise

    def writer(self, wait: float | None = None) -> ActorShard:
        self._run(lambda a: a.open_writer(wait).result())
        return ActorShard(self._client, self.path, self._actor, writer=True)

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
