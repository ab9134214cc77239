"""The ``vocabtree`` command line."""

from .main import main

__all__ = ["main"]
