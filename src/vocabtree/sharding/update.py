"""A sharded database's vocabulary update, as one switch for every shard.

The new vocabulary is trained on the stored descriptors of all shards in global id order (the
sample one database holding the same images would draw). Then, with every shard's writer lock
held, each shard is copied (its files hard-linked, its catalogue copied) and the copy re-quantised
and committed with the new vocabulary. Nothing a reader opens has changed until the manifest is
replaced by one naming the copies: that rename is the one step, so a reader never sees two
vocabularies and ``kill -9`` at any point before it leaves the old answers. The old shards are
deleted after it; what an interrupted update left is deleted by the next one.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..database import Database
from ..database.update import figures, train_on, tree_config
from ..errors import ParameterError
from ..storage import ImageRow
from ..storage.manifest import read_manifest, shard_name, write_manifest
from ..storage.store import remove_dir
from ..vocab import Vocabulary
from .files import open_all

if TYPE_CHECKING:
    from .base import ShardsBase

#: What an update makes: shard directories ``shard-007-v2`` and, while it builds them, hidden ones.
_MADE = re.compile(r"^(shard-\d+(-v\d+)?|\.shard-\d+-v\d+\.building-.*)$")


def update_sharded(db: ShardsBase, config, changes: dict, show_progress: bool | None,
                   quantize: Callable | None) -> dict:
    """Retrain ``db``'s vocabulary on all its shards' stored descriptors and switch every shard to
    it in one step; returns the figures of :meth:`Database.update_vocabulary`."""
    root = db.root
    if root is None or not db.shards or not isinstance(db.shards[0], Database):
        raise ParameterError(f"{db.path}: update the vocabulary where the shards are stored")
    manifest = read_manifest(root)
    names = manifest["shards"]
    writers = open_all([root / n for n in names], lambda p: Database.open(p, writable=True, wait=db.wait),
                       Database.close)
    try:
        _remove_debris(root, names)
        old = writers[0].vocabulary
        rows = [(k, r) for k, w in enumerate(writers) for r in w.updater.training_rows()]
        rows.sort(key=lambda kr: kr[1].id * len(writers) + kr[0])  # global id order
        voc, train_s = train_on(_descriptors(writers, rows), len(rows), tree_config(old, config, changes),
                                old.feature, show_progress)
        t1 = time.perf_counter()
        generation = int(manifest.get("generation", 0)) + 1
        fresh = _switched_copies(root, writers, voc, generation, show_progress, quantize and quantize(voc))
        write_manifest(root, fresh, manifest.get("created_at", ""), generation)
    finally:
        for w in writers:
            w.close()
    for n in names:
        remove_dir(root / n, lambda: None)
    db.refresh()
    return figures(len(rows), old, voc, train_s, time.perf_counter() - t1, writers[0].stored.compact)


def _descriptors(writers: Sequence[Database], rows: list[tuple[int, ImageRow]]) -> Iterator[np.ndarray]:
    for k, row in rows:
        yield from writers[k].updater.stored_descriptors([row])


def _switched_copies(root: Path, writers: Sequence[Database], voc: Vocabulary, generation: int,
                     show_progress: bool | None, quantize: Callable | None) -> list[str]:
    """A copy of every shard switched to ``voc`` (one vocabulary file, linked into each); their names."""
    vocab_file = root / f".vocabulary-v{generation}.vtv"
    voc.save(vocab_file)
    out = []
    try:
        for k, w in enumerate(writers):
            name = f"{shard_name(k)}-v{generation}"
            tmp = root / f".{name}.building-{os.getpid()}-{os.urandom(4).hex()}"
            w.updater.clone(tmp)
            with Database.open(tmp, writable=True) as copy:
                copy.updater.switch_vocabulary(voc, show_progress=show_progress, quantize=quantize,
                                       vocabulary_file=vocab_file)
            os.rename(tmp, root / name)
            out.append(name)
    finally:
        vocab_file.unlink(missing_ok=True)
    return out


def _remove_debris(root: Path, names: Sequence[str]) -> None:
    """Delete the shard directories an interrupted update left (not in the manifest)."""
    for p in root.iterdir():
        if p.is_dir() and p.name not in names and _MADE.match(p.name):
            shutil.rmtree(p, ignore_errors=True)
