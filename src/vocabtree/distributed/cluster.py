"""Where distributed work runs: ``local`` (a LocalCluster of one worker process per core),
``local:N`` (N worker processes) or the address of a running scheduler (``tcp://host:port``)."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

from ..config import DASK_LOCAL_PER_CORE, WORKER_CONNECT_WAIT, FeatureConfig
from ..database import Index
from ..errors import Error, ParameterError
from ..vocab import Vocabulary
from .actors import dask_database
from .extract import dask_extract, descriptors_on


class DaskWork:
    """What :func:`vocabtree.eval.run` hands to a cluster: the training sample's extraction, the
    database images' extraction and quantisation, and the queries (shards held by workers)."""

    def __init__(self, client) -> None:
        self.client = client

    def descriptors(self, images: list, feature: FeatureConfig) -> Iterator[np.ndarray]:
        """The sample's descriptor arrays, extracted on the workers."""
        return descriptors_on(self.client, images, feature)

    def extract(self, vocabulary: Vocabulary, beam: int) -> Callable:
        """Extraction and quantisation on the workers, for :meth:`Database.add`."""
        return dask_extract(self.client, vocabulary, beam)

    def open(self, path: str | os.PathLike) -> Index:
        """The database at ``path`` with its shards held by the workers."""
        return dask_database(path, self.client)


#: Dask's settings while a client is held: calls to a lost worker fail over after
#: :data:`~vocabtree.config.WORKER_CONNECT_WAIT` seconds.
FAILOVER = {"distributed.comm.timeouts.connect": f"{WORKER_CONNECT_WAIT}s"}
#: Seconds to wait for a scheduler given by address.
CONNECT_TIMEOUT = 30
#: Dask's nannies start workers with this variable set (to hand freed memory back to the system
#: early). Set at all, it also turns off glibc's adaptive mmap threshold, so every large
#: allocation (a decoded image, a SIFT pyramid) is mapped, faulted in and unmapped again: image
#: extraction ran 30 % slower in such workers (0.17 s an image against 0.23 s on 2 workers).
#: A local cluster's workers are started without it.
SLOW_MALLOC_SETTING = "MALLOC_TRIM_THRESHOLD_"


def local_workers(address: str) -> int:
    """The worker processes ``local`` (one a core) or ``local:N`` asks for (0: not a local
    cluster); refuses N below 1 or above :data:`~vocabtree.config.DASK_LOCAL_PER_CORE` a core."""
    if not (address == "local" or address.startswith("local:")):
        return 0
    cores = os.cpu_count() or 1
    n = address.partition(":")[2]
    if n and not (n.isdigit() and int(n) >= 1):
        raise ParameterError(f"--dask {address}: give local or local:N with N >= 1 workers")
    if n and int(n) > DASK_LOCAL_PER_CORE * cores:
        raise ParameterError(f"--dask {address}: at most {DASK_LOCAL_PER_CORE * cores} local workers on "
                             f"{cores} cores; for more, start a scheduler and workers and give its address")
    return int(n) if n else cores


@contextmanager
def connect(address: str) -> Iterator:
    """A ``dask.distributed.Client`` for ``address``; a local cluster is started and stopped with
    it (its worker processes end with the block), on 127.0.0.1 only. Inside the block, calls to a
    worker stop trying to connect after :data:`~vocabtree.config.WORKER_CONNECT_WAIT` seconds."""
    workers = local_workers(address)
    try:
        import dask
        from dask.distributed import Client, LocalCluster
    except ImportError as e:
        raise Error(f"--dask needs the [dask] extra ({e.name} is missing): pip install 'vocabtree[dask]'") \
            from None
    if workers:
        if sys.modules.get("__mp_main__", sys.modules["__main__"]) is not sys.modules["__main__"]:
            raise SystemExit(1)  # a worker process running the script again: the parent says why
        environ = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
                   if k != SLOW_MALLOC_SETTING}
        nanny = logging.getLogger("distributed.nanny")
        level, nanny.level = nanny.level, logging.CRITICAL  # its start failures: one line below
        try:
            with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                       silence_logs=logging.ERROR)
        except RuntimeError as e:
            raise Error(f"--dask {address}: Dask's worker processes failed to start ({e}); a script that "
                        "starts a local cluster keeps its work under if __name__ == '__main__': (each "
                        "worker imports the script again; docs/distributed.md)") from None
        finally:
            nanny.setLevel(level)
        client = Client(cluster)
        try:
            with dask.config.set(FAILOVER):
                yield client
        finally:
            client.close()
            cluster.close()
        return
    if "://" not in address:
        raise ParameterError(f"--dask {address}: give local, local:N or a scheduler address tcp://host:port")
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT)
    except OSError as e:
        raise Error(f"--dask {address}: cannot reach the scheduler ({e})") from None
    try:
        with dask.config.set(FAILOVER):
            yield client
    finally:
        client.close()
