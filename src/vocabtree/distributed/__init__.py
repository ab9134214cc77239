"""Work on a Dask cluster (extra ``[dask]``): extraction and quantisation of ``add`` and ``train``
on the workers, re-quantisation of ``update-vocab``, and shards each held open by an actor on a
worker (:func:`dask_database`, the Dask layout of :class:`~vocabtree.sharding.ShardedDatabase`)."""

from .actors import ActorShard, ShardActor, dask_database
from .cluster import DaskWork, connect
from .extract import dask_extract, dask_quantize, descriptors_on

__all__ = ["ActorShard", "DaskWork", "ShardActor", "connect", "dask_database", "dask_extract",
           "dask_quantize",
           "descriptors_on"]
