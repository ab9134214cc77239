"""COLMAP databases (``database.db``, SQLite): features in, verified matches out.

Read: ``images (image_id, name, camera_id)``, ``cameras (width, height)``, ``keypoints`` (float32
rows of x, y and either nothing, scale and orientation, or the affine shape a11 a12 a21 a22)
and ``descriptors`` (uint8 SIFT rows of 128). COLMAP's default descriptor is RootSIFT scaled by
512 into bytes; it becomes vocabtree's ``rootsift`` (divided by 512) or, for a ``sift``
vocabulary, SIFT again (squared, L2-normalised, times 512). Keypoints keep COLMAP's pixel
convention (the centre of the first pixel at 0.5, 0.5), so matrices written back are COLMAP's.

Written: ``matches`` and ``two_view_geometries`` of each verified pair, keyed by COLMAP's
``pair_id = 2147483647 * id1 + id2`` (``id1 < id2``; columns and matrices swapped to match): the
inlier matches, the configuration (3 "uncalibrated" for a fundamental matrix, 6 "planar or
panoramic" for a homography) and F or H as row-major float64 blobs.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import FEATURES
from ..errors import FormatError, ParameterError, describe
from ..features import Features
from ..progress import progress

MAX_IMAGE_ID = 2147483647
#: COLMAP's TwoViewGeometry configurations written here.
UNCALIBRATED, PLANAR_OR_PANORAMIC = 3, 6
#: The feature kinds a COLMAP database's SIFT bytes convert to.
KINDS = tuple(k for k, f in FEATURES.items() if f.sift)


@dataclass
class ColmapImage:
    """One image of a COLMAP database: its id there, its name, its features, their digest."""

    image_id: int
    name: str
    features: Features
    sha256: str


def connect(path: str | os.PathLike, writable: bool = False) -> sqlite3.Connection:
    """An SQLite connection to a COLMAP database, refused with one line when it is not one."""
    p = Path(path)
    if not p.is_file():
        raise FormatError(describe(path, "no such COLMAP database"))
    try:
        con = sqlite3.connect(f"file:{p}?mode={'rw' if writable else 'ro'}", uri=True, timeout=30)
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as e:
        raise FormatError(describe(path, f"not an SQLite database ({e})")) from None
    missing = {"images", "cameras", "keypoints", "descriptors"} - tables
    if missing:
        con.close()
        raise FormatError(describe(path, f"not a COLMAP database (no {', '.join(sorted(missing))} table)"))
    return con


def check_kind(kind: str) -> None:
    """Refuse a feature kind that COLMAP's SIFT cannot become."""
    if kind not in KINDS:
        raise ParameterError(f"a COLMAP database holds SIFT; a vocabulary of {kind} features cannot index it "
                             f"(use {' or '.join(KINDS)})")


def descriptors_as(raw: np.ndarray, kind: str) -> np.ndarray:
    """COLMAP's uint8 RootSIFT rows as vocabtree ``rootsift`` or ``sift`` descriptors (float32)."""
    check_kind(kind)
    r = raw.astype(np.float32) / 512.0
    if kind == "rootsift":
        return np.ascontiguousarray(r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-7))
    p = r * r  # sift
    p = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-7)
    return np.ascontiguousarray(np.minimum(np.rint(512.0 * p), 255.0).astype(np.float32))


