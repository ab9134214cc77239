"""Work on a Dask cluster (extra ``[dask]``): extraction and quantisation of ``add`` and ``train``
on the workers, re-quantisation of ``update-vocab``, and queries over shards each opened once on
a worker."""

from .cluster import DaskWork, connect
from .extract import dask_extract, dask_quantize, descriptors_on
from .query import DaskDatabase

__all__ = ["DaskDatabase", "DaskWork", "connect", "dask_extract", "dask_quantize", "descriptors_on"]
