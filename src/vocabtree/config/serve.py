"""The service and the cluster: :class:`ServeConfig`, the catalogue's pages (:class:`ListConfig`)
and their bounds."""

from __future__ import annotations

from dataclasses import dataclass

from .rules import INT64_MAX, checked_fields, rule

#: Most images in one page of the service's catalogue.
PAGE_MAX = 1000


#: How deeply an upload's metadata may nest (JSON objects and arrays): deeper is refused (400).
METADATA_DEPTH = 32


#: Most worker processes of ``--dask local:N`` per core (each holds a vocabulary and its own
#: Python; past this a laptop only swaps: start a scheduler and workers for more).
DASK_LOCAL_PER_CORE = 4
#: Seconds opening a shard on a Dask cluster waits for a worker to take it.
SHARD_OPEN_WAIT = 60.0
#: Seconds a shard whose worker was lost waits for a worker to open it on again (a call in
#: flight is then retried once); past it the shard is unavailable (503) until the next try.
SHARD_REOPEN_WAIT = 3.0
#: Seconds between two tries to reopen an unavailable shard (calls in between fail at once).
SHARD_REOPEN_EVERY = 2.0
#: Seconds a call from this process to a Dask worker keeps trying to connect (Dask's
#: ``distributed.comm.timeouts.connect``, 30 s by default, retries a refused connection until it
#: passes): the first call to a lost worker's replica fails over after this, not after 30 s.
WORKER_CONNECT_WAIT = 3.0


@dataclass(frozen=True)
class ServeConfig:
    """The HTTP service (``vocabtree serve``).

    host, port: where it listens (loopback by default). max_upload_mb: largest request body; larger
    ones get 413 before they are read. write_wait: seconds a write waits for the writer lock
    (another process adding, or another upload) before it gets 503. retry_after: the seconds a 503
    asks the client to wait. thumbnail_side: longer side of thumbnails (made once per image).
    workers: queries computed at once (None: one per core); more wait their turn, so that each
    is answered as fast as the cores allow. page_size: images per page of ``GET /api/images``
    when no limit is given (the largest limit is 1000). replicas: with a Dask cluster, the actors
    held of each shard, on distinct workers while there are enough (reads spread over them; a
    lost one fails over to another and is made again).
    """

    host: str = "127.0.0.1"
    port: int = rule(8000, 0, 65535)
    max_upload_mb: float = rule(20.0, 0.001, 1_000_000)
    write_wait: float = rule(2.0, 0)
    retry_after: int = rule(5, 1, 86_400)
    thumbnail_side: int = rule(256, 16, 4096)
    workers: int | None = rule(None, 1, 4096)
    page_size: int = rule(100, 1, PAGE_MAX)
    replicas: int = rule(1, 1, 64)

    def __post_init__(self) -> None:
        checked_fields(self)


@dataclass(frozen=True)
class ListConfig:
    """A page of a database's catalogue, by id (``vocabtree list``, ``GET /api/images``).
    offset: images skipped; limit: images listed at most (None: all; the service caps it at
    :data:`PAGE_MAX`)."""

    offset: int = rule(0, 0, INT64_MAX)
    limit: int | None = rule(None, 1, INT64_MAX)

    def __post_init__(self) -> None:
        checked_fields(self)

