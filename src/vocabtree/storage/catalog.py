"""The SQLite catalogue of a database: one row per image, and the name of the current generation.

All of vocabtree's SQL is here; rows come out as :class:`ImageRow`.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterable, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

from ..config import INT64_MAX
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
#: Added since format 2 was fixed; a writer adds them to older catalogues (readers cope without).
_UPGRADE = """
CREATE INDEX IF NOT EXISTS images_path ON images (path);
CREATE TABLE IF NOT EXISTS origins (id INTEGER PRIMARY KEY, cwd TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS metadata (id INTEGER PRIMARY KEY, json TEXT NOT NULL);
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
#: Rows a catalogue keeps of those read by id (:meth:`Catalog._known_rows`): a few MB.
ROW_CACHE = 16_384


class Catalog:
    """A catalogue: one SQLite connection per thread to a file, or one shared in-memory database
    (``":memory:"``, guarded by a lock) for an in-memory store."""

    def __init__(self, connect, where: object) -> None:
        self._connect = connect
        self._where = where
        self._local = threading.local()
        self._all: list[sqlite3.Connection] = []
        self._guard = threading.Lock()
        #: rows read by id, and the generation text they were read under (:meth:`_known_rows`)
        self._rows: dict[int, ImageRow] = {}
        self._rows_at: str | None = None

    @property
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._connect()
            self._local.conn = conn
            with self._guard:
                self._all.append(conn)
        return conn

    @classmethod
    def create(cls, path: Path | str) -> Catalog:
        """A new, empty catalogue whose generation 0 has no files."""
        if str(path) == ":memory:":
            shared = sqlite3.connect(":memory:", check_same_thread=False)
            catalog = cls(lambda: shared, path)
        else:
            catalog = cls(lambda: sqlite3.connect(str(path), check_same_thread=False), path)
        conn = catalog._conn
        conn.executescript(_SCHEMA + _UPGRADE)
        conn.execute("INSERT INTO meta VALUES ('generation', ?)",
                     (json.dumps({"number": 0, "segments": [], "state": None}),))
        conn.commit()
        return catalog

    @classmethod
    def open(cls, path: Path, writable: bool) -> Catalog:
        """Open an existing catalogue (raises :class:`FormatError` naming the file)."""
        if not path.is_file():
            raise FormatError(describe(path, "catalogue missing"))
        uri = f"file:{path}?mode={'rw' if writable else 'ro'}"
        catalog = cls(lambda: sqlite3.connect(uri, uri=True, timeout=30, check_same_thread=False), path)
        try:
            catalog._conn.execute("SELECT count(*) FROM images").fetchone()
        except sqlite3.DatabaseError as e:
            catalog.close()
            raise FormatError(describe(path, f"damaged catalogue ({e})")) from None
        return catalog

    def close(self) -> None:
        with self._guard:
            for conn in {id(c): c for c in self._all}.values():
                conn.close()
            self._all.clear()
        self._local = threading.local()

    def upgrade(self) -> None:
        """Add what newer versions keep (an index on paths, where each add ran)."""
        with self._conn:
            self._conn.executescript(_UPGRADE)

    def origins(self, ids: Sequence[int]) -> dict[int, str]:
        """The working directory each image was added from (relative paths resolve against it);
        images added by older versions have none."""
        try:
            ids = _stored_ids(ids)
            out: dict[int, str] = {}
            for start in range(0, len(ids), _CHUNK):
                part = ids[start: start + _CHUNK]
                out.update(self._conn.execute(
                    f"SELECT id, cwd FROM origins WHERE id IN ({','.join('?' * len(part))})", part))
            return out
        except sqlite3.OperationalError as e:
            return _older({}, e)

    def metadata(self, ids: Sequence[int]) -> dict[int, dict]:
        """The metadata stored with each image that has some (the service's uploads)."""
        try:
            ids = _stored_ids(ids)
            out: dict[int, dict] = {}
            for start in range(0, len(ids), _CHUNK):
                part = ids[start: start + _CHUNK]
                out.update((i, json.loads(m)) for i, m in self._conn.execute(
                    f"SELECT id, json FROM metadata WHERE id IN ({','.join('?' * len(part))})", part))
            return out
        except sqlite3.OperationalError as e:
            return _older({}, e)

    def has_hash(self, sha256: str) -> bool:
        """Whether an image with this content is indexed."""
        row = self._conn.execute("SELECT 1 FROM images WHERE sha256=? LIMIT 1", (sha256,)).fetchone()
        return row is not None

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

    def hashes(self) -> dict[str, int]:
        """sha256 -> id of every indexed image."""
        return dict(self._conn.execute("SELECT sha256, id FROM images"))

    def rows(self, ids: Sequence[int] | None = None, offset: int = 0,
             limit: int | None = None) -> list[ImageRow]:
        """Rows by ascending id: all of them (from ``offset``, at most ``limit``), or those of ``ids``
        (unknown ids are left out)."""
        if ids is None:
            cur = self._conn.execute(f"SELECT {_COLUMNS} FROM images ORDER BY id LIMIT ? OFFSET ?",
                                     (-1 if limit is None else min(int(limit), INT64_MAX),
                                      min(max(int(offset), 0), INT64_MAX)))
            return [ImageRow(*r) for r in cur]
        wanted = list(dict.fromkeys(_stored_ids(ids)))
        known = self._known_rows()
        missing = [i for i in wanted if i not in known]
        # rows past what the cache keeps are answered without being kept
        read: dict[int, ImageRow] = known if len(known) + len(missing) <= ROW_CACHE else {}
        for start in range(0, len(missing), _CHUNK):
            part = missing[start: start + _CHUNK]
            for r in self._conn.execute(
                    f"SELECT {_COLUMNS} FROM images WHERE id IN ({','.join('?' * len(part))})", part):
                row = ImageRow(*r)
                read[row.id] = row
        found = (known.get(i) or read.get(i) for i in wanted)
        return sorted((r for r in found if r is not None), key=lambda r: r.id)

    def _known_rows(self) -> dict[int, ImageRow]:
        """The rows read by id since the catalogue named its current generation (every change of
        a row commits a new one, in the same transaction), at most :data:`ROW_CACHE` of them: a
        reader's queries read their candidates' rows from SQLite once a generation."""
        (text,) = self._conn.execute("SELECT value FROM meta WHERE key='generation'").fetchone()
        with self._guard:
            if text != self._rows_at:
                self._rows, self._rows_at = {}, text
            return self._rows

    def rows_from(self, start: int, limit: int) -> list[ImageRow]:
        """At most ``limit`` rows of ids ``start`` and up, by ascending id (one indexed range read)."""
        start = min(max(int(start), 0), INT64_MAX)
        cur = self._conn.execute(f"SELECT {_COLUMNS} FROM images WHERE id >= ? ORDER BY id LIMIT ?",
                                 (start, min(max(int(limit), 0), INT64_MAX)))
        return [ImageRow(*r) for r in cur]

    def count_below(self, image_id: int) -> int:
        """How many images have an id below ``image_id``."""
        image_id = min(max(int(image_id), 0), INT64_MAX)
        return int(self._conn.execute("SELECT COUNT(*) FROM images WHERE id < ?", (image_id,)).fetchone()[0])

    def copy_to(self, path: Path) -> None:
        """A consistent copy of the whole catalogue in a new file ``path`` (SQLite's backup)."""
        dest = sqlite3.connect(path)
        try:
            self._conn.backup(dest)
        finally:
            dest.close()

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

    def commit(self, generation: dict, insert: Sequence[ImageRow] = (), delete: Sequence[int] = (),
               cwd: str | None = None, metadata: dict[int, dict] | None = None,
               moved: Sequence[tuple[int, str, int]] = ()) -> None:
        """In one transaction: delete rows, insert rows (added from working directory ``cwd``, with
        ``metadata`` by id), point rows at new keypoint files (``moved``: id, file, offset), and
        name the new generation."""
        with self._conn:  # all or nothing
            if moved:
                self._conn.executemany("UPDATE images SET keypoints=?, kp_offset=? WHERE id=?",
                                       [(f, int(o), int(i)) for i, f, o in moved])
            if delete:
                gone = [(int(i),) for i in delete]
                for table in ("images", "origins", "metadata"):
                    self._conn.executemany(f"DELETE FROM {table} WHERE id=?", gone)
            if metadata:
                self._conn.executemany("INSERT INTO metadata VALUES (?, ?)",
                                       [(int(i), json.dumps(m)) for i, m in metadata.items()])
            if insert:
                self._conn.executemany(f"INSERT INTO images ({_COLUMNS}) VALUES (?,?,?,?,?,?,?,?,?)",
                                       [astuple(r) for r in insert])
                if cwd is not None:
                    self._conn.executemany("INSERT INTO origins VALUES (?, ?)", [(r.id, cwd) for r in insert])
            self._conn.execute("UPDATE meta SET value=? WHERE key='generation'", (json.dumps(generation),))



def _stored_ids(ids: Iterable[int]) -> list[int]:
    """``ids`` as ints, without those SQLite cannot hold (no image has them: they are not found)."""
    return [i for i in map(int, ids) if -INT64_MAX - 1 <= i <= INT64_MAX]


def _older(empty: dict, e: sqlite3.OperationalError) -> dict:
    """``empty`` for a table an older catalogue, opened read-only, has not got; any other failure
    (a locked or damaged database) is raised, not turned into an empty answer."""
    if "no such table" in str(e):
        return empty
    raise e
