"""Catalogue reads: rows by id and by page, paths, hashes, where an image's file is now."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..errors import NotFound
from ..storage import ImageRow
from .core import DatabaseCore


class Catalogue(DatabaseCore):
    """What the SQLite catalogue answers about the images."""

    def _row(self, image_id: int) -> ImageRow:
        rows = self._st.catalog.rows([int(image_id)])
        if not rows:
            raise NotFound(f"{self.path}: no image with id {image_id}")
        return rows[0]

    def _rows(self, ids: Sequence[int]) -> list[ImageRow]:
        """The catalogue rows of ``ids``, in that order, read in one query."""
        rows = {r.id: r for r in self._st.catalog.rows(ids)}
        missing = [int(i) for i in ids if int(i) not in rows]
        if missing:
            raise NotFound(f"{self.path}: no image with id {missing[0]}")
        return [rows[int(i)] for i in ids]

    def hashes(self) -> dict[str, int]:
        """sha256 -> id of every image (the content :meth:`add` recognises as already indexed)."""
        return self._st.catalog.hashes()

    def ids_of(self, paths: Iterable[str]) -> dict[str, list[int]]:
        """The ids of the images added under each path (a path added once has one)."""
        return self._st.catalog.ids_of_paths(paths)

    def locate(self, image_id: int, image_root: str | os.PathLike | None = None) -> Path:
        """Where an image's file should be now: its path as given to ``add``, resolved against
        ``image_root`` when given (also by file name), else against the directory ``add`` ran in;
        the database's own copy when it keeps the bytes (uploads)."""
        row = self._row(image_id)
        kept = self._st.original(row.sha256)
        if kept is not None:
            return kept
        path = Path(row.path)
        if image_root is not None:
            root = Path(image_root)
            candidates = [root / path.name] if path.is_absolute() else [root / path, root / path.name]
            return next((c for c in candidates if c.exists()), candidates[0])
        if path.is_absolute():
            return path
        cwd = self._st.catalog.origins([row.id]).get(row.id)
        return Path(cwd) / path if cwd else path

    def paths(self, ids: Sequence[int]) -> dict[int, str]:
        """Path (as given to add) of each id."""
        return {r.id: r.path for r in self._st.catalog.rows(ids)}

    def rows(self, offset: int = 0, limit: int | None = None) -> list[dict]:
        """Catalogue rows (id, path, width, height, n_features, sha256, added_at) by id."""
        return [r.public() for r in self._st.catalog.rows(None, offset, limit)]

    def rows_from(self, start: int, limit: int) -> list[dict]:
        """At most ``limit`` catalogue rows of ids ``start`` and up, by id (one range read)."""
        return [r.public() for r in self._st.catalog.rows_from(start, limit)]

    def count_below(self, image_id: int) -> int:
        """How many images have an id below ``image_id``."""
        return self._st.catalog.count_below(image_id)

    def entry(self, image_id: int) -> dict:
        """One image's catalogue row with its ``metadata`` (None when it has none) and whether the
        database keeps its bytes (``kept``); raises :class:`NotFound`."""
        row = self._row(image_id)
        return {**row.public(), "metadata": self._st.catalog.metadata([row.id]).get(row.id),
                "kept": self._st.original(row.sha256) is not None}
