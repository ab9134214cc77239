"""Sharded databases: K shards behind the one :class:`~vocabtree.database.Index` interface
(:class:`ShardedDatabase`), on disk here or held by Dask actors."""

from __future__ import annotations

from .database import ShardedDatabase

__all__ = ["ShardedDatabase"]
