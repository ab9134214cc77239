"""Extraction on Dask workers: what ``add --dask`` and ``train --dask`` hand out.

Images are read by the workers (their paths must be visible to them), in chunks of
:data:`CHUNK`; a worker hashes, decodes, extracts and (for ``add``) quantises, and sends back the
compact result: features and word ids, never pixels. The vocabulary goes to each worker once. At
most two chunks per worker are in flight, and results come back in input order, so the
database a distributed ``add`` writes is the one a local ``add`` of the same images writes.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace

import cv2
import numpy as np

from .. import runtime
from ..config import FeatureConfig
from ..errors import ImageError
from ..features import Extracted, extract_one, read_bytes
from ..features.whole import WholeImage
from ..vocab import Vocabulary

#: Images per task: small, so that the last tasks keep every worker busy (a task costs Dask about a
#: millisecond, an image a few hundred).
CHUNK = 2


def _hash_chunk(sources: list) -> list[str | ImageError]:
    out: list[str | ImageError] = []
    for src in sources:
        try:
            out.append(hashlib.sha256(read_bytes(src)).hexdigest())
        except ImageError as e:
            out.append(e)
    return out


def _extract_chunk(sources: list, config: FeatureConfig, vocabulary: Vocabulary | None,
                   beam: int, whole: bool = False) -> list[Extracted | ImageError]:
    # a worker's threads are its share of the cores: OpenCV's own pool would oversubscribe them
    cv2.setNumThreads(1)
    runtime.from_environment()  # a worker process's entry: as the CLI that started it
    described = vocabulary.whole if whole and vocabulary is not None else None
    out = [extract_one(src, config, None, described) for src in sources]
    if vocabulary is None:
        return out
    return [r if isinstance(r, ImageError) or r.features is None else
            replace(r, words=vocabulary.quantize(r.features.descriptors, beam)) for r in out]


def _window(client) -> int:
    """Chunks in flight: four a worker."""
    return 4 * max(len(client.scheduler_info()["workers"]), 1)


def _in_order(client, chunks: list[list], fn, window: int, **kwargs) -> Iterator[list]:
    """``fn(chunk, **kwargs)`` on the workers for each chunk, results in order, ``window`` in flight."""
    pending: deque = deque()
    for chunk in chunks:
        pending.append(client.submit(fn, chunk, pure=False, **kwargs))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def dask_extract(client, vocabulary: Vocabulary, beam: int) -> Callable:
    """An ``extract`` for :meth:`Database.add`: hashes on the workers first (content already
    indexed is never decoded), then features and word ids of the rest."""
    voc = client.scatter(vocabulary, broadcast=True, hash=False)
    window = _window(client)

    def extract(sources: Iterable, config: FeatureConfig, workers: int | None,
                skip: Callable[[str], bool] | None, whole: WholeImage | None = None
                ) -> Iterator[tuple[object, Extracted | ImageError]]:
        sources = list(sources)
        chunks = [sources[i: i + CHUNK] for i in range(0, len(sources), CHUNK)]
        hashes = [h for part in _in_order(client, chunks, _hash_chunk, window) for h in part]
        todo = [i for i, h in enumerate(hashes) if isinstance(h, str) and not (skip and skip(h))]
        todo_chunks = [todo[i: i + CHUNK] for i in range(0, len(todo), CHUNK)]
        done = _in_order(client, [[sources[i] for i in c] for c in todo_chunks], _extract_chunk, window,
                         config=config, vocabulary=voc, beam=beam, whole=whole is not None)
        wanted, queue = set(todo), deque(todo_chunks)
        ready: dict[int, Extracted | ImageError] = {}
        for i, (src, h) in enumerate(zip(sources, hashes, strict=True)):
            if isinstance(h, ImageError):
                yield src, h
            elif i not in wanted:
                yield src, Extracted(None, h)  # already indexed: hashed, never decoded
            else:
                while i not in ready:
                    ready.update(zip(queue.popleft(), next(done), strict=True))
                yield src, ready.pop(i)

    return extract


def _quantize_chunk(descriptors: list[np.ndarray], vocabulary: Vocabulary, beam: int) -> list[np.ndarray]:
    return [vocabulary.quantize(d, beam) for d in descriptors]


def dask_quantize(client, vocabulary: Vocabulary, beam: int) -> Callable:
    """A ``quantize`` for :meth:`Database.update_vocabulary`: word ids of descriptor arrays,
    computed on the workers (the vocabulary sent once), in input order."""
    voc = client.scatter(vocabulary, broadcast=True, hash=False)
    window = _window(client)

    def quantize(descriptors: list[np.ndarray]) -> list[np.ndarray]:
        chunks = [descriptors[i: i + 8] for i in range(0, len(descriptors), 8)]
        return [w for part in _in_order(client, chunks, _quantize_chunk, window, vocabulary=voc, beam=beam)
                for w in part]

    return quantize


def descriptors_on(client, images: list, config: FeatureConfig,
                   skipped: list[str] | None = None) -> Iterator[np.ndarray]:
    """Descriptor arrays of ``images`` extracted on the workers, in input order (for
    :meth:`Vocabulary.train`: the same sample, hence the same tree, as a local run); bad images
    are skipped, their one-line reasons appended to ``skipped``."""
    chunks = [images[i: i + CHUNK] for i in range(0, len(images), CHUNK)]
    window = _window(client)
    for part in _in_order(client, chunks, _extract_chunk, window, config=config, vocabulary=None, beam=1):
        for res in part:
            if isinstance(res, ImageError):
                if skipped is not None:
                    skipped.append(str(res))
            else:
                yield res.features.descriptors
