"""The manifest of a sharded database: K ordinary databases (shards) sharing one vocabulary.

::

    DB/shards.json       {"magic": "vocabtree-sharded", "format_version": 1, "shards": [names],
                          "created_at"}
    DB/vocabulary.vtv    the vocabulary; each shard's ``vocabulary.vtv`` is a hard link to it
                         (a copy where the file system has no hard links)
    DB/shard-000/ ...    ordinary databases (each can be opened, queried or copied on its own)

A vocabulary update writes a whole new set of shards (``shard-000-v1``, ...) beside the old ones;
the manifest's rename is the one step that makes them current, and the old ones are deleted after.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import FormatError, describe

MANIFEST = "shards.json"
SHARDED_MAGIC = "vocabtree-sharded"
SHARDED_VERSION = 1


def shard_name(i: int) -> str:
    """The directory name of shard ``i``."""
    return f"shard-{i:03d}"


def read_manifest(root: Path) -> dict:
    """The manifest of a sharded database (raises :class:`FormatError` naming the file)."""
    path = root / MANIFEST
    try:
        m = json.loads(path.read_text())
        ok = m.get("magic") == SHARDED_MAGIC and isinstance(m.get("shards"), list) and m["shards"]
    except (OSError, ValueError, AttributeError):
        ok = False
    if not ok:
        raise FormatError(describe(path, "damaged shard manifest"))
    if m.get("format_version", 0) > SHARDED_VERSION:
        raise FormatError(describe(path, f"made by a newer vocabtree (format {m['format_version']})"))
    return m


def write_manifest(root: Path, shards: list[str], created_at: str, generation: int = 0) -> None:
    """Write the manifest (by rename: never half written, and what makes a new layout current).
    ``generation`` counts the vocabulary updates that switched every shard (0: none)."""
    tmp = root / f".{MANIFEST}.{os.getpid()}"
    tmp.write_text(json.dumps({"magic": SHARDED_MAGIC, "format_version": SHARDED_VERSION,
                               "shards": shards, "created_at": created_at, "generation": generation},
                              indent=2) + "\n")
    os.replace(tmp, root / MANIFEST)


def share_file(source: Path, dest: Path) -> None:
    """Make ``dest`` the same file as ``source`` (a hard link; a copy where links fail)."""
    tmp = dest.with_name(f".{dest.name}.link")
    try:
        os.link(source, tmp)
    except OSError:
        tmp.write_bytes(source.read_bytes())
    os.replace(tmp, dest)
