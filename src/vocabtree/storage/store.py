"""On-disk layout of a database directory (see docs/formats.md), generations and the writer lock.

::

    DB/vocabtree.json      header: magic, format version, parameters (written once)
    DB/vocabulary.vtv      the vocabulary (array container, memory-mapped)
    DB/catalog.sqlite      images table + the name of the current generation
    DB/data/*.vta          immutable array files: postings segments, state, keypoints
    DB/originals/ab/abc…   image bytes kept by the database (the service's uploads), named by sha256

A change writes new array files, then one SQLite transaction inserts/deletes catalogue rows and
points ``meta.generation`` at the new file set. A crash before that commit leaves the previous
generation intact (the unreferenced new files are deleted on the next write); a crash after it
leaves the new one. Only one writer at a time: writers hold an exclusive lock on ``DB/lock``.
A :meth:`Store.memory` store keeps the same structure in memory (loop detection).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

import numpy as np

from ..errors import Busy, FormatError, ReadOnly, describe
from . import container
from .catalog import Catalog, ImageRow
from .container import VOCABULARY_MAGIC
from .manifest import MANIFEST, share_file

MAGIC = "vocabtree-database"
FORMAT_VERSION = 2  # 2: keypoint files also hold the descriptors (verification)
HEADER = "vocabtree.json"
VOCABULARY = "vocabulary.vtv"
CATALOG = "catalog.sqlite"
DATA = "data"
ORIGINALS = "originals"
LOCK = "lock"
ARRAY_MAGIC = b"VTARRAY\0"


class Exists(FormatError):
    """The database to create exists already (perhaps another process just created it)."""


def is_database(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a directory with a database header."""
    return (Path(path) / HEADER).is_file()


