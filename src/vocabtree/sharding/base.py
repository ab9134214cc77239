"""The shards of a sharded database held together: life cycle, following commits and layout
changes, one global idf, and the one mapping between global and local ids."""

from __future__ import annotations

import os
import typing
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Self, TypeVar

import numpy as np

from ..config import AddConfig, IndexConfig, default
from ..database import Shard
from ..database.core import differences, vocabulary_idf
from ..errors import FormatError, NotFound, describe
from ..features.whole import WholeImage
from ..index import weights
from ..storage.manifest import read_manifest
from ..vocab import Vocabulary
from .files import open_all

T = TypeVar("T")


class ShardsBase:
    """K shards in id order (see :mod:`vocabtree.sharding.database`)."""

    def __init__(self, shards: Sequence[Shard], root: Path | None = None, *,
                 names: Sequence[str] | None = None, opener: Callable[[Path], Shard] | None = None,
                 writable: bool = False, wait: float | None = None, owner: bool = True,
                 on_close: Sequence[Callable[[], None]] = ()) -> None:
        """``shards`` in id order; ``root``, ``names`` and ``opener``: the directory and manifest
        names they were opened from and how to open a shard again (to follow a layout change);
        ``owner``: whether closing this closes the shards (a :meth:`writer` shares them)."""
        self.root, self.shards = root, list(shards)
        self._names = list(names or [])
        self._opener = opener
        self.writable = writable
        self.wait = default(AddConfig, "wait") if wait is None else wait
        self._owner = owner
        self._on_close = list(on_close)
        self._pool: ThreadPoolExecutor | None = None
        self._adopt()

    def _adopt(self) -> None:
        """Take the shards' vocabulary and settings (all alike), their id mapping, and score with
        their one idf."""
        self.vocabulary = self.shards[0].vocabulary
        #: how global ids map to the shards' local ids (:class:`IdMap`): made once a set of shards
        self.ids = IdMap(self.n_shards)
        self._settings()
        if len({s.vocabulary_digest for s in self.shards}) != 1:
            raise FormatError(describe(self.path, "its shards have different vocabularies"))
        self._globalise()


    # ------------------------------------------------------------------ life cycle
    def close(self) -> None:
        """Close every shard (an owner's); any later call raises :class:`vocabtree.Error`."""
        if self._owner:
            for s in self.shards:
                s.close()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        for fn in self._on_close:
            fn()
        self._on_close = []

    def on_close(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` when this database is closed (after its shards)."""
        self._on_close.append(fn)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def path(self) -> Path | str:
        return self.root if self.root is not None else "<shards>"

    @property
    def n_shards(self) -> int:
        return len(self.shards)

    def __len__(self) -> int:
        return sum(self._sizes())

    def __repr__(self) -> str:
        return (f"ShardedDatabase({str(self.path)!r}, shards={self.n_shards}, images={len(self)}, "
                f"words={self.vocabulary.n_words}, feature={self.vocabulary.feature.kind!r})")

    def _each(self, fn: Callable[[int, Shard], T], shards: Sequence[int] | None = None) -> list[T]:
        """``fn(k, shard k)`` for each shard (of ``shards``), in order; on threads when there are
        several, so that shards on other machines answer at once."""
        picked = list(range(self.n_shards) if shards is None else shards)
        if len(picked) == 1:
            return [fn(picked[0], self.shards[picked[0]])]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.n_shards, thread_name_prefix="vocabtree-shard")
        return list(self._pool.map(lambda k: fn(k, self.shards[k]), picked))

    @property
    def whole(self) -> WholeImage | None:
        """How the shards describe whole images (None: they do not)."""
        return self.vocabulary.whole if self.config.whole else None

    def whole_cosines(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`Database.whole_cosines`, over every shard (ids global, ascending)."""
        parts = self._each(lambda k, s: (k, *s.whole_cosines(query)))
        ids = np.concatenate([self.ids.gid(k, local) for k, local, _ in parts])
        order = np.argsort(ids, kind="stable")
        return ids[order], np.concatenate([c for _, _, c in parts], axis=1)[:, order]

    def _sizes(self) -> list[int]:
        return self._each(lambda _, s: len(s))

    def _settings(self) -> None:
        """The shards' settings (all alike; whole-image descriptors once every shard has them)."""
        whole = all(s.config.whole for s in self.shards)
        self.config: IndexConfig = replace(self.shards[0].config, whole=whole)

    def _globalise(self) -> None:
        """One idf from all shards' document frequencies; every shard scores with it (shards
        weighed by their vocabulary score with its weights already: nothing to gather)."""
        if self.config.idf == "vocabulary":
            self._idf = vocabulary_idf(self.vocabulary, self.path)
            return
        counts = self._each(lambda _, s: s.frequencies())
        self._idf = weights.idf(np.sum([df for _, df in counts], axis=0), sum(n for n, _ in counts))
        self._each(lambda _, s: s.set_idf(self._idf))

    def refresh(self) -> bool:
        """Pick up what other processes committed to any shard, and a new layout (the shards a
        vocabulary update switched to); returns whether anything changed."""
        if self._layout_changed():
            self._reopen()
            return True
        changed = any(self._each(lambda _, s: s.refresh()))
        if changed:
            self._adopt()
        return changed

    def _layout_changed(self) -> bool:
        return bool(self._names) and self.root is not None and self._opener is not None and \
            read_manifest(self.root)["shards"] != self._names

    def _reopen(self) -> None:
        """Open the shards the manifest names now, then close the old ones."""
        if self.root is None or self._opener is None:
            return
        names = read_manifest(self.root)["shards"]
        fresh: list[Shard] = open_all([self.root / n for n in names], self._opener,
                                               lambda s: s.close())
        old, self.shards, self._names = self.shards, fresh, names
        self._adopt()
        if self._owner:
            for s in old:
                s.close()

    def differences(self, vocabulary: Vocabulary | str | os.PathLike | None = None,
                    **settings) -> list[tuple[str, object, object]]:
        """As :meth:`Database.differences` (every shard was created alike)."""
        return differences(self.config, self.vocabulary_digest, vocabulary, settings)

    @property
    def vocabulary_digest(self) -> str:
        return self.shards[0].vocabulary_digest

    def _shard_of(self, image_id: int) -> tuple[Shard, int]:
        if int(image_id) < 0:
            raise NotFound(f"{self.path}: no image with id {image_id}")
        shard, local = self.ids.local(image_id)
        return self.shards[shard], local

    def _by_shard(self, ids: Sequence[int], fn: Callable[[Shard, list[int]], dict]) -> dict:
        """``fn(shard, local ids)`` (a dict by local id) for the shards holding ``ids``, keyed
        by global id."""
        parts = self.ids.split(ids)
        order = sorted(parts)
        done = self._each(lambda k, s: fn(s, parts[k]), order)
        return {self.ids.gid(k, i): v for k, d in zip(order, done, strict=True) for i, v in d.items()}

    def _per_image(self, ids: Sequence[int], fn: Callable[[Shard, list[int]], list]
                   ) -> list:
        """``fn(shard, local ids)`` (a list in their order) for the shards holding ``ids``, in
        ``ids`` order."""
        got = self._by_shard(ids, lambda s, local: dict(zip(local, fn(s, local), strict=True)))
        if len(got) < len(ids):
            missing = next(int(i) for i in ids if int(i) not in got)
            raise NotFound(f"{self.path}: no image with id {missing}")
        return [got[int(i)] for i in ids]

    def hashes(self) -> dict[str, int]:
        """sha256 -> global id of every image."""
        return {h: self.ids.gid(s, i) for s, d in enumerate(self._each(lambda _, sh: sh.hashes()))
                for h, i in d.items()}

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        return self._by_shard(ids, lambda s, local: s.paths(local))


@dataclass(frozen=True)
class IdMap:
    """The one mapping of global image ids to shards: id ``i * K + s`` is local id ``i`` of
    shard ``s`` (K shards)."""

    n_shards: int

    @typing.overload
    def gid(self, shard: int, local: int) -> int: ...

    @typing.overload
    def gid(self, shard: int, local: np.ndarray) -> np.ndarray: ...

    def gid(self, shard: int, local: int | np.ndarray) -> int | np.ndarray:
        """The global id(s) of local id(s) of ``shard``: ``local * K + shard`` (:meth:`split` is
        its inverse)."""
        if isinstance(local, np.ndarray):
            return local.astype(np.int64) * self.n_shards + shard
        return int(local) * self.n_shards + shard

    def split(self, ids: Iterable[int]) -> dict[int, list[int]]:
        """Global ids as local ids by shard; negative ids (no image has them) are left out."""
        out: dict[int, list[int]] = {}
        for i in ids:
            if int(i) >= 0:
                shard, local = self.local(i)
                out.setdefault(shard, []).append(local)
        return out

    def local(self, image_id: int) -> tuple[int, int]:
        """``(shard, local id)`` of a global id (the inverse of :meth:`gid`)."""
        local, shard = divmod(int(image_id), self.n_shards)
        return shard, local

    def local_max_id(self, max_id: int | None, shard: int) -> int | None:
        """The largest local id of ``shard`` whose global id is at most ``max_id`` (-1: none)."""
        return None if max_id is None else (int(max_id) - shard) // self.n_shards

    def local_start(self, start: int, shard: int) -> int:
        """The smallest local id of ``shard`` whose global id is at least ``start``."""
        return max(0, -(-(int(start) - shard) // self.n_shards))
