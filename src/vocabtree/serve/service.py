"""What ``vocabtree serve`` does, without HTTP: queries on a shared reader, writes one at a time.

One database of any layout (:func:`vocabtree.open_database`: plain, sharded, or with its shards held
by actors on a Dask cluster) is opened for reading and kept; before each request it picks up what
any process committed since (:meth:`Database.refresh`, one SQLite read a shard), so a ``vocabtree
add`` run from cron shows up at once, and readers always see the last committed generation. A
write extracts its uploads' features first, then takes a writer lock only while it commits
(:meth:`Database.writer`, sharing the loaded vocabulary; a sharded database locks only the shard it
writes to: uploads go to the least filled one, a delete to the one holding the id), after the
service's own write lock: one writer inside the server at a time, and none while another process
writes beyond ``write_wait`` seconds (:class:`~vocabtree.Busy`).
At most ``workers`` queries compute at once; extraction, the match kernel and OpenCV's model
fitting release the GIL, so threads use every core.
"""

from __future__ import annotations

import hmac
import logging
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..config import PAGE_MAX, ListConfig, QueryConfig, ServeConfig
from ..database import Hit, Index, reranked
from ..errors import Busy, ImageError, NotFound
from ..features import Features, Upload, decode, extract_many, extractor
from ..features.decode import read_bytes
from ..features.views import gray_views
from ..layouts import open_database
from .pictures import cached_jpeg, media_type

log = logging.getLogger(__name__)

#: Longer side of the views the page draws inlier lines on.
VIEW_SIDE = 1024
#: Decimals of the pixel coordinates in answers.
COORD_DECIMALS = 1


