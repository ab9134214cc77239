"""On-disk layout of a database directory (see docs/formats.md).

::

    DB/vocabtree.json      header: magic, format version, parameters (written once)
    DB/vocabulary.vtv      the vocabulary (array container, memory-mapped)
    DB/catalog.sqlite      images table + the name of the current generation
    DB/data/*.vta          immutable array files: postings segments, state, keypoints

A change writes new array files, then one SQLite transaction inserts/deletes catalogue rows and
points ``meta.generation`` at the new file set. A crash before that commit leaves the previous
generation intact (the unreferenced new files are deleted on the next write); a crash after it
leaves the new one. Only one writer at a time: writers hold an exclusive lock on ``DB/lock``.
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import time
from pathlib import Path

import numpy as np

from . import container
from .errors import FormatError, describe

MAGIC = "vocabtree-database"
FORMAT_VERSION = 2  # 2: keypoint files also hold the descriptors (verification)
HEADER = "vocabtree.json"
VOCABULARY = "vocabulary.vtv"
CATALOG = "catalog.sqlite"
DATA = "data"
ARRAY_MAGIC = b"VTARRAY\0"

_SCHEMA = """
CREATE TABLE images (
    id INTEGER PRIMARY KEY,
    path TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    n_features INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    added_at TEXT NOT NULL,
    keypoints TEXT NOT NULL,
    kp_offset INTEGER NOT NULL
);
CREATE INDEX images_sha256 ON images (sha256);
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


def is_database(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a directory with a database header."""
    return (Path(path) / HEADER).is_file()


class Store:
    """Files of one database directory. ``generation`` names the current array files."""

    def __init__(self, root: Path, header: dict, conn: sqlite3.Connection, writable: bool) -> None:
        self.root = root
        self.header = header
        self.conn = conn
        self.writable = writable
        self._lock_fd: int | None = None
        self.generation = self.read_generation()

    # ------------------------------------------------------------------ open / create

    @classmethod
    def create(cls, root: str | os.PathLike, header: dict, vocabulary_file_writer) -> Store:
        """Make a new database directory atomically (built under a temporary name, renamed)."""
        root = Path(root)
        if root.exists():
            raise FormatError(describe(root, "already exists"))
        tmp = root.with_name(f".{root.name}.creating-{os.getpid()}")
        (tmp / DATA).mkdir(parents=True)
        vocabulary_file_writer(tmp / VOCABULARY)
        conn = sqlite3.connect(tmp / CATALOG)
        conn.executescript(_SCHEMA)
        gen = {"number": 0, "segments": [], "state": None}
        conn.execute("INSERT INTO meta VALUES ('generation', ?)", (json.dumps(gen),))
        conn.commit()
        conn.close()
        full = {"magic": MAGIC, "format_version": FORMAT_VERSION, **header}
        (tmp / HEADER).write_text(json.dumps(full, indent=2) + "\n")
        os.replace(tmp, root)
        return cls.open(root, writable=True)

    @classmethod
    def open(cls, root: str | os.PathLike, writable: bool = False) -> Store:
        """Open an existing database directory (raises :class:`FormatError` naming the file)."""
        root = Path(root)
        if not root.exists():
            raise FormatError(describe(root, "no such database"))
        if not root.is_dir():
            raise FormatError(describe(root, "not a database (not a directory)"))
        hp = root / HEADER
        try:
            header = json.loads(hp.read_text())
        except FileNotFoundError:
            raise FormatError(describe(root, f"not a vocabtree database (no {HEADER})")) from None
        except (OSError, ValueError):
            raise FormatError(describe(hp, "damaged database header")) from None
        if not isinstance(header, dict) or header.get("magic") != MAGIC:
            raise FormatError(describe(hp, "not a vocabtree database header"))
        version = header.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise FormatError(
                describe(hp, f"database format {version} is newer than this vocabtree "
                             f"(reads up to {FORMAT_VERSION}): upgrade vocabtree")
            )
        cp = root / CATALOG
        if not cp.is_file():
            raise FormatError(describe(cp, "catalogue missing"))
        try:
            uri = f"file:{cp}?mode={'rw' if writable else 'ro'}"
            conn = sqlite3.connect(uri, uri=True, timeout=30)
            conn.execute("SELECT count(*) FROM images").fetchone()
        except sqlite3.DatabaseError as e:
            raise FormatError(describe(cp, f"damaged catalogue ({e})")) from None
        store = cls(root, header, conn, writable)
        if writable:
            store._lock()
            store.collect_garbage()
        return store

    def _lock(self) -> None:
        fd = os.open(self.root / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FormatError(describe(self.root, "another process is writing this database")) from None
        self._lock_fd = fd
        self.generation = self.read_generation()  # may have moved while we waited

    def close(self) -> None:
        self.conn.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def read_generation(self) -> dict:
        """The generation the catalogue names now."""
        try:
            row = self.conn.execute("SELECT value FROM meta WHERE key='generation'").fetchone()
            gen = json.loads(row[0])
            int(gen["number"])
            list(gen["segments"])
        except (sqlite3.DatabaseError, TypeError, ValueError, KeyError):
            raise FormatError(describe(self.root / CATALOG, "damaged catalogue (generation)")) from None
        return gen

    # ------------------------------------------------------------------ array files

    def path(self, name: str) -> Path:
        return self.root / DATA / name

    def read_arrays(self, name: str) -> tuple[dict, dict[str, np.ndarray]]:
        return container.read(self.path(name), ARRAY_MAGIC)

    def write_arrays(self, kind: str, arrays: dict[str, np.ndarray], meta: dict | None = None) -> str:
        """Write a new array file for the next generation; returns its name."""
        name = f"{kind}-{self.generation['number'] + 1:06d}-{os.urandom(4).hex()}.vta"
        container.write(self.path(name), ARRAY_MAGIC, arrays, meta or {})
        return name

    def referenced(self) -> set[str]:
        names = set(self.generation["segments"])
        if self.generation.get("state"):
            names.add(self.generation["state"])
        names.update(r[0] for r in self.conn.execute("SELECT DISTINCT keypoints FROM images"))
        return names

    def collect_garbage(self) -> None:
        """Delete array files no generation refers to (left by an interrupted write)."""
        keep = self.referenced()
        for p in (self.root / DATA).iterdir():
            if p.name not in keep:
                p.unlink(missing_ok=True)

    # ------------------------------------------------------------------ commit

    def commit(
        self,
        segments: list[str],
        state: str,
        insert: list[tuple] = (),
        delete: list[int] = (),
    ) -> None:
        """Make a new generation visible in one transaction, then drop unreferenced files."""
        old = self.referenced()
        gen = {"number": self.generation["number"] + 1, "segments": segments, "state": state}
        with self.conn:  # one transaction: all or nothing
            if delete:
                self.conn.executemany("DELETE FROM images WHERE id=?", [(int(i),) for i in delete])
            if insert:
                self.conn.executemany(
                    "INSERT INTO images (id, path, width, height, n_features, sha256, added_at, "
                    "keypoints, kp_offset) VALUES (?,?,?,?,?,?,?,?,?)",
                    insert,
                )
            self.conn.execute(
                "UPDATE meta SET value=? WHERE key='generation'", (json.dumps(gen),)
            )
        self.generation = gen
        for name in old - self.referenced():
            self.path(name).unlink(missing_ok=True)

    def bytes_on_disk(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())


def now() -> str:
    """UTC timestamp for ``added_at``."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