class DiskArrays:
    """Array files in a folder (memory-mapped on read, written atomically)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def path(self, name: str) -> Path:
        return self.folder / name

    def read(self, name: str) -> dict[str, np.ndarray]:
        return container.read(self.path(name), ARRAY_MAGIC)[1]

    def write(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        container.write(self.path(name), ARRAY_MAGIC, arrays, {})

    def delete(self, name: str) -> None:
        self.path(name).unlink(missing_ok=True)

    def names(self) -> list[str]:
        return [p.name for p in self.folder.iterdir()]


class MemoryArrays:
    """The same interface over a dict (an in-memory database)."""

    def __init__(self) -> None:
        self._files: dict[str, dict[str, np.ndarray]] = {}

    def path(self, name: str) -> str:
        return f"<memory>/{name}"

    def read(self, name: str) -> dict[str, np.ndarray]:
        try:
            return self._files[name]
        except KeyError:
            raise FormatError(describe(self.path(name), "file not found")) from None

    def write(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        self._files[name] = dict(arrays)

    def delete(self, name: str) -> None:
        self._files.pop(name, None)

    def names(self) -> list[str]:
        return list(self._files)


class Store:
    """Header, catalogue and array files of one database; ``generation`` names the current files."""

    def __init__(self, root: Path | None, header: dict, catalog: Catalog,
                 files: DiskArrays | MemoryArrays, writable: bool) -> None:
        self.root = root
        self.header = header
        self.catalog = catalog
        self.files = files
        self.writable = writable
        self._lock_fd: int | None = None
        self.generation = catalog.generation()

    # ------------------------------------------------------------------ open / create

    @classmethod
    def create(cls, root: str | os.PathLike, header: dict,
               write_vocabulary: Callable[[Path], None]) -> Store:
        """Make a new database directory atomically: built under a temporary name with its writer
        lock already held, then renamed. Raises :class:`Exists` when ``root`` exists (also when
        another process created it first); nothing is left behind in any outcome."""
        root = Path(root)
        if root.exists() or root.is_symlink():
            raise Exists(describe(root, "already exists"))
        tmp = root.with_name(f".{root.name}.creating-{os.getpid()}-{os.urandom(4).hex()}")
        fd = None
        try:
            (tmp / DATA).mkdir(parents=True)
            fd = _locked(tmp / LOCK, wait=0.0)
            write_vocabulary(tmp / VOCABULARY)
            Catalog.create(tmp / CATALOG).close()
            full = {"magic": MAGIC, "format_version": FORMAT_VERSION, **header}
            (tmp / HEADER).write_text(json.dumps(full, indent=2) + "\n")
            try:
                os.rename(tmp, root)  # fails when another process made root meanwhile
            except OSError as e:
                if not root.exists():
                    raise
                raise Exists(describe(root, "already exists")) from e
        except BaseException:
            if fd is not None:
                os.close(fd)
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls._opened(root, read_header(root), writable=True, lock_fd=fd)

    @classmethod
    def memory(cls, header: dict) -> Store:
        """An in-memory store: nothing is written to disk, nothing outlives the process."""
        full = {"magic": MAGIC, "format_version": FORMAT_VERSION, **header}
        return cls(None, full, Catalog.create(":memory:"), MemoryArrays(), writable=True)

    @classmethod
    def open(cls, root: str | os.PathLike, writable: bool = False, wait: float = 0.0) -> Store:
        """Open an existing database directory (raises :class:`FormatError` naming the file).
        A writer waits up to ``wait`` seconds for another writer's lock, then raises :class:`Busy`."""
        root = Path(root)
        header = read_header(root)
        return cls._opened(root, header, writable, _locked(root / LOCK, wait) if writable else None)

    @classmethod
    def _opened(cls, root: Path, header: dict, writable: bool, lock_fd: int | None) -> Store:
        try:
            catalog = Catalog.open(root / CATALOG, writable)
        except BaseException:
            if lock_fd is not None:
                os.close(lock_fd)
            raise
        store = cls(root, header, catalog, DiskArrays(root / DATA), writable)
        store._lock_fd = lock_fd
        if writable:
            catalog.upgrade()
            store.collect_garbage()
        return store

    def destroy(self) -> None:
        """Delete the database directory (a writer's): moved aside by one rename while the lock
        is held, so no other process opens it half deleted, then removed."""
        if self.root is None or self._lock_fd is None:
            raise ReadOnly(describe(self.where, "only the writer may delete a database"))
        remove_dir(self.root, self.close)

    def clone(self, dest: Path) -> None:
        """A copy of this database at ``dest`` (a new directory; a writer's, so nothing changes
        meanwhile): header, vocabulary, array files and kept originals hard-linked (none is changed
        once written), the catalogue copied; the thumbnails are left (they are made again)."""
        if self.root is None:
            raise FormatError("an in-memory database has no files to copy")
        (dest / DATA).mkdir(parents=True)
        for name in (HEADER, VOCABULARY):
            share_file(self.root / name, dest / name)
        for name in self.files.names():
            share_file(self.root / DATA / name, dest / DATA / name)
        for kept in (self.root / ORIGINALS).glob("*/*"):
            (dest / ORIGINALS / kept.parent.name).mkdir(parents=True, exist_ok=True)
            share_file(kept, dest / ORIGINALS / kept.parent.name / kept.name)
        self.catalog.copy_to(dest / CATALOG)

    def close(self) -> None:
        self.catalog.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    @property
    def where(self) -> Path | str:
        """The directory, or ``"<memory>"``."""
        return self.root if self.root is not None else "<memory>"

    # ------------------------------------------------------------------ array files

    def write_arrays(self, kind: str, arrays: dict[str, np.ndarray]) -> str:
        """Write a new array file for the next generation; returns its name."""
        name = f"{kind}-{self.generation['number'] + 1:06d}-{os.urandom(4).hex()}.vta"
        self.files.write(name, arrays)
        return name

    def referenced(self) -> set[str]:
        names = set(self.generation["segments"])
        for key in ("state", "vocabulary"):
            if self.generation.get(key):
                names.add(self.generation[key])
        return names | self.catalog.keypoint_files()

    def vocabulary_path(self) -> Path:
        """The current generation's vocabulary file: the one it names in ``data/`` after a
        vocabulary update, else the one the database was created with."""
        if self.root is None:
            raise FormatError("an in-memory database has no vocabulary file")
        name = self.generation.get("vocabulary")
        return self.root / DATA / name if name else self.root / VOCABULARY

    def write_vocabulary(self, write: Callable[[Path], object]) -> str:
        """Write a new vocabulary file for the next generation (``write(path)``); returns its name."""
        if self.root is None:
            raise FormatError("an in-memory database cannot change its vocabulary")
        name = f"vocab-{self.generation['number'] + 1:06d}-{os.urandom(4).hex()}.vtv"
        write(self.root / DATA / name)
        return name

    def scratch(self) -> AbstractContextManager[Callable[[str, np.dtype, tuple[int, ...]], np.ndarray]]:
        """:func:`scratch_arrays` in the data folder (in memory for an in-memory store): what a
        merge's output arrays are made of; what a crash leaves is garbage, collected."""
        return scratch_arrays(None if self.root is None else self.root / DATA)

    def collect_garbage(self) -> None:
        """Delete array files no generation refers to (left by an interrupted write)."""
        keep = self.referenced()
        for name in self.files.names():
            if name not in keep:
                self.files.delete(name)

    # ------------------------------------------------------------------ kept originals

    def original(self, sha256: str) -> Path | None:
        """The kept bytes of an image with this content, if the database keeps them."""
        if self.root is None or len(sha256) < 3:
            return None
        path = self.root / ORIGINALS / sha256[:2] / sha256
        return path if path.is_file() else None

    def keep_original(self, sha256: str, data: bytes) -> None:
        """Keep image bytes under their sha256 (before the commit that refers to them: a crash in
        between leaves an unreferenced copy, which the next removal of that content deletes)."""
        if self.root is None or self.original(sha256) is not None:
            return
        folder = self.root / ORIGINALS / sha256[:2]
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{sha256}.{os.urandom(4).hex()}"
        tmp.write_bytes(data)
        os.replace(tmp, folder / sha256)

    def drop_originals(self, hashes: set[str]) -> None:
        """Delete kept bytes that no image refers to any more."""
        for sha in hashes:
            path = self.original(sha)
            if path is not None and not self.catalog.has_hash(sha):
                path.unlink(missing_ok=True)

    # ------------------------------------------------------------------ commit

    def commit(self, segments: list[str], state: str, insert: Sequence[ImageRow] = (),
               delete: Sequence[int] = (), cwd: str | None = None,
               metadata: dict[int, dict] | None = None, moved: Sequence[tuple[int, str, int]] = (),
               vocabulary: str | None = None, whole: bool = False) -> None:
        """Make a new generation visible in one transaction, then drop unreferenced files.
        ``vocabulary`` names a new vocabulary file (default: the current one is kept); ``whole``:
        from this generation on every image has its whole-image descriptor (kept by later ones)."""
        old = self.referenced()
        gen = {"number": self.generation["number"] + 1, "segments": segments, "state": state}
        vocabulary = vocabulary or self.generation.get("vocabulary")
        if vocabulary:
            gen["vocabulary"] = vocabulary
        if whole or self.generation.get("whole"):
            gen["whole"] = True
        self.catalog.commit(gen, insert, delete, cwd, metadata, moved)
        self.generation = gen
        for name in old - self.referenced():
            self.files.delete(name)


