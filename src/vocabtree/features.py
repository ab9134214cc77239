"""Image decoding and local features (OpenCV): SIFT, RootSIFT, ORB, BRISK, AKAZE.

Images are decoded from a path or from bytes (JPEG, PNG, PPM/PGM, BMP, TIFF, WebP; 8 or 16 bit;
gray, RGB or RGBA), converted to 8-bit gray and resized so that the longer side lies in
``[min_side, max_side]`` before extraction. Keypoints are reported in the original image's pixels.
When a detector finds fewer than ``max_features``, its threshold is lowered step by step down to a
floor (:data:`THRESHOLDS`), as ORB-SLAM does with FAST on weakly textured images; the kept keypoints
are spread over a grid of the image (:func:`spread`).
"""

from __future__ import annotations

import hashlib
import io
import os
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from .errors import ImageError, ParameterError, describe

cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # we report bad files ourselves

FEATURE_KINDS = ("sift", "rootsift", "orb", "brisk", "akaze")
BINARY_KINDS = frozenset({"orb", "brisk", "akaze"})
IMAGE_EXTENSIONS = frozenset(
    {".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pbm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"}
)

#: Detector thresholds tried in order until ``max_features`` are found; the last one is the floor.
#: SIFT starts at half OpenCV's default contrast threshold (0.04): on ukb56+d the weaker features
#: of feature-poor images raised the N-S score from 3.80 to 3.93 (docs/benchmarks.md).
THRESHOLDS: dict[str, tuple[float, ...]] = {
    "sift": (0.02, 0.01, 0.005),  # contrastThreshold
    "rootsift": (0.02, 0.01, 0.005),
    "orb": (20, 10, 5),  # FAST threshold
    "brisk": (30, 15, 8, 4),  # AGAST threshold
    "akaze": (1e-3, 5e-4, 2.5e-4, 1e-4),  # detector response threshold
}
#: With a grid, the ``CANDIDATES * max_features`` strongest keypoints are spread over the grid.
CANDIDATES = 1.5


@dataclass(frozen=True)
class FeatureConfig:
    """How features are extracted; stored with every vocabulary so databases extract alike.

    kind: one of :data:`FEATURE_KINDS`. max_features: cap per image (strongest kept).
    max_side: larger images are shrunk to this longer side. min_side: smaller images are enlarged
    to this longer side (tiny robot frames). max_pixels: images with more pixels are refused
    unread (decompression bombs). grid: keypoints are spread over a grid x grid partition of the
    image (:func:`spread`, as ORB-SLAM spreads its features); 0 or 1 keeps the strongest.
    """

    kind: str = "sift"
    max_features: int = 1000
    max_side: int = 1024
    min_side: int = 640
    max_pixels: int = 100_000_000
    grid: int = 4

    def __post_init__(self) -> None:
        if self.kind not in FEATURE_KINDS:
            raise ParameterError(f"unknown feature {self.kind!r} (choose from {FEATURE_KINDS})")
        if self.max_features < 1 or self.min_side < 1 or self.max_side < self.min_side:
            raise ParameterError(
                "need max_features >= 1 and 1 <= min_side <= max_side "
                f"(got {self.max_features}, {self.min_side}, {self.max_side})"
            )

    @property
    def binary(self) -> bool:
        """True for binary descriptors (Hamming distance)."""
        return self.kind in BINARY_KINDS

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FeatureConfig:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass(frozen=True)
class Features:
    """Local features of one image.

    xy (n, 2) float32 pixel coordinates in the original image; size (n,) and angle (n,) float32
    (diameter in original pixels, degrees); descriptors (n, 128) float32 or (n, B) uint8;
    width, height of the original image; threshold: the detector threshold they were found at
    (see :data:`THRESHOLDS`).
    """

    xy: np.ndarray
    size: np.ndarray
    angle: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int
    threshold: float | None = None

    def __len__(self) -> int:
        return len(self.xy)


def read_bytes(source: str | os.PathLike | bytes) -> bytes:
    """The bytes of an image given as a path or as bytes (raises :class:`ImageError`)."""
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


def _signature(data: bytes) -> str | None:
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


def _looks_truncated(data: bytes) -> bool:
    if data[:2] == b"\xff\xd8":  # JPEG must end with an EOI marker (small trailers allowed)
        return b"\xff\xd9" not in data[-4096:]
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" not in data[-64:]
    return False


