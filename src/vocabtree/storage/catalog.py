"""The SQLite catalogue of a database: one row per image, and the name of the current generation.

All of vocabtree's SQL is here; rows come out as :class:`ImageRow`.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

from ..errors import FormatError, describe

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
#: Largest number of ids bound in one ``IN (...)`` (SQLite's limit is 999 in old builds).
_CHUNK = 500


@dataclass(frozen=True)
class ImageRow:
    """One catalogue row: ``path`` exactly as given to add; ``keypoints``/``kp_offset`` locate the
    image's features in an array file of the database."""

    id: int
    path: str
    width: int
    height: int
    n_features: int
    sha256: str
    added_at: str
    keypoints: str
    kp_offset: int

    def public(self) -> dict:
        """The row as users see it (without the storage location)."""
        return {"id": self.id, "path": self.path, "width": self.width, "height": self.height,
                "n_features": self.n_features, "sha256": self.sha256, "added_at": self.added_at}


_COLUMNS = ", ".join(f.name for f in fields(ImageRow))


class Catalog:
    """A connection to a catalogue (a file, or ``":memory:"`` for an in-memory database)."""

    def __init__(self, conn: sqlite3.Connection, where: object) -> None:
        self._conn = conn
        self._where = where

    @classmethod
    def create(cls, path: Path | str) -> Catalog:
        """A new, empty catalogue whose generation 0 has no files."""
        conn = sqlite3.connect(str(path))
        conn.executescript(_SCHEMA)
        conn.execute("INSERT INTO meta VALUES ('generation', ?)",
                     (json.dumps({"number": 0, "segments": [], "state": None}),))
        conn.commit()
        return cls(conn, path)

    @classmethod
    def open(cls, path: Path, writable: bool) -> Catalog:
        """Open an existing catalogue (raises :class:`FormatError` naming the file)."""
        if not path.is_file():
            raise FormatError(describe(path, "catalogue missing"))
        try:
            conn = sqlite3.connect(f"file:{path}?mode={'rw' if writable else 'ro'}", uri=True, timeout=30)
            conn.execute("SELECT count(*) FROM images").fetchone()
        except sqlite3.DatabaseError as e:
            raise FormatError(describe(path, f"damaged catalogue ({e})")) from None
        return cls(conn, path)

    def close(self) -> None:
        self._conn.close()

    def generation(self) -> dict:
        """The generation the catalogue names now: ``{"number", "segments", "state"}``."""
        try:
            row = self._conn.execute("SELECT value FROM meta WHERE key='generation'").fetchone()
            gen = json.loads(row[0])
            int(gen["number"])
            list(gen["segments"])
        except (sqlite3.DatabaseError, TypeError, ValueError, KeyError):
            raise FormatError(describe(self._where, "damaged catalogue (generation)")) from None
        return gen

    def count(self) -> int:
        return int(self._conn.execute("SELECT count(*) FROM images").fetchone()[0])

    def hashes(self) -> dict[str, int]:
        """sha256 -> id of every indexed image."""
        return dict(self._conn.execute("SELECT sha256, id FROM images"))

    def rows(self, ids: Sequence[int] | None = None, offset: int = 0,
             limit: int | None = None) -> list[ImageRow]:
        """Rows by ascending id: all of them (from ``offset``, at most ``limit``), or those of ``ids``
        (unknown ids are left out)."""
        if ids is None:
            cur = self._conn.execute(f"SELECT {_COLUMNS} FROM images ORDER BY id LIMIT ? OFFSET ?",
                                     (-1 if limit is None else int(limit), int(offset)))
            return [ImageRow(*r) for r in cur]
        out: list[ImageRow] = []
        ids = [int(i) for i in ids]
        for start in range(0, len(ids), _CHUNK):
            part = ids[start: start + _CHUNK]
            out += [ImageRow(*r) for r in self._conn.execute(
                f"SELECT {_COLUMNS} FROM images WHERE id IN ({','.join('?' * len(part))})", part)]
        return sorted(out, key=lambda r: r.id)

    def ids_of_paths(self, paths: Iterable[str]) -> dict[str, list[int]]:
        """path -> ids of the images added under that path."""
        out: dict[str, list[int]] = {}
        for p in paths:
            out[p] = [r[0] for r in self._conn.execute(
                "SELECT id FROM images WHERE path=? ORDER BY id", (p,))]
        return out

    def keypoint_files(self) -> set[str]:
        """Names of the array files that hold the images' features."""
        return {r[0] for r in self._conn.execute("SELECT DISTINCT keypoints FROM images")}

    def commit(self, generation: dict, insert: Sequence[ImageRow] = (), delete: Sequence[int] = ()) -> None:
        """In one transaction: delete rows, insert rows, and name the new generation."""
        with self._conn:  # all or nothing
            if delete:
                self._conn.executemany("DELETE FROM images WHERE id=?", [(int(i),) for i in delete])
            if insert:
                self._conn.executemany(f"INSERT INTO images ({_COLUMNS}) VALUES (?,?,?,?,?,?,?,?,?)",
                                       [astuple(r) for r in insert])
            self._conn.execute("UPDATE meta SET value=? WHERE key='generation'", (json.dumps(generation),))
