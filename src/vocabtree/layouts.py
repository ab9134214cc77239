"""The one way every command, the service and the Python API open a database, whatever its layout:
a plain directory, a sharded one, or either with its shards held by actors on a Dask cluster.
Every layout answers the same :class:`~vocabtree.database.Index` interface."""

from __future__ import annotations

import os
from contextlib import ExitStack
from typing import Any

from .config import IndexConfig
from .database import Database, Index
from .distributed import connect, dask_database
from .errors import ParameterError
from .sharding import ShardedDatabase
from .storage.store import Exists, kind_of
from .vocab import Vocabulary


def open_database(path: str | os.PathLike, writable: bool = False, wait: float | None = None,
                  dask: Any = None, replicas: int = 1) -> Index:
    """Open a database of any layout (sharded when ``path`` holds a shard manifest). With
    ``dask`` — a ``dask.distributed.Client``, or an address for :func:`vocabtree.distributed.connect`
    (``local``, ``local:N``, ``tcp://host:port``: connected here, and closed with the database) —
    its shards are held by actors on the cluster's workers, ``replicas`` of each on distinct
    workers while there are enough (a shard whose worker is lost opens again on another)."""
    if replicas != 1 and dask is None:
        raise ParameterError(f"replicas {replicas}: replicas are actors on a Dask cluster; give dask too")
    if dask is None:
        if kind_of(path) == "sharded":
            return ShardedDatabase.open(path, writable=writable, wait=wait)
        return Database.open(path, writable=writable, wait=wait)
    if not isinstance(dask, str):
        return dask_database(path, dask, writable, wait, replicas)
    stack = ExitStack()
    try:
        db = dask_database(path, stack.enter_context(connect(dask)), writable, wait, replicas)
    except BaseException:
        stack.close()
        raise
    db.on_close(stack.close)
    return db


def open_or_create(path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike | None,
                   config: IndexConfig | None = None, shards: int | None = None,
                   wait: float | None = None) -> Index:
    """Open ``path`` for writing, or create it (``shards`` shards when given, else a plain
    database). A ``shards`` that differs from an existing database's is refused: it is fixed at
    creation."""
    if shards is None:
        if kind_of(path) != "sharded":
            return Database.open_or_create(path, vocabulary, config, wait)
        return ShardedDatabase.open(path, writable=True, wait=wait)
    if kind_of(path) == "missing":
        if vocabulary is None:
            raise ParameterError(f"{path}: no such database; give a vocabulary to create it")
        try:
            return ShardedDatabase.create(path, vocabulary, shards, config)
        except Exists:
            pass  # another process created it first
    db = open_database(path, writable=True, wait=wait)
    have = db.n_shards if kind_of(path) == "sharded" else None
    if have != shards:
        db.close()
        what = f"{have} shards" if have else "not sharded"
        raise ParameterError(f"{path}: --shards {shards} differs from the database's ({what}), which is "
                             "fixed at creation")
    return db
