"""Features of many images on all cores, in input order, with each file's sha256."""

from __future__ import annotations

import hashlib
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import FeatureConfig
from ..errors import ImageError, describe
from .decode import Upload, decode, read_bytes, source_name
from .extractors import Features, extract_gray
from .whole import WholeImage, described


@dataclass(frozen=True)
class Extracted:
    """One image's features with the sha256 of its file's bytes (features None: skipped unread),
    and their word ids when they were quantised where they were extracted (a Dask worker)."""

    features: Features | None
    sha256: str
    words: np.ndarray | None = None


def extract_one(source, config: FeatureConfig, skip: Callable[[str], bool] | None = None,
                whole: WholeImage | None = None) -> Extracted | ImageError:
    """One image's features and sha256 (features None when ``skip(sha256)``), with its whole-image
    descriptor when ``whole`` is given, or the :class:`ImageError` it gave (OpenCV's own failures
    included)."""
    try:
        data = read_bytes(source)
        sha = hashlib.sha256(data).hexdigest()
        if skip is not None and skip(sha):
            return Extracted(None, sha)
        name = source_name(source)
        gray = decode(data, name, config.max_pixels)
        return Extracted(described(extract_gray(gray, config, name), gray, whole), sha)
    except ImageError as e:
        return e
    except cv2.error as e:
        return ImageError(describe(source, f"OpenCV failed: {str(e).strip().splitlines()[-1]}"))


def extract_many(
    sources: Iterable[str | os.PathLike | bytes | Upload],
    config: FeatureConfig | None = None,
    workers: int | None = None,
    skip: Callable[[str], bool] | None = None,
    whole: WholeImage | None = None,
) -> Iterator[tuple[object, Extracted | ImageError]]:
    """Extract features of many images on all cores, yielding ``(source, result)`` in input order.

    A result is an :class:`Extracted` or the :class:`ImageError` that image raised. Images whose
    sha256 satisfies ``skip`` are hashed but not decoded (``features`` is None); ``whole``: each
    image's features carry its whole-image descriptor. OpenCV releases
    the GIL, so threads use every core without worker processes (nothing to leave behind if the
    process is killed, no fork-after-OpenCV hang).
    """
    config = config or FeatureConfig()
    workers = workers or os.cpu_count() or 1
    pending: deque = deque()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for src in sources:
            pending.append((src, pool.submit(extract_one, src, config, skip, whole)))
            if len(pending) >= 2 * workers:
                src, future = pending.popleft()
                yield src, future.result()
        while pending:
            src, future = pending.popleft()
            yield src, future.result()
