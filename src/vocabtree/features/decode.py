"""Image bytes to 8-bit gray: a header-only size check (Pillow) before OpenCV decodes.

Paths or bytes in; JPEG, PNG, PPM/PGM, BMP, TIFF, WebP; 8 or 16 bit; gray, RGB or RGBA. Every
failure is an :class:`~vocabtree.ImageError` naming the file and the reason. JPEGs are decoded by
simplejpeg, the libjpeg-turbo OpenCV bundles with OpenCV's settings (the same pixels, bit for bit,
on all 520 JPEGs of the shared data, at the same speed), because it reports what libjpeg warns
about: a damaged JPEG (a flipped bit) still decodes, to partly grey or shifted blocks, and is
logged as a warning naming the file; OpenCV's libjpeg warnings cannot be heard without its log.
"""

from __future__ import annotations

import io
import logging
import os
import struct
import warnings
import zlib
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
import simplejpeg
from PIL import Image

from ..config import FeatureConfig, default
from ..errors import ImageError, NotAnImage, ParameterError, TooLarge, describe

cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # we report bad files ourselves
log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = frozenset(
    {".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pbm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"}
)


@dataclass(frozen=True, repr=False)
class Upload:
    """Image bytes under a name (what results report) with optional JSON-ready metadata: an image
    that exists only in memory, such as an upload. A database keeps an upload's bytes."""

    name: str
    data: bytes
    metadata: dict | None = None

    def __repr__(self) -> str:
        return f"Upload({self.name!r}, {len(self.data)} bytes)"


#: One image or several: paths, bytes or :class:`Upload` objects (:func:`image_list`).
ImageSources = str | os.PathLike | bytes | Upload | Iterable[str | os.PathLike | bytes | Upload]


def is_file(source: object) -> bool:
    """Whether an image source is a path (not bytes or an :class:`Upload`)."""
    return not isinstance(source, Upload | bytes | bytearray | memoryview)


def image_list(images: object) -> list:
    """Image sources as a list: a path, bytes or an :class:`Upload` given alone is one image (not,
    as a string would be, its characters); anything else is iterated."""
    if isinstance(images, str | os.PathLike | bytes | bytearray | memoryview | Upload):
        return [images]
    try:
        return list(images)  # type: ignore[call-overload]
    except TypeError:
        raise ParameterError(f"images must be a path, bytes, an Upload or a list of them (got "
                             f"{type(images).__name__})") from None


def source_name(source: object) -> str | os.PathLike:
    """What error messages call an image given as a path, as bytes or as an :class:`Upload`."""
    if isinstance(source, Upload):
        return source.name
    if isinstance(source, bytes | bytearray | memoryview):
        return "<bytes>"
    return source if isinstance(source, str | os.PathLike) else str(source)


