"""Pictures the service shows: JPEG thumbnails and views of database images, made once and kept
in the database directory (``DB/thumbnails/``, a cache: deleting it loses nothing)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImageError, describe
from ..features.decode import signature

#: Media type of each format :func:`vocabtree.features.decode.signature` names.
MEDIA_TYPES = {"JPEG": "image/jpeg", "PNG": "image/png", "TIFF": "image/tiff", "WebP": "image/webp",
               "BMP": "image/bmp", "PNM": "image/x-portable-anymap"}
#: JPEG quality of thumbnails and views.
QUALITY = 85


def media_type(data: bytes) -> str:
    """The media type of image bytes (``application/octet-stream`` when unknown)."""
    return MEDIA_TYPES.get(signature(data) or "", "application/octet-stream")


def shrunk_jpeg(data: bytes, side: int, name: object) -> bytes:
    """Image bytes as a JPEG whose longer side is at most ``side`` pixels (colour kept)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError(describe(name, "cannot decode the image to show it"))
    h, w = img.shape[:2]
    if max(h, w) > side:
        f = side / max(h, w)
        img = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
    if not ok:
        raise ImageError(describe(name, "cannot encode the picture"))
    return buf.tobytes()


def cached_jpeg(folder: Path | None, sha256: str, side: int, read, name: object) -> bytes:
    """The JPEG of the image with this content at ``side`` from ``folder``, made from ``read()``'s
    bytes the first time (written by rename; a folder that cannot be written is no cache)."""
    path = None if folder is None else folder / sha256[:2] / f"{sha256}-{side}.jpg"
    if path is not None and path.is_file():
        return path.read_bytes()
    out = shrunk_jpeg(read(), side, name)
    if path is not None:
        tmp = path.with_name(f".{path.name}.{os.urandom(4).hex()}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(out)
            os.replace(tmp, path)
        except OSError:
            tmp.unlink(missing_ok=True)
    return out
