"""The exception hierarchy: every error names the file (when there is one) and the cause.

Each class has a stable ``code``: the command line maps it to an exit status, the service to an
HTTP status. The library raises *or* logs, never both.
"""

from __future__ import annotations


class Error(Exception):
    """Base class of every error vocabtree raises on purpose."""

    code = "error"


class ImageError(Error):
    """An image file that cannot be read, decoded or used (no features, too large, ...)."""

    code = "image"


class NotAnImage(ImageError):
    """Bytes in no image format vocabtree reads."""

    code = "not_image"


class TooLarge(ImageError):
    """An image over the pixel limit, or an upload over the size limit."""

    code = "too_large"


class FormatError(Error):
    """A vocabulary or database file that is missing, damaged, or of an unsupported version."""

    code = "format"


class ParameterError(Error, ValueError):
    """An argument outside its valid range."""

    code = "parameter"


class NotFound(Error, LookupError):
    """An image id or path that the database does not hold."""

    code = "not_found"


class Busy(Error):
    """Another process holds the database's writer lock."""

    code = "busy"


class Unavailable(Error):
    """A shard that cannot answer now: the worker holding it was lost and no worker is there
    to open it again (the service answers 503 with ``Retry-After``)."""

    code = "unavailable"


class ReadOnly(Error):
    """A change asked of a database opened for reading (or closed)."""

    code = "read_only"


def describe(path: object, reason: str) -> str:
    """Return ``"<path>: <reason>"``, the one-line form of every file error."""
    return f"{path}: {reason}"
