"""What vocabtree's entry points ask of the process, in one place, and nothing at import: GNU
OpenMP's idle threads asleep, FFmpeg quiet, and the optional feature cache.

- ``OMP_WAIT_POLICY=PASSIVE`` (unless the environment sets a policy): numba's parallel kernels
  run on GNU OpenMP threads, which otherwise spin after each kernel and, on a small machine,
  take the cores from the next stage (scoring after quantisation: 18.5 ms instead of 5.9 on 2
  cores, docs/tuning.md). OpenMP reads it when numba first starts its threads.
- ``OPENCV_FFMPEG_LOGLEVEL=-8`` (AV_LOG_QUIET, unless set): FFmpeg inside OpenCV prints its own
  complaints about broken videos; vocabtree reports them in one line. Read at the first
  ``VideoCapture``.
- the feature cache (:mod:`vocabtree.features.cache`): a directory, or None (off, the default).

The CLI, the service it starts and Dask workers' tasks call :func:`from_environment` (the cache
from ``VOCABTREE_FEATURE_CACHE``). A library user calls :func:`configure` before the first
query, or leaves the libraries' own defaults.
"""

from __future__ import annotations

import os

from .features import cache

#: The environment variable naming the feature cache directory (the CLI's; empty: off).
CACHE_ENV = cache.ENV


def configure(*, quiet_threads: bool = True, quiet_ffmpeg: bool = True,
              feature_cache: str | os.PathLike | None = None) -> None:
    """Set what the environment does not already: sleeping OpenMP threads and a quiet FFmpeg
    (each when asked), and the feature cache directory (None: off)."""
    if quiet_threads:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if quiet_ffmpeg:
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cache.use(feature_cache)


def from_environment() -> None:
    """:func:`configure` as the CLI and the service run: the feature cache from
    ``VOCABTREE_FEATURE_CACHE`` (unset or empty: off)."""
    configure(feature_cache=os.environ.get(CACHE_ENV, "").strip() or None)
