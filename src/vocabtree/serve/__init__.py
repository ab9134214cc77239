"""The HTTP service (``vocabtree serve``, extra ``[serve]``): a JSON API and a web page over one
database, for many users at once."""

from .app import create_app
from .service import Service

__all__ = ["Service", "create_app"]
