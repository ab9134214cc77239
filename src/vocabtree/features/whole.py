"""Whole-image descriptors: what still holds where local features fail (another season, a frame
too small for SIFT; docs/conditions.md).

One stored int8 vector an image, two blocks measured on ``../shared/data/conditions``:

- **HOG of a thumbnail** (Dalal & Triggs 2005, as regional HOG in CoHOG, Zaffar et al. 2020): the
  gray image squeezed to 128×64, 8 px cells, 16 px blocks, 9 orientations (3,780 values). Nordland
  summer → winter, 64×32 frames: recall@1 0.448 against SeqSLAM's patch-normalised thumbnails' 0.165.
- **DenseVLAD** (Torii et al., CVPR 2015): descriptors of the vocabulary's own kind on a dense
  grid at three sizes, aggregated into VLAD (Jégou et al. 2010) over the vocabulary tree's second
  level (b² centres; residuals intra-normalised, signed square root, L2). Stromovka autumn → snow:
  recall@1 ≈ 0.35 where HOG gives 0.17 and the bag of words 0.10. Binary vocabularies have no
  centres to aggregate on: their images keep the HOG block alone.

Each block is compared by cosine; a query's similarities are z-scored per block over the images
scored and averaged, each block weighted by how far its best image stands out (:func:`fused`), so
neither block's spread decides for the other and a block that sees nothing stays quiet. Images
too narrow for the dense grid (Nordland's 64×32: DenseVLAD recall 0.04) keep a zero VLAD block.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from . import cache
from .extractors import Features

#: The HOG thumbnail (width, height), cell, block and orientation bins.
HOG_SIZE = (128, 64)
HOG_CELL = 8
HOG_BINS = 9
#: DenseVLAD's grid: the image resized to this width (its aspect kept), the grid step and the
#: descriptor sizes (pixels at that width).
DENSE_WIDTH = 256
DENSE_STEP = 6
DENSE_SIZES = (6.0, 10.0, 14.0)
#: DenseVLAD's grid needs real pixels: an image narrower than ``DENSE_WIDTH / DENSE_UPSCALE`` would be
#: interpolated more than this to fill it, and keeps a zero block (Nordland's 64×32 frames, 4×:
#: VLAD recall@1 0.04 where their HOG gives 0.45).
DENSE_UPSCALE = 2.0
#: int8 steps of the largest magnitude in a block.
QUANT = 127


def hog_block(gray: np.ndarray) -> np.ndarray:
    """The HOG block of an 8-bit gray image: float32, L2-normalised."""
    w, h = HOG_SIZE
    thumb = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    c = HOG_CELL
    hog = cv2.HOGDescriptor((w, h), (2 * c, 2 * c), (c, c), (c, c), HOG_BINS)
    return unit(np.asarray(hog.compute(thumb)).ravel())


def hog_length() -> int:
    """Values in the HOG block."""
    w, h = HOG_SIZE
    return (w // HOG_CELL - 1) * (h // HOG_CELL - 1) * 4 * HOG_BINS


def dense_keypoints(width: int, height: int) -> list[cv2.KeyPoint]:
    """The dense grid of an image ``width`` × ``height`` (already resized to ``DENSE_WIDTH``)."""
    out = []
    for s in DENSE_SIZES:
        r = int(s // 2)
        for y in range(DENSE_STEP // 2 + r, height - r, DENSE_STEP):
            for x in range(DENSE_STEP // 2 + r, width - r, DENSE_STEP):
                out.append(cv2.KeyPoint(float(x), float(y), s, 0.0))
    return out


def dense_sift(gray: np.ndarray) -> np.ndarray:
    """SIFT descriptors (float32, OpenCV's scale: whole numbers 0..255) on the dense grid of
    ``gray``; kept in the feature cache when one is in use (as bytes, exactly)."""
    root = cache.cache_dir()
    if root is None:
        return _dense_sift(gray)
    key = cache.settings_key(gray, {"dense": [DENSE_WIDTH, DENSE_STEP, list(DENSE_SIZES)]})
    hit = cache.load(root, key, ("descriptors",))
    if hit is not None:
        return hit["descriptors"].astype(np.float32)
    desc = _dense_sift(gray)
    cache.store(root, key, {"descriptors": desc.astype(np.uint8)})
    return desc


def _dense_sift(gray: np.ndarray) -> np.ndarray:
    h, w = gray.shape[:2]
    height = max(int(round(DENSE_WIDTH * h / w)), DENSE_STEP + int(max(DENSE_SIZES)))
    small = cv2.resize(gray, (DENSE_WIDTH, height), interpolation=cv2.INTER_AREA)
    _, desc = cv2.SIFT_create().compute(small, dense_keypoints(DENSE_WIDTH, height))  # type: ignore[attr-defined]
    return np.zeros((0, 128), np.float32) if desc is None else desc.astype(np.float32)


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD of ``descriptors`` (n, d) over ``centres`` (k, d): each descriptor's residual summed
    into its nearest centre's row, rows L2-normalised (intra-normalisation, Arandjelović &
    Zisserman 2013), signed square root, L2 over all: float32 (k·d,)."""
    x = np.asarray(descriptors, np.float32)
    c = np.asarray(centres, np.float32)
    out = np.zeros_like(c)
    if len(x):
        nearest = np.argmin((c * c).sum(1)[None, :] - 2 * x @ c.T, axis=1)
        member = np.zeros((len(c), len(x)), np.float32)
        member[nearest, np.arange(len(x))] = 1.0
        out = member @ x - member.sum(axis=1, keepdims=True) * c  # the residuals summed per centre
    out /= np.linalg.norm(out, axis=1, keepdims=True) + 1e-12
    v = out.ravel()
    return unit(np.sign(v) * np.sqrt(np.abs(v)))


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` over its L2 norm (zeros stay zeros), float32."""
    v = np.asarray(v, np.float32)
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def quantised(v: np.ndarray) -> np.ndarray:
    """A block as int8, its largest magnitude at ``QUANT`` (cosines do not see the scale)."""
    top = float(np.abs(v).max()) if len(v) else 0.0
    return np.zeros(len(v), np.int8) if top == 0 else np.rint(v / top * QUANT).astype(np.int8)


@dataclass(frozen=True, eq=False)
class WholeImage:
    """How a database describes whole images: HOG, and DenseVLAD over ``centres`` (k, d), given
    in the space of the vocabulary's descriptors and mapped into it by ``finish`` (the extractor's,
    so SIFT and RootSIFT vocabularies both aggregate in their own space); None: HOG alone."""

    centres: np.ndarray | None = None
    root: bool = False  # the vocabulary's descriptors are RootSIFT

    @property
    def blocks(self) -> tuple[int, ...]:
        """The lengths of the stored vector's blocks."""
        return (hog_length(),) if self.centres is None else (hog_length(), self.centres.size)

    @property
    def length(self) -> int:
        """Values (bytes) a stored vector holds."""
        return sum(self.blocks)

    def describe(self, gray: np.ndarray) -> np.ndarray:
        """The stored vector of an 8-bit gray image: int8 (:attr:`length`,)."""
        parts = [quantised(hog_block(gray))]
        if self.centres is not None:
            if gray.shape[1] * DENSE_UPSCALE < DENSE_WIDTH:
                parts.append(np.zeros(self.centres.size, np.int8))
            else:
                d = dense_sift(gray)
                if self.root:
                    d = np.sqrt(d / (np.abs(d).sum(axis=1, keepdims=True) + 1e-7))
                parts.append(quantised(vlad(d, self.centres)))
        return np.concatenate(parts)

    def unit_blocks(self, stored: np.ndarray) -> np.ndarray:
        """Stored rows (n, length) as float32 with each block L2-normalised (zero rows stay zero)."""
        out = np.asarray(stored, np.float32).copy()
        start = 0
        for size in self.blocks:
            block = out[:, start: start + size]
            norms = np.linalg.norm(block, axis=1, keepdims=True)
            np.divide(block, norms, out=block, where=norms > 0)
            start += size
        return out

    def block_dots(self, query: np.ndarray, units: np.ndarray) -> np.ndarray:
        """Per-block dot products (blocks, n) of a unit-block ``query`` with unit-block rows:
        their cosines."""
        out = np.zeros((len(self.blocks), len(units)))
        start = 0
        for b, size in enumerate(self.blocks):
            out[b] = units[:, start: start + size] @ query[start: start + size]
            start += size
        return out

    def cosines(self, query: np.ndarray, stored: np.ndarray) -> np.ndarray:
        """Cosine of ``query`` (length,) to each row of ``stored`` (n, length), per block: (blocks, n)."""
        return self.block_dots(self.unit_blocks(np.asarray(query)[None])[0], self.unit_blocks(stored))


def fused(cosines: np.ndarray) -> np.ndarray:
    """Per-block cosines (blocks, n) as one similarity an image: each block z-scored over the n
    images (a block that resembles every image gains nothing), averaged with weights the square of
    each block's best z-score (a block whose best image stands out says more; a block without
    information, all zero, says nothing). Stromovka: 0.297 against 0.218 for the plain sum, the
    better block alone 0.287; Nordland (HOG alone) unchanged."""
    c = np.asarray(cosines, np.float64)
    if c.shape[1] == 0:
        return np.zeros(0)
    spread = c.std(axis=1, keepdims=True)
    z = np.divide(c - c.mean(axis=1, keepdims=True), spread, out=np.zeros_like(c), where=spread > 0)
    weight = np.maximum(z.max(axis=1), 0.0) ** 2
    total = float(weight.sum())
    return (weight / total) @ z if total > 0 else z.mean(axis=0)


def described(features: Features, gray: np.ndarray, whole: WholeImage | None) -> Features:
    """``features`` carrying the whole-image descriptor of ``gray`` (unchanged without ``whole``)."""
    return features if whole is None else replace(features, whole=whole.describe(gray))