def decode(data: bytes, name: object = "<bytes>", max_pixels: int = 100_000_000) -> np.ndarray:
    """Decode image bytes to an 8-bit gray array; ``name`` is used in error messages."""
    if len(data) == 0:
        raise ImageError(describe(name, "empty file (0 bytes)"))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as im:
                w, h = im.size
    except Image.DecompressionBombError:
        raise ImageError(describe(name, f"image too large (over {max_pixels} pixels)")) from None
    except Exception:  # Pillow raises many types for unknown or broken headers
        kind = _signature(data)
        reason = f"truncated or damaged {kind} file" if kind else "not an image (unrecognised format)"
        raise ImageError(describe(name, reason)) from None
    if w * h > max_pixels:
        raise ImageError(
            describe(name, f"image too large ({w}x{h} = {w * h} pixels > {max_pixels})")
        )
    if _looks_truncated(data):
        raise ImageError(describe(name, "truncated image file"))
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ImageError(describe(name, "cannot decode (corrupt or truncated image)"))
    return to_gray8(img)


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


def _detector(kind: str, threshold: float, n: int):
    if kind in ("sift", "rootsift"):
        return cv2.SIFT_create(nfeatures=n, contrastThreshold=threshold)
    if kind == "orb":
        return cv2.ORB_create(nfeatures=n, fastThreshold=int(threshold))
    if kind == "brisk":
        return cv2.BRISK_create(thresh=int(threshold))
    return cv2.AKAZE_create(threshold=threshold)


def spread(xy: np.ndarray, response: np.ndarray, n: int, width: int, height: int, grid: int) -> np.ndarray:
    """Indices of ``n`` keypoints spread over a ``grid`` x ``grid`` partition of the image.

    Round robin over the cells: the strongest keypoint of every cell, then the second strongest of
    every cell, and so on (ties between cells by response), so that textured corners do not take the
    whole budget. ``grid <= 1`` keeps the ``n`` strongest.
    """
    order = np.argsort(-response, kind="stable")
    if grid <= 1 or len(order) <= n:
        return order[:n]
    cx = np.clip((xy[order, 0] * grid / width).astype(np.int64), 0, grid - 1)
    cy = np.clip((xy[order, 1] * grid / height).astype(np.int64), 0, grid - 1)
    cell = cy * grid + cx
    by_cell = np.argsort(cell, kind="stable")  # within a cell: by response
    first = np.searchsorted(cell[by_cell], cell[by_cell], side="left")
    rank = np.empty(len(order), np.int64)
    rank[by_cell] = np.arange(len(order)) - first
    return order[np.lexsort((np.arange(len(order)), rank))[:n]]


def _detect(gray: np.ndarray, config: FeatureConfig, threshold: float):
    """Keypoints chosen at one threshold (the strongest candidates, then spread) and the detector.

    SIFT and ORB describe while they detect (one pyramid), so their descriptors come along;
    BRISK and AKAZE, which detect without a cap, return ``None`` for them: only the chosen
    keypoints are described, once, after the threshold is settled.
    """
    n = config.max_features
    cand = max(n, int(n * CANDIDATES)) if config.grid > 1 else n
    det = _detector(config.kind, threshold, cand)
    h, w = gray.shape
    if config.kind in ("sift", "rootsift", "orb"):
        kps, desc = det.detectAndCompute(gray, None)
        if desc is None or not kps:
            return det, (), None
        xy = np.array([k.pt for k in kps], np.float32)
        keep = spread(xy, np.array([k.response for k in kps]), n, w, h, config.grid)
        return det, [kps[i] for i in keep], desc[keep]
    kps = det.detect(gray, None)
    if not kps:
        return det, (), None
    resp = np.array([k.response for k in kps])
    top = np.argsort(-resp, kind="stable")[:cand]
    xy = np.array([kps[i].pt for i in top], np.float32)
    keep = top[spread(xy, resp[top], n, w, h, config.grid)]
    return det, [kps[i] for i in keep], None


def work_scale(width: int, height: int, config: FeatureConfig) -> float:
    """Factor from original pixels to the resolution features are detected at (longer side
    brought into ``[min_side, max_side]``)."""
    longer = max(width, height)
    if longer > config.max_side:
        return config.max_side / longer
    if longer < config.min_side:
        return config.min_side / longer
    return 1.0