@contextmanager
def scratch_arrays(folder: Path | None) -> Iterator[Callable[[str, np.dtype, tuple[int, ...]], np.ndarray]]:
    """``allocate(name, dtype, shape)``: zero-filled arrays as files mapped in ``folder`` (so the
    memory of what fills them stays bounded), deleted at the end of the block; in memory when
    ``folder`` is None."""
    made: list[Path] = []

    def allocate(name: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
        if folder is None or not int(np.prod(shape)):
            return np.zeros(shape, dtype)
        path = folder / f".merge-{os.getpid()}-{os.urandom(4).hex()}-{name}"
        made.append(path)
        return np.memmap(path, dtype, "w+", shape=shape)

    try:
        yield allocate
    finally:
        for p in made:
            p.unlink(missing_ok=True)


def disk_usage(root: Path) -> int:
    """Bytes of the files under ``root``, each file counted once however many hard links it has
    there (a sharded database's shards share one vocabulary file)."""
    seen: set[tuple[int, int]] = set()
    total = 0
    for p in root.rglob("*"):
        try:
            st = p.stat()
        except OSError:  # removed meanwhile (garbage collection)
            continue
        if p.is_file() and (st.st_dev, st.st_ino) not in seen:
            seen.add((st.st_dev, st.st_ino))
            total += st.st_size
    return total


def remove_dir(root: Path, close: Callable[[], None]) -> None:
    """Delete a database directory: renamed aside (hidden, unique) while its writer still holds
    it, then ``close`` (which releases it), then removed."""
    aside = root.with_name(f".{root.name}.removing-{os.getpid()}-{os.urandom(4).hex()}")
    os.rename(root, aside)
    close()
    shutil.rmtree(aside, ignore_errors=True)


def _locked(path: Path, wait: float) -> int:
    """A file descriptor holding the exclusive lock on ``path``, waiting up to ``wait`` seconds."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = time.monotonic() + max(wait, 0.0)
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return fd
        except BlockingIOError:
            if time.monotonic() >= deadline:
                os.close(fd)
                waited = f" (waited {wait:g} s)" if wait > 0 else ""
                reason = f"another process is writing this database{waited}"
                raise Busy(describe(path.parent, reason)) from None
            time.sleep(0.05)


def kind_of(path: str | os.PathLike) -> str:
    """What a path holds: ``"database"``, ``"sharded"`` (a sharded database), ``"vocabulary"``,
    ``"array"`` (a database's array file), ``"directory"``, ``"missing"`` or ``"other"``; read
    from content, not names."""
    p = Path(path)
    if p.is_dir():
        if (p / HEADER).is_file():
            return "database"
        return "sharded" if (p / MANIFEST).is_file() else "directory"
    if not p.exists():
        return "missing"
    try:
        with open(p, "rb") as f:
            head = f.read(8)
    except OSError:
        return "other"
    return {VOCABULARY_MAGIC: "vocabulary", ARRAY_MAGIC: "array"}.get(head, "other")


def not_a(path: str | os.PathLike, wanted: str) -> str:
    """The one-line reason why ``path`` is not a ``wanted`` ("database" or "vocabulary")."""
    kind = kind_of(path)
    if kind == "missing":
        return describe(path, f"no such {wanted}")
    if kind in ("database", "vocabulary") and kind != wanted:
        return f"{path} is a {kind}, not a {wanted}"
    if kind == "sharded":
        return f"{path} is a sharded database, not a {wanted}"
    if kind == "array":
        return describe(path, f"a database's array file, not a {wanted}")
    if kind == "directory":
        return describe(path, f"not a vocabtree database (no {HEADER})" if wanted == "database"
                        else "a directory, not a vocabulary")
    return describe(path, "not a vocabtree file")


def read_header(root: Path) -> dict:
    """A database directory's header, checked (raises :class:`FormatError` naming the file)."""
    if kind_of(root) != "database":
        raise FormatError(not_a(root, "database"))
    hp = root / HEADER
    try:
        header = json.loads(hp.read_text())
    except (OSError, ValueError):
        raise FormatError(describe(hp, "damaged database header")) from None
    if not isinstance(header, dict) or header.get("magic") != MAGIC:
        raise FormatError(describe(hp, "not a vocabtree database header"))
    version = header.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise FormatError(describe(hp, f"database format {version} is newer than this vocabtree "
                                       f"(reads up to {FORMAT_VERSION}): upgrade vocabtree"))
    return header


def now() -> str:
    """UTC timestamp for ``added_at``."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
