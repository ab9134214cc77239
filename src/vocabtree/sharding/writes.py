"""Writing to a sharded database: new images to the least filled shard whose lock is free, a changed
file to the shard that holds it, removals to the shards that hold the ids."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Self

import numpy as np

from ..config import AddConfig, updated
from ..database import AddReport, BatchItem, Shard, new_content, settle
from ..database.writes import check_lengths, extracted
from ..errors import Busy, FormatError, NotFound, ReadOnly, describe
from ..features import Features
from ..features.decode import ImageSources, is_file
from ..storage.store import remove_dir
from .base import ShardsBase


class ShardedWrites(ShardsBase):
    """``add``, ``add_features``, ``index_batch``, ``remove`` and the vocabulary update."""

    # ------------------------------------------------------------------ writing

    def destroy(self) -> None:
        """Delete the sharded database from disk and close it (a writer only)."""
        self._need_writable()
        if self.root is None:
            raise ReadOnly("shards held elsewhere are deleted where they are")
        remove_dir(self.root, self.close)

    def _need_writable(self) -> None:
        if not self.writable:
            raise ReadOnly(describe(self.path, "opened read-only; open it writable"))

    def writer(self, wait: float | None = None) -> Self:
        """A writable twin sharing this one's shards: it takes a shard's writer lock only while it
        writes to that shard. Close it (or use ``with``), then :meth:`refresh` this one."""
        return type(self)(self.shards, self.root, names=self._names, writable=True,
                               wait=self.wait if wait is None else wait, owner=False)

    @contextmanager
    def _writers(self) -> Iterator[dict[int, Shard]]:
        """Shard writers opened on demand (see :meth:`_writer`), all closed at the end."""
        open_: dict[int, Shard] = {}
        try:
            yield open_
        finally:
            for w in open_.values():
                w.close()
            if self._owner:
                self.refresh()

    def _writer(self, writers: dict[int, Shard], shard: int, wait: float) -> Shard:
        if shard not in writers:
            w = self.shards[shard].writer(wait)
            if self._layout_changed():  # a vocabulary update retired this shard meanwhile
                w.close()
                raise FormatError(describe(self.path, "its vocabulary was updated since it was opened; "
                                                      "open it again"))
            writers[shard] = w
        return writers[shard]

    def _free_shard(self, writers: dict[int, Shard], sizes: list[int], wait: float) -> int:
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
        known: dict[str, int | str] = dict(self.hashes())
        report = AddReport()
        images, results = extracted(images, known, config, self.vocabulary.feature, extract, self.whole)
        with self._writers() as writers:
            sizes = self._sizes()
            added: dict[str, int] = {}
            for batch in new_content(results, known, report, config.batch_size, len(images), show_progress):
                ids, changed = self._index(batch, writers, sizes, config.wait)
                added.update(zip((name for name, _, _ in batch), ids, strict=True))
                report.ids += ids
                report.updated += changed
        settle(report, added)
        return report

    def index_batch(self, batch: list[BatchItem]
                    ) -> tuple[list[int], list[tuple[str, int, int]]]:
        """As :meth:`Database.index_batch`, dealt over the shards (ids global)."""
        self._need_writable()
        with self._writers() as writers:
            return self._index(batch, writers, self._sizes(), self.wait)

    def _index(self, batch: list[BatchItem], writers: dict[int, Shard], sizes: list[int],
               wait: float) -> tuple[list[int], list[tuple[str, int, int]]]:
        """Deal a batch over the shards and commit each shard's part; ids in input order."""
        files = [n for n, _, src in batch if is_file(src)]
        holder = {p: s for s, found in enumerate(self._each(lambda _, sh: sh.ids_of(files)))
                  for p, ids in found.items() if ids}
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
        changed: list[tuple[str, int, int]] = []
        for s, ks in sorted(parts.items()):
            ids, moved = writers[s].index_batch([batch[k] for k in ks])
            new.update((k, self.ids.gid(s, i)) for k, i in zip(ks, ids, strict=True))
            changed += [(n, self.ids.gid(s, o), self.ids.gid(s, i)) for n, o, i in moved]
        return [new[k] for k in range(len(batch))], changed

    def add_features(self, features: Sequence[Features], paths: Sequence[str],
                     sha256: Sequence[str] | None = None,
                     words: Sequence[np.ndarray] | None = None) -> list[int]:
        """As :meth:`Database.add_features`, dealt over the shards; returns global ids."""
        self._need_writable()
        check_lengths(features, paths, words)
        hashes = sha256 or [""] * len(paths)
        out: dict[int, int] = {}
        with self._writers() as writers:
            sizes = self._sizes()
            parts: dict[int, list[int]] = {}
            for k in range(len(paths)):
                s = self._free_shard(writers, sizes, self.wait)
                sizes[s] += 1
                parts.setdefault(s, []).append(k)
            for s, ks in sorted(parts.items()):
                ids = writers[s].add_features([features[k] for k in ks], [paths[k] for k in ks],
                                              [hashes[k] for k in ks],
                                              None if words is None else [words[k] for k in ks])
                out.update((k, self.ids.gid(s, i)) for k, i in zip(ks, ids, strict=True))
        return [out[k] for k in range(len(paths))]

    def remove(self, ids: Iterable[int]) -> None:
        """Remove images by global id, each in the shard that holds it."""
        self._need_writable()
        ids = sorted({int(i) for i in ids})
        have = self.paths(ids)
        missing = [i for i in ids if i not in have]
        if missing:
            raise NotFound(f"{self.path}: no image with id {', '.join(map(str, missing))}")
        with self._writers() as writers:
            for s, local in self.ids.split(ids).items():
                self._writer(writers, s, self.wait).remove(local)

    def add_whole(self, *, image_root: str | os.PathLike | None = None,
                  show_progress: bool | None = None) -> int:
        """As :meth:`Database.add_whole`, shard by shard (one commit each: a run cut short leaves
        the shards it finished described, and running it again describes the rest)."""
        self._need_writable()
        with self._writers() as writers:
            return sum(self._writer(writers, k, self.wait).add_whole(image_root=image_root,
                                                                   show_progress=show_progress)
                       for k in range(self.n_shards))

    def update_vocabulary(self, config=None, *, show_progress: bool | None = None,
                          quantize: Callable | None = None, **changes) -> dict:
        """As :meth:`Database.update_vocabulary`: every shard switches to the new vocabulary in one
        step (:func:`.update.update_sharded`)."""
        from .update import update_sharded

        self._need_writable()
        return update_sharded(self, config, changes, show_progress, quantize)

