"""A sharded database on disk: made atomically (built under a temporary name, then renamed), its
shards opened all or none."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from ..config import IndexConfig
from ..database import Database
from ..errors import ParameterError, describe
from ..storage.manifest import shard_name, share_file, write_manifest
from ..storage.store import VOCABULARY, Exists, now
from ..vocab import Vocabulary

S = TypeVar("S")


def make_sharded(path: str | os.PathLike, vocabulary: Vocabulary | str | os.PathLike, shards: int,
                 config: IndexConfig) -> Path:
    """Create an empty sharded database of ``shards`` shards at ``path`` (a new directory): nothing
    is left behind in any outcome, and :class:`Exists` when another process made it first."""
    if shards < 1:
        raise ParameterError(f"shards must be >= 1 (got {shards})")
    root = Path(path)
    if root.exists() or root.is_symlink():
        raise Exists(describe(root, "already exists"))
    tmp = root.with_name(f".{root.name}.creating-{os.getpid()}-{os.urandom(4).hex()}")
    try:
        tmp.mkdir(parents=True)
        vocab_file = tmp / VOCABULARY
        if isinstance(vocabulary, Vocabulary):
            vocabulary.save(vocab_file)
        else:
            shutil.copyfile(vocabulary, vocab_file)
        names = [shard_name(i) for i in range(shards)]
        for name in names:
            Database.create(tmp / name, vocab_file, config).close()
            share_file(vocab_file, tmp / name / VOCABULARY)
        write_manifest(tmp, names, now())
        try:
            os.rename(tmp, root)
        except OSError as e:
            raise Exists(describe(root, "already exists")) from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def open_all(paths: Sequence[Path], opener: Callable[[Path], S], close: Callable[[S], None]) -> list[S]:
    """``opener`` of every path; when one fails, those opened are closed again."""
    out: list[S] = []
    try:
        for p in paths:
            out.append(opener(p))
    except BaseException:
        for s in out:
            close(s)
        raise
    return out
