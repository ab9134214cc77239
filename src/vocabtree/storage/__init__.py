"""Persistence: the array container, the SQLite catalogue, and the database directory's store."""

from .catalog import Catalog, ImageRow
from .store import Store, is_database

__all__ = ["Catalog", "ImageRow", "Store", "is_database"]
