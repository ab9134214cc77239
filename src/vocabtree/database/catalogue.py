"""The catalogue part: rows by id and by page, paths, hashes, where an image's file is now."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..errors import NotFound
from ..storage import ImageRow
from .core import Core


class Catalogue:
    """What the SQLite catalogue answers about the images."""

    def __init__(self, core: Core) -> None:
        self.core = core

    def row(self, image_id: int) -> ImageRow:
        """One image's catalogue row; raises :class:`NotFound`."""
        rows = self.core.st.catalog.rows([int(image_id)])
        if not rows:
            raise NotFound(f"{self.core.path}: no image with id {image_id}")
        return rows[0]

    def rows_of(self, ids: Sequence[int]) -> list[ImageRow]:
        """The catalogue rows of ``ids``, in that order, read in one query."""
        rows = {r.id: r for r in self.core.st.catalog.rows(ids)}
        missing = [int(i) for i in ids if int(i) not in rows]
        if missing:
            raise NotFound(f"{self.core.path}: no image with id {missing[0]}")
        return [rows[int(i)] for i in ids]

    def hashes(self) -> dict[str, int]:
        """sha256 -> id of every image (the content :meth:`add` recognises as already indexed)."""
        return self.core.st.catalog.hashes()

    def ids_of(self, paths: Iterable[str]) -> dict[str, list[int]]:
        """The ids of the images added under each path (a path added once has one)."""
        return self.core.st.catalog.ids_of_paths(paths)

    def locate(self, image_id: int, image_root: str | os.PathLike | None = None) -> Path:
        """Where an image's file should be now: its path as given to ``add``, resolved against
        ``image_root`` when given (also by file name), else against the directory ``add`` ran in;
        the database's own copy when it keeps the bytes (uploads)."""
        row = self.row(image_id)
        kept = self.core.st.original(row.sha256)
        if kept is not None:
            return kept
        path = Path(row.path)
        if image_root is not None:
            root = Path(image_root)
            candidates = [root / path.name] if path.is_absolute() else [root / path, root / path.name]
            return next((c for c in candidates if c.exists()), candidates[0])
        if path.is_absolute():
            return path
        cwd = self.core.st.catalog.origins([row.id]).get(row.id)
        return Path(cwd) / path if cwd else path

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        """Path (as given to add) of each id."""
        return {r.id: r.path for r in self.core.st.catalog.rows(ids)}

    def rows(self, offset: int = 0, limit: int | None = None) -> list[dict]:
        """Catalogue rows (id, path, width, height, n_features, sha256, added_at) by id."""
        return [r.public() for r in self.core.st.catalog.rows(None, offset, limit)]

    def rows_from(self, start: int, limit: int) -> list[dict]:
        """At most ``limit`` catalogue rows of ids ``start`` and up, by id (one range read)."""
        return [r.public() for r in self.core.st.catalog.rows_from(start, limit)]

    def count_below(self, image_id: int) -> int:
        """How many images have an id below ``image_id``."""
        return self.core.st.catalog.count_below(image_id)

    def entry(self, image_id: int) -> dict:
        """One image's catalogue row with its ``metadata`` (None when it has none) and whether the
        database keeps its bytes (``kept``); raises :class:`NotFound`."""
        row = self.row(image_id)
        return {**row.public(), "metadata": self.core.st.catalog.metadata([row.id]).get(row.id),
                "kept": self.core.st.original(row.sha256) is not None}