def read_bytes(source: str | os.PathLike | bytes | Upload) -> bytes:
    """The bytes of an image given as a path, bytes or an upload (raises :class:`ImageError`)."""
    if isinstance(source, Upload):
        return source.data
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source)
    try:
        with open(source, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise ImageError(describe(source, "file not found")) from None
    except IsADirectoryError:
        raise ImageError(describe(source, "is a directory")) from None
    except OSError as e:
        raise ImageError(describe(source, f"cannot read ({e.strerror or e})")) from None


def signature(data: bytes) -> str | None:
    """The image format that the first bytes announce, if any."""
    if data[:2] == b"\xff\xd8":
        return "JPEG"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "PNG"
    if data[:4] in (b"II*\0", b"MM\0*"):
        return "TIFF"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP"
    if data[:2] == b"BM":
        return "BMP"
    if data[:1] == b"P" and data[1:2] in b"123456" and len(data) > 2 and data[2:3].isspace():
        return "PNM"
    return None


def _cleaned_png(data: bytes) -> bytes:
    """PNG bytes without their iCCP chunks and without damaged ancillary chunks (a wrong CRC), as
    libpng drops them: the colour profile means nothing to a gray image (and libpng prints
    warnings about malformed ones straight to stderr), and an image whose only damage is in a
    chunk it can do without still decodes. Critical chunks are kept as they are."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return data
    out, pos, dropped = [data[:8]], 8, False
    while pos + 12 <= len(data):
        (length,) = struct.unpack(">I", data[pos: pos + 4])
        end = pos + 12 + length
        kind = data[pos + 4: pos + 8]
        ancillary = kind[:1].islower()
        damaged = end <= len(data) and ancillary and \
            zlib.crc32(data[pos + 4: end - 4]) != struct.unpack(">I", data[end - 4: end])[0]
        if kind == b"iCCP" or damaged:
            dropped = True
        else:
            out.append(data[pos:end])
        pos = end
    return b"".join(out) + data[pos:] if dropped else data


def _looks_truncated(data: bytes) -> bool:
    if data[:2] == b"\xff\xd8":  # JPEG must end with an EOI marker (small trailers allowed)
        return b"\xff\xd9" not in data[-4096:]
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" not in data[-64:]
    return False


def decode(data: bytes, name: object = "<bytes>", max_pixels: int | None = None,
           colour: bool = False) -> np.ndarray:
    """Decode image bytes to an 8-bit gray array (``colour``: 8-bit BGR); ``name`` is used in
    error messages.

    Images of more than ``max_pixels`` (default: :class:`FeatureConfig`'s) are refused unread."""
    if max_pixels is None:
        max_pixels = default(FeatureConfig, "max_pixels")
    if len(data) == 0:
        raise ImageError(describe(name, "empty file (0 bytes)"))
    data = _cleaned_png(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as im:
                w, h = im.size
    except Image.DecompressionBombError:
        raise TooLarge(describe(name, f"image too large (over {max_pixels} pixels)")) from None
    except Exception:  # Pillow raises many types for unknown or broken headers
        kind = signature(data)
        if not kind:
            raise NotAnImage(describe(name, "not an image (unrecognised format)")) from None
        raise ImageError(describe(name, f"truncated or damaged {kind} file")) from None
    if w * h > max_pixels:
        raise TooLarge(
            describe(name, f"image too large ({w}x{h} = {w * h} pixels > {max_pixels})")
        )
    if _looks_truncated(data):
        raise ImageError(describe(name, "truncated image file"))
    img = None if colour else _jpeg(data, name)
    if img is None:
        flags = cv2.IMREAD_COLOR if colour else cv2.IMREAD_UNCHANGED  # COLOR turns by EXIF, as photos show
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None or img.size == 0:
        raise ImageError(describe(name, "cannot decode (corrupt or truncated image)"))
    return img if colour else to_gray8(img)


def _jpeg(data: bytes, name: object) -> np.ndarray | None:
    """A baseline or progressive gray or YCbCr JPEG as OpenCV's ``IMREAD_UNCHANGED`` decodes it
    (BGR or gray, EXIF orientation ignored), a libjpeg warning logged; None for what simplejpeg
    does not take (CMYK, not a JPEG), which OpenCV decodes."""
    if data[:2] != b"\xff\xd8":
        return None
    try:
        space = simplejpeg.decode_jpeg_header(data)[2]
    except ValueError:
        return None
    if space not in ("Gray", "YCbCr", "RGB"):
        return None
    out = "GRAY" if space == "Gray" else "BGR"
    try:
        img = simplejpeg.decode_jpeg(data, colorspace=out, strict=True)
    except ValueError as e:  # a warning of libjpeg's under strict: decode as far as it goes
        log.warning("%s", describe(name, f"damaged JPEG data, decoded as far as it goes (libjpeg: "
                                         f"{str(e).rstrip('.')})"))
        try:
            img = simplejpeg.decode_jpeg(data, colorspace=out, strict=False)
        except ValueError:
            return None
    return img[:, :, 0] if img.ndim == 3 and img.shape[2] == 1 else img


def to_gray8(img: np.ndarray) -> np.ndarray:
    """Any decoded array (gray/BGR/BGRA, 8/16-bit or float) to contiguous 8-bit gray."""
    if img.ndim == 3:
        if img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            img = img[:, :, 0]
    if img.dtype != np.uint8:
        f = img.astype(np.float32)
        lo, hi = float(f.min()), float(f.max())
        img = ((f - lo) * (255.0 / (hi - lo)) if hi > lo else np.zeros_like(f)).astype(np.uint8)
    return np.ascontiguousarray(img)


