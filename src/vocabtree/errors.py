"""The exception hierarchy: every error names the file (when there is one) and the cause."""

from __future__ import annotations


class Error(Exception):
    """Base class of every error vocabtree raises on purpose."""


class ImageError(Error):
    """An image file that cannot be read, decoded or used (no features, too large, ...)."""


class FormatError(Error):
    """A vocabulary or database file that is missing, damaged, or of an unsupported version."""


class ParameterError(Error, ValueError):
    """An argument outside its valid range."""


def describe(path: object, reason: str) -> str:
    """Return ``"<path>: <reason>"``, the one-line form of every file error."""
    return f"{path}: {reason}"
