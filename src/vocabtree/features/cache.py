"""An optional on-disk cache of extracted features, for runs that extract the same images again.

Tuning means many runs over one image set (``evaluate`` with other trees, ``train`` then ``add``
of the same images, ``loops`` with other thresholds); extraction is most of their time. With the
environment variable ``VOCABTREE_FEATURE_CACHE=DIR``, features are kept in ``DIR``, one file per
image and setting, keyed by the sha256 of the decoded gray pixels, the feature settings, the
detector's starting threshold and the OpenCV version: a hit returns exactly what extraction
returned. The dense SIFT grid of the whole-image descriptor is kept the same way. Off by
default; :func:`use` (called by :func:`vocabtree.runtime.configure`, which the CLI calls from the
environment) switches it on. A damaged cache file is a miss.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path

import cv2
import numpy as np

from ..config import FeatureConfig

#: The environment variable the CLI reads the cache directory from.
ENV = "VOCABTREE_FEATURE_CACHE"
#: Bumped when what extraction returns changes for the same settings.
CACHE_VERSION = 2

_directory: Path | None = None


def use(directory: str | os.PathLike | None) -> None:
    """Cache features in ``directory`` from now on (None: caching off)."""
    global _directory
    _directory = Path(directory) if directory else None


def cache_dir() -> Path | None:
    """The cache directory in use, or None (caching off)."""
    return _directory


def cache_key(gray: np.ndarray, config: FeatureConfig, start: float | None) -> str:
    """The hex digest naming the features of ``gray`` under ``config`` (and ladder ``start``)."""
    return settings_key(gray, {"config": config.to_dict(), "start": start})


def settings_key(gray: np.ndarray, settings: dict) -> str:
    """The hex digest naming what ``gray`` gives under ``settings`` (JSON values), with the
    OpenCV version, the cache's version and the image's shape."""
    h = hashlib.sha256()
    named = {**settings, "opencv": cv2.__version__, "version": CACHE_VERSION, "shape": list(gray.shape)}
    h.update(json.dumps(named, sort_keys=True).encode())
    h.update(np.ascontiguousarray(gray).data)
    return h.hexdigest()


#: One reader at a time: NumPy parses each array's header with ``ast.literal_eval``, and CPython
#: 3.11's AST construction is not thread-safe (gh-106905: a spurious "AST constructor recursion
#: depth mismatch" SystemError, seen once in four suite runs with extraction threads reading).
_READING = threading.Lock()


def load(root: Path, key: str, names: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """The arrays ``names`` cached under ``key``, or None (missing or unreadable)."""
    try:
        with _READING, np.load(root / key[:2] / f"{key}.npz") as a:
            return {n: a[n] for n in names}
    except (OSError, KeyError, ValueError, EOFError):
        return None


def store(root: Path, key: str, arrays: dict[str, object]) -> None:
    """Keep ``arrays`` under ``key`` (written to a temporary name, then renamed: readers never
    see a partial file). A cache that cannot be written is skipped silently: it only saves time."""
    path = root / key[:2] / f"{key}.npz"
    tmp = path.with_name(f".{key}.{os.getpid()}.{os.urandom(4).hex()}.npz")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(tmp, allow_pickle=False, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