class Service:
    """The state of one server over one database directory."""

    def __init__(self, path: str | os.PathLike, config: ServeConfig | None = None,
                 api_key: str | None = None, dask: Any = None) -> None:
        """``dask``: a client or address whose workers hold the shards (see :func:`open_database`)."""
        self.config = config or ServeConfig()
        self.db: Index = open_database(path, dask=dask, replicas=self.config.replicas)
        self.api_key = api_key or None
        self._refresh_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._compute = threading.BoundedSemaphore(self.config.workers or os.cpu_count() or 1)
        self._thumbnails = Path(self.db.path) / "thumbnails"
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled kernels from numba's disk cache before the first query: a whole
        query (scoring, embedding, verification, expansion) of the first image's stored
        features. Without it the first query paid 0.1-0.9 s of loading in its stages."""
        db, voc = self.db, self.db.vocabulary
        rows = db.rows(0, 1)
        kp = db.keypoints(rows[0]["id"]) if rows else {}
        if "desc" in kp:
            desc = extractor(voc.feature.kind).restored(kp["desc"])
        elif "code" in kp:  # a compact store: stand-in descriptors at the stored keypoints
            desc = np.zeros((len(kp["xy"]), voc.centres.shape[1]), np.float32)
        else:  # an empty database (or one without stored descriptors)
            one = np.zeros((1, voc.centres.shape[1]), voc.centres.dtype)
            db.scores(voc.quantize(one, db.config.beam))
            return
        db.query(Features(kp["xy"], kp["size"], kp["angle"], desc, rows[0]["width"], rows[0]["height"]),
                 QueryConfig())

    def close(self) -> None:
        self.db.close()

    @property
    def writable(self) -> bool:
        """Whether writes are possible at all (a key was configured)."""
        return self.api_key is not None

    def key_matches(self, given: str | None) -> bool:
        """Whether ``given`` is the configured key (compared in constant time)."""
        return self.api_key is not None and given is not None and hmac.compare_digest(
            given.encode(), self.api_key.encode())

    def public(self, message: str) -> str:
        """An error message fit for any client: the server's own folders replaced by the
        database's name (the paths stay in the server's log)."""
        root = Path(self.db.path)
        for folder in sorted({str(root.resolve().parent), str(root.parent)}, key=len, reverse=True):
            if folder not in ("", "."):
                message = message.replace(folder + os.sep, "")
        return message

    def current(self) -> Index:
        """The reader, at the last committed generation."""
        with self._refresh_lock:
            self.db.refresh()
        return self.db

    # ------------------------------------------------------------------ reading

    def info(self) -> dict:
        """``vocabtree info``'s fields, and whether this server accepts writes."""
        return {**self.current().info(), "writable": self.writable}

    def query(self, data: bytes, name: str, config: QueryConfig) -> dict:
        """``query --json``'s object for one image, each result with its size and pictures, and
        with verification its ``matches`` (inlier coordinates, query then result) and ``polygon``
        (the query's corners in the result through a verified homography); ``timing_ms`` per stage."""
        db = self.current()
        timings: dict[str, float] = {}
        start = time.perf_counter()
        with self._compute:
            timings["wait"] = _ms(start)
            t = time.perf_counter()
            gray = decode(data, name, db.vocabulary.feature.max_pixels)
            timings["decode"] = _ms(t)
            t = time.perf_counter()
            feats = gray_views(gray, db.vocabulary.feature, config.affine_views if config.verify else 0,
                               db.whole if config.whole != "off" else None, name)
            timings["extract"] = _ms(t)
            hits = db.query(feats, config, timings=timings)
        results = []
        for h, why in zip(hits, reranked(hits), strict=True):
            try:
                results.append({**self._result(db, h, feats, config.verify), "reranked": why})
            except NotFound:
                continue  # removed (by another request) since the query scored it
        timings["total"] = _ms(start)
        return {"query": name, "width": feats.width, "height": feats.height, "features": len(feats),
                "results": results, "timing_ms": timings}

    def _result(self, db: Index, h: Hit, feats, verify: bool) -> dict:
        entry = db.entry(h.id)
        out = {**h.to_json(verify), "width": entry["width"], "height": entry["height"],
               "thumbnail": f"/api/images/{h.id}/thumbnail", "view": f"/api/images/{h.id}/view"}
        if verify:
            v = h.verification
            out["polygon"] = None
            out["matches"] = []
            if v is not None and len(v.pairs):
                theirs = db.keypoints(h.id)["xy"][v.pairs[:, 1]]
                both = np.c_[v.query_points(feats.xy), theirs]
                out["matches"] = np.round(both.astype(np.float64), COORD_DECIMALS).tolist()
            if v is not None and v.verified and v.model == "homography" and v.matrix is not None:
                out["polygon"] = _corners_through(v.matrix, feats.width, feats.height)
        return out

    def images(self, page: ListConfig) -> dict:
        """A page of the catalogue (at most :data:`~vocabtree.config.PAGE_MAX` images), and the total."""
        db = self.current()
        limit = self.config.page_size if page.limit is None else min(page.limit, PAGE_MAX)
        rows = [db.entry(r["id"]) for r in db.rows(page.offset, limit)]
        return {"images": rows, "total": len(db), "offset": page.offset, "limit": limit}

    def image(self, image_id: int) -> dict:
        """One image's catalogue row with metadata (raises :class:`NotFound`)."""
        return self.current().entry(image_id)

    def original(self, image_id: int) -> tuple[bytes, str]:
        """An image's bytes (the kept upload, or its file where ``add`` found it) and media type."""
        data = self._bytes(self.current(), image_id)
        return data, media_type(data)

    def picture(self, image_id: int, side: int | None = None) -> bytes:
        """A JPEG of an image, longer side at most ``side`` (default: the thumbnail side), made once."""
        db = self.current()
        entry = db.entry(image_id)
        side = side or self.config.thumbnail_side
        return cached_jpeg(self._thumbnails, entry["sha256"], side, lambda: self._bytes(db, image_id),
                           entry["path"])

    @staticmethod
    def _bytes(db: Index, image_id: int) -> bytes:
        path = db.locate(image_id)
        try:
            return read_bytes(path)
        except ImageError:
            log.warning("image %d: its file %s is not available", image_id, path)
            raise NotFound(f"image {image_id}: its file is not available to this server") from None

    # ------------------------------------------------------------------ writing

    def add(self, uploads: list[Upload]) -> dict:
        """Index uploads (their bytes and metadata are kept): ``{"ids", "skipped", "duplicates",
        "timing_ms"}``, where ``timing_ms`` has ``extract`` (before any lock) and ``locked`` (the
        commit, under the writer lock). When none could be added or found, the first upload's
        error is raised instead."""
        db = self.current()
        start = time.perf_counter()
        voc, beam = db.vocabulary, db.config.beam
        with self._compute:  # the features and words first, as a query's: no lock held meanwhile
            results = [(src, res if isinstance(res, ImageError) or res.features is None else
                        replace(res, words=voc.quantize(res.features.descriptors, beam)))
                       for src, res in extract_many(uploads, voc.feature, self.config.workers, None,
                                                    db.whole)]
        timings = {"extract": _ms(start)}
        with self._writing() as w:
            locked = time.perf_counter()
            report = w.add(uploads, show_progress=False, extract=lambda *_: iter(results))
            timings["locked"] = _ms(locked)
        self.current()
        if report.errors and not report.ids and not report.duplicates:
            raise report.errors[0]
        return {"ids": report.ids,
                "skipped": [{"name": n, "error": r, "code": e.code}
                            for (n, r), e in zip(report.skipped, report.errors, strict=True)],
                "duplicates": [{"name": n, "id": i} for n, i in report.duplicates],
                "timing_ms": timings}

    def remove(self, image_id: int) -> dict:
        """Remove one image (raises :class:`NotFound`)."""
        with self._writing() as w:
            w.remove([image_id])
        return {"removed": [image_id], "images": len(self.current())}

    @contextmanager
    def _writing(self) -> Iterator[Index]:
        """The writable twin, under the service's write lock; the writer lock is held only inside."""
        wait = self.config.write_wait
        if not self._write_lock.acquire(timeout=wait):
            raise Busy(f"{self.db.path}: another upload is being written (waited {wait:g} s)")
        try:
            with self.db.writer(wait=wait) as writer:
                yield writer
        finally:
            self._write_lock.release()


def _ms(since: float) -> float:
    return round((time.perf_counter() - since) * 1000, 2)


def _corners_through(h: np.ndarray, width: int, height: int) -> list[list[float]]:
    """The query image's corners (pixel-edge coordinates) mapped by homography ``h``."""
    c = np.array([[-0.5, -0.5, 1], [width - 0.5, -0.5, 1], [width - 0.5, height - 0.5, 1],
                  [-0.5, height - 0.5, 1]])
    m = c @ np.asarray(h, np.float64).T
    w = np.where(np.abs(m[:, 2:3]) < 1e-12, 1e-12, m[:, 2:3])
    return np.round(m[:, :2] / w, COORD_DECIMALS).tolist()