def extract_gray(gray: np.ndarray, config: FeatureConfig, name: object = "<image>",
                 start: float | None = None) -> Features:
    """Features of an 8-bit gray image (raises :class:`ImageError` when none are found).

    The detector threshold is lowered along :data:`THRESHOLDS` until ``max_features`` are found.
    ``start`` begins the ladder at that threshold instead of the first: a sequence's frames
    resemble each other, so the threshold the previous frame settled on saves failed passes.
    """
    h, w = gray.shape[:2]
    scale = work_scale(w, h, config)
    work = gray
    if scale != 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        work = cv2.resize(gray, size, interpolation=interp)
    kps, desc = (), None
    ladder = THRESHOLDS[config.kind]
    if start is not None:
        ladder = tuple(t for t in ladder if t <= start) or ladder[-1:]
    for threshold in ladder:
        det, kps, desc = _detect(work, config, threshold)
        if len(kps) >= config.max_features:
            break
    if desc is None and kps:
        kps, desc = det.compute(work, kps)  # may drop keypoints it cannot describe (borders)
    if desc is None or len(kps) == 0:
        raise ImageError(describe(name, "no features found"))
    xy = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
    # keypoint centres are pixel-centre based: map back through the resize exactly
    xy = (xy + 0.5) / scale - 0.5
    size = np.array([k.size for k in kps], dtype=np.float32) / scale
    angle = np.array([k.angle for k in kps], dtype=np.float32)
    if config.kind == "rootsift":
        d = desc.astype(np.float32)
        desc = np.sqrt(d / (np.abs(d).sum(axis=1, keepdims=True) + 1e-7))
    desc = np.ascontiguousarray(desc, dtype=np.uint8 if config.binary else np.float32)
    return Features(xy, size, angle, desc, int(w), int(h), threshold)


def extract(source: str | os.PathLike | bytes, config: FeatureConfig | None = None) -> Features:
    """Features of one image given as a path or as encoded bytes."""
    config = config or FeatureConfig()
    name = "<bytes>" if isinstance(source, bytes | bytearray | memoryview) else source
    gray = decode(read_bytes(source), name, config.max_pixels)
    return extract_gray(gray, config, name)


@dataclass(frozen=True)
class Extracted:
    """One image's features with the sha256 of its file's bytes (features None: skipped unread)."""

    features: Features | None
    sha256: str


def _extract_hashed(source, config: FeatureConfig, skip: Callable[[str], bool] | None) -> Extracted:
    data = read_bytes(source)
    sha = hashlib.sha256(data).hexdigest()
    if skip is not None and skip(sha):
        return Extracted(None, sha)
    name = "<bytes>" if isinstance(source, bytes | bytearray | memoryview) else source
    gray = decode(data, name, config.max_pixels)
    return Extracted(extract_gray(gray, config, name), sha)


def extract_many(
    sources: Iterable[str | os.PathLike | bytes],
    config: FeatureConfig | None = None,
    workers: int | None = None,
    skip: Callable[[str], bool] | None = None,
) -> Iterator[tuple[object, Extracted | ImageError]]:
    """Extract features of many images on all cores, yielding ``(source, result)`` in input order.

    A result is an :class:`Extracted` or the :class:`ImageError` that image raised. Images whose
    sha256 satisfies ``skip`` are hashed but not decoded (``features`` is None). OpenCV releases
    the GIL, so threads use every core without worker processes (nothing to leave behind if the
    process is killed).
    """
    config = config or FeatureConfig()
    workers = workers or os.cpu_count() or 1
    pending: deque = deque()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        it = iter(sources)
        for src in it:
            pending.append((src, pool.submit(_extract_hashed, src, config, skip)))
            if len(pending) >= 2 * workers:
                yield _result(*pending.popleft())
        while pending:
            yield _result(*pending.popleft())


def _result(src, future) -> tuple[object, Extracted | ImageError]:
    try:
        return src, future.result()
    except ImageError as e:
        return src, e
    except cv2.error as e:
        return src, ImageError(describe(src, f"OpenCV failed: {str(e).strip().splitlines()[-1]}"))


def list_images(args: Iterable[str | os.PathLike]) -> list[str]:
    """Expand files, directories (recursive, image extensions only, sorted) and ``@listfile``s.

    Paths are returned as given (a directory's files joined to the directory as given); a path that
    does not exist is kept so the caller can report it.
    """
    out: list[str] = []
    for arg in args:
        s = os.fspath(arg)
        if s.startswith("@"):
            try:
                lines = Path(s[1:]).read_text().splitlines()
            except OSError as e:
                raise ImageError(describe(s[1:], f"cannot read list file ({e.strerror})")) from None
            out.extend(line.strip() for line in lines if line.strip() and not line.startswith("#"))
        elif os.path.isdir(s):
            found = []
            for root, dirs, files in os.walk(s):
                dirs.sort()
                found.extend(
                    os.path.join(root, f)
                    for f in files
                    if os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS
                )
            out.extend(sorted(found))
        else:
            out.append(s)
    return out
