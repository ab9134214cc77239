"""Sharded databases: K ordinary databases behind the :class:`~vocabtree.Database` interface,
and the one way every command opens either kind."""

from __future__ import annotations

import os

from ..config import IndexConfig
from ..database import Database
from ..errors import ParameterError
from ..storage.store import Exists, kind_of
from ..vocab import Vocabulary
from .database import ShardedDatabase

__all__ = ["ShardedDatabase", "open_database", "open_or_create"]


def open_database(path: str | os.PathLike, writable: bool = False,
                  wait: float | None = None) -> Database | ShardedDatabase:
    """Open a database of either kind (sharded when ``path`` holds a shard manifest)."""
    cls = ShardedDatabase if kind_of(path) == "sharded" else Database
    return cls.open(path, writable=writable, wait=wait)


def open_or_create(path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike | None,
                   config: IndexConfig | None = None, shards: int | None = None,
                   wait: float | None = None) -> Database | ShardedDatabase:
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
    have = db.n_shards if isinstance(db, ShardedDatabase) else None
    if have != shards:
        db.close()
        what = f"{have} shards" if have else "not sharded"
        raise ParameterError(f"{path}: --shards {shards} differs from the database's ({what}), which is "
                             "fixed at creation")
    return db
