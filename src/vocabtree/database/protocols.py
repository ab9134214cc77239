"""The interfaces of the house, in the shape of faiss's ``Index`` and ``IndexShards``:

- the roles, each a protocol a client can name: :class:`CatalogueReads`, :class:`Scoring`,
  :class:`FeatureReads` (with :class:`~vocabtree.search.Searchable`: what the search pipeline
  asks) and :class:`Writing`;
- :class:`Shard` — what one shard does, every role. :class:`~vocabtree.Database` implements it, and so does
  the proxy over a Dask actor (:class:`vocabtree.distributed.ActorShard`);
  :class:`~vocabtree.sharding.ShardedDatabase` holds shards and is the only place that maps their
  ids to global ones and merges their answers.
- :class:`Index` — what every layout answers (plain, sharded, shards on a cluster):
  :func:`vocabtree.open_database` returns it, and the commands and the service use nothing else.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from ..config import AddConfig, IndexConfig, QueryConfig, TreeConfig
from ..features import Features
from ..features.decode import ImageSources
from ..search import Hit, Query, Searchable, Trace
from ..vocab import Vocabulary
from .writes import AddReport, BatchItem


class CatalogueReads(Protocol):
    """The catalogue's role: rows, paths and hashes by id, where an image's file is."""

    def __len__(self) -> int: ...

    def paths(self, ids: Sequence[int]) -> dict[int, str]: ...

    def hashes(self) -> dict[str, int]: ...

    def ids_of(self, paths: Iterable[str]) -> dict[str, list[int]]: ...

    def entry(self, image_id: int) -> dict: ...

    def locate(self, image_id: int, image_root: str | os.PathLike | None = None) -> Path: ...

    def rows_from(self, start: int, limit: int) -> list[dict]: ...

    def count_below(self, image_id: int) -> int: ...


class Scoring(Protocol):
    """The inverted file's role: document frequencies, the idf scored with, every image's score."""

    @property
    def vocabulary(self) -> Vocabulary: ...

    @property
    def config(self) -> IndexConfig: ...

    @property
    def vocabulary_digest(self) -> str: ...

    def frequencies(self) -> tuple[int, np.ndarray]:
        """Images indexed, and the document frequency of every index term."""
        ...

    def set_idf(self, idf: np.ndarray | None) -> None:
        """Score with this idf (the collection's) from now on."""
        ...

    def scores(self, words: np.ndarray, *, score: str | None = None, stop_words: int = 0,
               max_id: int | None = None, unmatched: float | None = None) -> np.ndarray: ...


class FeatureReads(Protocol):
    """The stored features' role (beside :class:`Searchable`'s words, signatures and
    verification): an image's keypoints and what was stored with them."""

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]: ...


class Writing(Protocol):
    """The writer's role: a writable twin, batches committed, images removed."""

    def writer(self, wait: float | None = None) -> Writing:
        """A writable twin holding the writer lock until closed."""
        ...

    def index_batch(self, batch: list[BatchItem]
                    ) -> tuple[list[int], list[tuple[str, int, int]]]: ...

    def add_features(self, features: Sequence[Features], paths: Sequence[str],
                     sha256: Sequence[str] | None = None,
                     words: Sequence[np.ndarray] | None = None) -> list[int]: ...

    def remove(self, ids: Iterable[int]) -> None: ...

    def add_whole(self, *, image_root: str | os.PathLike | None = None,
                  show_progress: bool | None = None) -> int:
        """Give every image its whole-image descriptor (a database made without them)."""
        ...


class Shard(Searchable, CatalogueReads, Scoring, FeatureReads, Writing, Protocol):
    """One shard, every role: its own ids, counts and document frequencies, scoring with an idf
    it is given, stored features and verification, catalogue rows, and writes through a writer.
    A client names the role it needs (the sequence matcher :class:`Searchable` and
    :class:`CatalogueReads`), a layout implements them all."""

    def info(self) -> dict: ...

    def writer(self, wait: float | None = None) -> Shard:
        """A writable twin holding the shard's writer lock until closed."""
        ...

    def refresh(self) -> bool: ...

    def close(self) -> None: ...


class Index(Shard, Protocol):
    """A database of any layout: a :class:`Shard`'s calls (ids global) and the whole façade."""

    @property
    def path(self) -> Path | str: ...

    @property
    def n_shards(self) -> int: ...

    def query(self, image: str | os.PathLike | bytes | Features | Query, config: QueryConfig | None = None,
              timings: dict[str, float] | None = None, trace: Trace | None = None,
              **changes) -> list[Hit]: ...

    def add(self, images: ImageSources, config: AddConfig | None = None, *,
            show_progress: bool | None = None, extract: Callable | None = None, **changes) -> AddReport: ...

    def rows(self, offset: int = 0, limit: int | None = None) -> list[dict]: ...

    def idf(self) -> np.ndarray: ...

    def update_vocabulary(self, config: TreeConfig | None = None, *, show_progress: bool | None = None,
                          quantize: Callable | None = None, **changes) -> dict: ...

    def differences(self, vocabulary: Vocabulary | str | os.PathLike | None = None,
                    **settings) -> list[tuple[str, object, object]]: ...

    def writer(self, wait: float | None = None) -> Index: ...

    def unavailable(self) -> list[str]:
        """One line for each shard that cannot answer now (the service's health route)."""
        ...

    def destroy(self) -> None: ...

    def __enter__(self) -> Index: ...

    def __exit__(self, *exc: object) -> None: ...
