"""The actors that hold one shard: ``count`` replicas on distinct workers when there are enough,
each a reader of the same files. Reads take them in turn; a replica whose worker is lost is
dropped (the call goes to another at once) and made again on a worker that holds none; with no
replica left the shard is opened again on any live worker, or is
:class:`~vocabtree.errors.Unavailable` until one takes it."""

from __future__ import annotations

import logging
import threading
import time
import zlib
from collections.abc import Callable
from concurrent.futures import CancelledError
from typing import Any

import numpy as np

from ..config import SHARD_OPEN_WAIT, SHARD_REOPEN_EVERY, SHARD_REOPEN_WAIT
from ..errors import Unavailable

log = logging.getLogger("vocabtree.distributed")


def lost(actor: Any, e: BaseException) -> bool:
    """Whether ``e``, raised by a call of ``actor``, means that its worker is gone (and not that
    the shard itself failed): Dask's errors of a lost worker or connection, or the call cancelled
    (the client lost its scheduler)."""
    if isinstance(e, CancelledError):
        return True
    if not isinstance(e, OSError | RuntimeError) or isinstance(e, FileNotFoundError | PermissionError):
        return False
    future = getattr(actor, "_future", None)
    return (future is not None and future.status != "finished") or "Actor was lost" in str(e) \
        or "Unable to contact" in str(e) or type(e).__name__ == "CommClosedError"


def home(actor: Any) -> str | None:
    """The address of the worker holding ``actor``."""
    return getattr(actor, "_address", None)


class Replicas:
    """The replicas of the shard at ``path`` on ``client``'s workers (``actors``: one already
    opened, such as a writer's; else ``count`` are opened now)."""

    def __init__(self, client: Any, path: str, count: int = 1, actors: list[Any] | None = None) -> None:
        self.client, self.path, self.count = client, path, max(1, int(count))
        self._lock = threading.Lock()
        #: the collection's idf, given to every replica opened later
        self.idf: np.ndarray | None = None
        #: whether a replica was opened since the last :meth:`reopened` (it may be at a newer generation)
        self._fresh = False
        self._down_since: float | None = None
        self._tried = 0.0
        self._topping = False
        self._turn = 0
        self.actors: list[Any] = list(actors or [])
        while actors is None and len(self.actors) < self.count and (not self.actors or self._worker_for()):
            self.actors.append(self._spawn(SHARD_OPEN_WAIT, "no Dask worker took it; are workers running?"))

    # ------------------------------------------------------------------ placing

    def _worker_for(self) -> str | None:
        """A live worker holding no replica of this shard (spread over the workers by the
        shard's path); None: any worker will do (there are not enough for distinct ones)."""
        if self.count == 1:
            return None
        workers = sorted(self.client.scheduler_info()["workers"])
        taken = {home(a) for a in self.actors}
        free = [w for w in workers if w not in taken]
        if not free:
            return None
        return free[zlib.crc32(self.path.encode()) % len(free)]

    def _spawn(self, wait: float, why: str = "its worker was lost and no worker took it") -> Any:
        """A new replica (with the collection's idf); :class:`Unavailable` when no worker takes
        it within ``wait`` seconds (``why`` says what happened)."""
        from .actors import ShardActor

        worker = self._worker_for()
        future = self.client.submit(ShardActor, self.path, actor=True, pure=False,
                                    workers=None if worker is None else [worker])
        try:
            actor = future.result(timeout=wait)
        except TimeoutError:
            future.cancel()
            raise Unavailable(f"{self.path}: shard unavailable ({why} within {wait:g} s)") from None
        except CancelledError:  # the client lost its scheduler while the shard was being opened
            raise Unavailable(f"{self.path}: shard unavailable ({why}; the connection to the "
                              "Dask scheduler was lost)") from None
        if self.idf is not None:
            try:
                actor.call(False, "set_idf", self.idf).result()
            except Exception as e:
                if not lost(actor, e):
                    raise
                raise Unavailable(f"{self.path}: shard unavailable (the worker it was opened on was "
                                  "lost at once)") from None
        return actor

    # ------------------------------------------------------------------ using

    def pick(self) -> Any:
        """The next replica in turn (the shard opened again first when none is left)."""
        with self._lock:
            if self.actors:
                self._turn = (self._turn + 1) % len(self.actors)
                return self.actors[self._turn]
        self._reopen()
        return self.pick()

    def failed(self, actor: Any) -> None:
        """``actor``'s worker is lost: drop it; the shard is opened again at once when it was the
        last replica (raising :class:`Unavailable` when no worker takes it), else in the
        background."""
        with self._lock:
            if actor in self.actors:
                self.actors.remove(actor)
                log.warning("%s: a replica's worker was lost (%d left)", self.path, len(self.actors))
            left = bool(self.actors)
        if left:
            self.top_up()
        else:
            self._reopen()

    def _reopen(self) -> None:
        with self._lock:
            if self.actors:
                return  # another thread did
            now = time.monotonic()
            if self._down_since is not None and now - self._tried < SHARD_REOPEN_EVERY:
                raise Unavailable(f"{self.path}: shard unavailable (its worker was lost "
                                  f"{now - self._down_since:.0f} s ago; no worker has taken it yet)")
            self._tried = now
            try:
                actor = self._spawn(SHARD_REOPEN_WAIT)
            except Unavailable:
                self._down_since = self._down_since or now
                raise
            log.warning("%s: opened again on another worker", self.path)
            self.actors, self._down_since, self._fresh = [actor], None, True

    def top_up(self) -> None:
        """Make the missing replicas again in the background, on workers that hold none (one
        try every :data:`SHARD_REOPEN_EVERY` seconds)."""
        with self._lock:
            now = time.monotonic()
            if len(self.actors) >= self.count or self._topping or now - self._tried < SHARD_REOPEN_EVERY:
                return
            if self._worker_for() is None and self.actors:
                return  # no worker free of this shard: wait for one
            self._topping, self._tried = True, now
        threading.Thread(target=self._add_one, name="vocabtree-replica", daemon=True).start()

    def _add_one(self) -> None:
        try:
            actor = self._spawn(SHARD_REOPEN_WAIT)
            with self._lock:
                self.actors.append(actor)
                self._fresh, self._down_since = True, None
            log.warning("%s: a replica made again (%d of %d)", self.path, len(self.actors), self.count)
        except Exception as e:  # tried again at the next top-up
            log.warning("%s: a replica could not be made again (%s)", self.path, e)
        finally:
            self._topping = False

    def every(self, call: Callable[[Any], Any]) -> list[Any]:
        """The results of ``call(replica)`` (an actor call's future) sent to every replica at once,
        in order; a replica found lost is dropped (the shard opened again when none is left, and
        ``call`` sent to it)."""
        actors = list(self.actors) or [self.pick()]
        sent = [_outcome(call, a) for a in actors]  # every call on its way before any is waited for
        outcomes = [_outcome(lambda f: f.result(), f) if ok else (ok, f) for ok, f in sent]
        done = []
        for actor, (ok, value) in zip(actors, outcomes, strict=True):
            if ok:
                done.append(value)
            elif lost(actor, value):
                self.failed(actor)
            else:
                raise value
        return done or [call(self.pick()).result()]

    def reopened(self) -> bool:
        """Whether a replica was opened since the last call (its generation may be newer)."""
        fresh, self._fresh = self._fresh, False
        return fresh


def _outcome(fn: Callable[[Any], Any], actor: Any) -> tuple[bool, Any]:
    try:
        return True, fn(actor)
    except Exception as e:
        return False, e