def _shape(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(size as a diameter in pixels, angle in degrees) of COLMAP keypoint rows."""
    if kp.shape[1] == 4:
        return 2.0 * kp[:, 2], np.degrees(kp[:, 3]) % 360.0
    if kp.shape[1] == 6:
        a11, a12, a21, a22 = kp[:, 2], kp[:, 3], kp[:, 4], kp[:, 5]
        scale = 0.5 * (np.hypot(a11, a21) + np.hypot(a12, a22))
        return 2.0 * scale, np.degrees(np.arctan2(a21, a11)) % 360.0
    return np.full(len(kp), 2.0, np.float32), np.zeros(len(kp), np.float32)


def images(path: str | os.PathLike, kind: str = "rootsift") -> Iterator[ColmapImage]:
    """Every image of the COLMAP database with features, in image id order, one at a time."""
    con = connect(path)
    try:
        rows = con.execute("SELECT i.image_id, i.name, c.width, c.height FROM images i "
                           "JOIN cameras c ON c.camera_id = i.camera_id ORDER BY i.image_id").fetchall()
        for image_id, name, width, height in rows:
            k, d = (con.execute(f"SELECT rows, cols, data FROM {table} WHERE image_id = ?",
                                (image_id,)).fetchone() for table in ("keypoints", "descriptors"))
            if not k or not d or not k[0] or not d[0]:
                continue
            kp = _blob(path, k, np.float32, f"keypoints of image {image_id}")
            raw = _blob(path, d, np.uint8, f"descriptors of image {image_id}")
            if len(kp) != len(raw) or kp.shape[1] not in (2, 4, 6) or raw.shape[1] != 128:
                raise FormatError(describe(path, f"image {image_id} ({name}): {len(kp)} keypoints of "
                                           f"{kp.shape[1]} values, {len(raw)} descriptors of {raw.shape[1]} "
                                           "(want 2, 4 or 6 values and 128 bytes)"))
            size, angle = _shape(kp)
            feats = Features(np.ascontiguousarray(kp[:, :2]), size.astype(np.float32),
                             angle.astype(np.float32), descriptors_as(raw, kind), int(width), int(height))
            digest = hashlib.sha256(b"colmap:" + k[2] + d[2]).hexdigest()
            yield ColmapImage(int(image_id), str(name), feats, digest)
    finally:
        con.close()


def _blob(path, row: tuple, dtype, what: str) -> np.ndarray:
    rows, cols, data = row
    a = np.frombuffer(data or b"", dtype=dtype)
    if a.size != rows * cols:
        raise FormatError(describe(path, f"{what}: {a.size} values for {rows} x {cols}"))
    return a.reshape(rows, cols)


def image_ids(path: str | os.PathLike) -> dict[str, int]:
    """COLMAP image id of each image name."""
    con = connect(path)
    try:
        return {name: int(i) for i, name in con.execute("SELECT image_id, name FROM images")}
    finally:
        con.close()


def pair_id(a: int, b: int) -> int:
    """COLMAP's key of the unordered pair of images ``a`` and ``b``."""
    a, b = min(a, b), max(a, b)
    return MAX_IMAGE_ID * a + b


@dataclass
class TwoView:
    """Verified matches of image ``a`` (query) with image ``b``: (index in a, index in b) rows,
    the model (``"homography"`` or ``"fundamental"``) and its matrix, from a's pixels to b's."""

    a: int
    b: int
    matches: np.ndarray
    model: str
    matrix: np.ndarray


def write_two_view(path: str | os.PathLike, pairs: list[TwoView]) -> int:
    """Write (replace) the matches and two-view geometries of ``pairs`` in one transaction;
    returns the number written."""
    con = connect(path, writable=True)
    try:
        columns = {r[1] for r in con.execute("PRAGMA table_info(two_view_geometries)")}
        if not columns or not {r[1] for r in con.execute("PRAGMA table_info(matches)")}:
            raise FormatError(describe(path, "no matches / two_view_geometries tables to write"))
        with con:
            for tv in pairs:
                m = tv.matches.astype(np.uint32)
                matrix: np.ndarray = np.asarray(tv.matrix, np.float64)
                if tv.a > tv.b:  # COLMAP's rows go from the smaller id to the larger
                    m = m[:, ::-1]
                    matrix = np.linalg.inv(matrix) if tv.model == "homography" else matrix.T
                blob = np.ascontiguousarray(m).tobytes()
                pid = pair_id(tv.a, tv.b)
                con.execute("INSERT OR REPLACE INTO matches (pair_id, rows, cols, data) VALUES (?, ?, 2, ?)",
                            (pid, len(m), blob))
                row = {"pair_id": pid, "rows": len(m), "cols": 2, "data": blob,
                       "config": PLANAR_OR_PANORAMIC if tv.model == "homography" else UNCALIBRATED,
                       "F": matrix.tobytes() if tv.model == "fundamental" else None,
                       "H": matrix.tobytes() if tv.model == "homography" else None,
                       "qvec": np.array([1.0, 0, 0, 0]).tobytes(), "tvec": np.zeros(3).tobytes()}
                row = {k: v for k, v in row.items() if k in columns}
                con.execute(f"INSERT OR REPLACE INTO two_view_geometries ({', '.join(row)}) "
                            f"VALUES ({', '.join('?' * len(row))})", tuple(row.values()))
        return len(pairs)
    except sqlite3.OperationalError as e:
        raise FormatError(describe(path, f"cannot write matches ({e})")) from None
    finally:
        con.close()


def add_from(db, path: str | os.PathLike, batch_size: int, show_progress: bool | None = None
             ) -> tuple[list[int], int]:
    """Index the images of COLMAP database ``path`` into ``db`` (a :class:`~vocabtree.Database`)
    from its stored features, named as COLMAP names them, ``batch_size`` images a commit; images
    indexed before (same features) are skipped. Returns (new ids, number skipped)."""
    known = db.hashes()
    kind = db.vocabulary.feature.kind
    n = len(image_ids(path))
    ids: list[int] = []
    skipped = 0
    batch: list[ColmapImage] = []
    for im in progress(images(path, kind), total=n, desc="images", enabled=show_progress):
        if im.sha256 in known:
            skipped += 1
            continue
        batch.append(im)
        if len(batch) >= batch_size:
            ids += _commit(db, batch)
            batch = []
    return ids + (_commit(db, batch) if batch else []), skipped


def _commit(db, batch: list[ColmapImage]) -> list[int]:
    return db.add_features([b.features for b in batch], [b.name for b in batch], [b.sha256 for b in batch])
