"""Local features (OpenCV): one :class:`Extractor` per descriptor kind, in a registry.

Gray images are resized so that the longer side lies in ``[min_side, max_side]`` before
extraction; keypoints are reported in the original image's pixels. When a detector finds fewer
than ``max_features``, its threshold is lowered step by step down to a floor (each extractor's
``thresholds``), as ORB-SLAM does with FAST on weakly textured images; the kept keypoints are
spread over a grid of the image (:func:`spread`).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ..config import FEATURES, FeatureConfig, updated
from ..errors import ImageError, describe
from . import cache
from .decode import decode, read_bytes, source_name

if TYPE_CHECKING:
    from .views import View

#: The arrays a feature cache keeps per image.
_CACHED = ("xy", "size", "angle", "descriptors", "width", "height", "threshold")
#: With a grid, the ``CANDIDATES * max_features`` strongest keypoints are spread over the grid.
CANDIDATES = 1.5
#: Layers an octave of OpenCV's SIFT (its default ``nOctaveLayers``).
SIFT_LAYERS = 3


class Extractor(ABC):
    """One descriptor kind: its OpenCV detector, threshold ladder and descriptor storage.

    ``thresholds`` are tried in order until ``max_features`` are found; the last is the floor.
    ``describes_on_detect``: the detector describes while it detects (one pyramid) and takes a
    feature cap; the others detect uncapped and describe only the chosen keypoints. An
    extractor whose keypoint responses tell whether a higher threshold would have found them
    (``response_scale``; SIFT), when the first threshold falls short, detects once more, at the
    floor, and reads the other steps of the ladder off the responses (:func:`passes`; a frame
    short of texture costs two passes, not one a step). ``binary`` and ``size`` (values in a descriptor,
    bytes for binary kinds) are the kind's, from :data:`vocabtree.config.FEATURES`.
    """

    name = ""
    thresholds: tuple[float, ...] = ()
    describes_on_detect = False
    #: the detector keeps a keypoint at a threshold when its response times this reaches it
    #: (:func:`passes`; None: the responses do not tell, and each step is a pass of its own)
    response_scale: float | None = None

    @property
    def binary(self) -> bool:
        """Binary descriptors (Hamming distance)."""
        return FEATURES[self.name].binary

    @property
    def size(self) -> int:
        """Values in a descriptor (bytes for binary kinds)."""
        return FEATURES[self.name].size

    @abstractmethod
    def detector(self, threshold: float, n: int, config: FeatureConfig):
        """An OpenCV Feature2D at ``threshold`` keeping at most ``n`` features (where it can)."""

    def ladder(self, config: FeatureConfig) -> tuple[float, ...]:
        """The thresholds tried in turn (:attr:`thresholds`)."""
        return self.thresholds

    def detection_factor(self, config: FeatureConfig) -> float:
        """The detector's input at this factor of the working resolution (1: the image itself)."""
        return 1.0

    def finish(self, descriptors: np.ndarray) -> np.ndarray:
        """OpenCV's descriptors as vocabtree uses them: float32 rows, or uint8 for binary kinds."""
        return np.ascontiguousarray(descriptors, dtype=np.uint8 if self.binary else np.float32)

    def storable(self, descriptors: np.ndarray) -> np.ndarray:
        """Descriptors as a database stores them for verification (uint8): binary ones and SIFT
        exactly (SIFT's values are integers in 0..255)."""
        d = np.asarray(descriptors)
        if d.dtype == np.uint8:
            return np.ascontiguousarray(d)
        return np.ascontiguousarray(np.clip(np.rint(d), 0, 255).astype(np.uint8))

    def restored(self, stored: np.ndarray) -> np.ndarray:
        """Stored descriptors (:meth:`storable`) as extraction gives them, for re-quantising."""
        return np.ascontiguousarray(stored, dtype=np.uint8 if self.binary else np.float32)


class Sift(Extractor):
    """SIFT (Lowe 2004). The contrast threshold starts at half OpenCV's default (0.04): on ukb56+d
    the weaker features of feature-poor images raised the N-S score from 3.80 to 3.93.

    OpenCV's SIFT always starts its scale space at the image it is given doubled (octave -1):
    four times the pixels, about 3/4 of its time. With ``first_octave=0`` the detector is given
    the working image halved, so that its doubled octave is the working resolution again (at
    sigma 1.6, where the half image's missing detail is blurred away): the scale space from octave
    0, as COLMAP's ``first_octave=0``, at a quarter of the cost. SIFT's response is its contrast
    and OpenCV keeps the strongest ``n``, so one pass at the floor of the ladder keeps what the
    ladder would (but for images with between ``n`` and ``CANDIDATES * n`` features at a higher
    step). That doubling is OpenCV's exact one (``enable_precise_upscale``: pixel x at 2x, else
    every keypoint would be half a working pixel off); ``first_octave=-1`` keeps OpenCV's own
    (a quarter of a working pixel off, in every image alike), and the ladder: an image short of
    features at 0.02 is detected once more at the floor and the step that suffices read off its
    responses (:func:`passes`): the features of trying 0.01 and then 0.005 (all of them at the
    floor; at 0.01 all but a few that the floor pass starts from a fainter pixel)."""

    name = "sift"
    thresholds = (0.02, 0.01, 0.005)
    describes_on_detect = True
    #: OpenCV drops an extremum when ``|contr| * nOctaveLayers < contrastThreshold`` (in float),
    #: and its response is that contrast
    response_scale = SIFT_LAYERS

    def detector(self, threshold: float, n: int, config: FeatureConfig):
        return cv2.SIFT.create(nfeatures=n, contrastThreshold=threshold,
                               enable_precise_upscale=config.first_octave == 0)

    def ladder(self, config: FeatureConfig) -> tuple[float, ...]:
        return self.thresholds[-1:] if config.first_octave == 0 else self.thresholds

    def detection_factor(self, config: FeatureConfig) -> float:
        return 0.5 if config.first_octave == 0 else 1.0


class RootSift(Sift):
    """RootSIFT (Arandjelović & Zisserman 2012): the square root of the L1-normalised SIFT."""

    name = "rootsift"

    def finish(self, descriptors: np.ndarray) -> np.ndarray:
        d = descriptors.astype(np.float32)
        return np.ascontiguousarray(np.sqrt(d / (np.abs(d).sum(axis=1, keepdims=True) + 1e-7)))

    def storable(self, descriptors: np.ndarray) -> np.ndarray:
        """Values in 0..1, stored scaled by 255 and rounded."""
        return super().storable(np.asarray(descriptors) * 255.0)

    def restored(self, stored: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(stored, dtype=np.float32) / 255.0)


class Orb(Extractor):
    """ORB (Rublee et al. 2011), 32 bytes; the threshold is FAST's."""

    name = "orb"
    thresholds = (20, 10, 5)
    describes_on_detect = True

    def detector(self, threshold: float, n: int, config: FeatureConfig):
        return cv2.ORB.create(nfeatures=n, fastThreshold=int(threshold))


class Brisk(Extractor):
    """BRISK (Leutenegger et al. 2011), 64 bytes; the threshold is AGAST's."""

    name = "brisk"
    thresholds = (30, 15, 8, 4)

    def detector(self, threshold: float, n: int, config: FeatureConfig):
        return cv2.BRISK.create(thresh=int(threshold))


class Akaze(Extractor):
    """AKAZE (Alcantarilla et al. 2013), 61 bytes; the threshold is the detector response's."""

    name = "akaze"
    thresholds = (1e-3, 5e-4, 2.5e-4, 1e-4)

    def detector(self, threshold: float, n: int, config: FeatureConfig):
        return cv2.AKAZE.create(threshold=threshold)


#: The registry: descriptor kind -> its extractor.
EXTRACTORS: dict[str, Extractor] = {e.name: e for e in (Sift(), RootSift(), Orb(), Brisk(), Akaze())}


def extractor(kind: str) -> Extractor:
    """The extractor of a descriptor kind (kinds are validated by :class:`FeatureConfig`)."""
    return EXTRACTORS[kind]


@dataclass(frozen=True, repr=False)
class Features:
    """Local features of one image.

    xy (n, 2) float32 pixel coordinates in the original image; size (n,) and angle (n,) float32
    (diameter in original pixels, degrees); descriptors (n, 128) float32 or (n, B) uint8;
    width, height of the original image; threshold: the detector threshold they were found at;
    views: affine views of the image (:mod:`vocabtree.features.views`), when extracted with them;
    whole: the image's whole-image descriptor (int8, :mod:`vocabtree.features.whole`), when asked for.
    """

    xy: np.ndarray
    size: np.ndarray
    angle: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int
    threshold: float | None = None
    views: tuple[View, ...] = ()
    whole: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xy)

    def __repr__(self) -> str:
        d = self.descriptors
        return (f"Features({len(self)} of {d.shape[1] if d.ndim == 2 else '?'}x{d.dtype}, "
                f"image {self.width}x{self.height})")

    def subset(self, keep: np.ndarray) -> Features:
        """The features selected by a boolean mask or index array (without views)."""
        return Features(self.xy[keep], self.size[keep], self.angle[keep], self.descriptors[keep],
                        self.width, self.height, self.threshold)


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


def passes(ex: Extractor, response: np.ndarray, threshold: float) -> np.ndarray:
    """Which keypoints of these responses ``ex``'s detector keeps at ``threshold`` (an extractor
    with a ``response_scale``), in the detector's float arithmetic."""
    scaled = np.asarray(response, np.float32) * np.float32(ex.response_scale)
    return scaled.astype(np.float64) >= threshold


def _detect(gray: np.ndarray, config: FeatureConfig, ex: Extractor, threshold: float,
            steps: tuple[float, ...] = ()):
    """Keypoints chosen at one threshold (the strongest candidates, then spread), the detector,
    and the descriptors when the detector made them on the way (else None). With ``steps`` (an
    extractor that detects once), ``threshold`` is their floor, and the keypoints are those of
    the first step at which ``max_features`` of the strongest candidates pass, as if each step had
    been tried in turn; the threshold chosen is returned last."""
    n = config.max_features
    cand = max(n, int(n * CANDIDATES)) if config.grid > 1 else n
    det = ex.detector(threshold, cand, config)
    h, w = gray.shape
    if ex.describes_on_detect:
        kps, desc = det.detectAndCompute(gray, None)
        if desc is None or not kps:
            return det, (), None, threshold
        resp = np.array([k.response for k in kps])
        if steps:  # the strongest candidates that pass a step are the step's own strongest
            threshold = next((t for t in steps if passes(ex, resp, t).sum() >= n), steps[-1])
            pool = np.flatnonzero(passes(ex, resp, threshold))
            kps, desc, resp = [kps[i] for i in pool], desc[pool], resp[pool]
        xy = np.array([k.pt for k in kps], np.float32)
        keep = spread(xy, resp, n, w, h, config.grid)
        return det, [kps[i] for i in keep], desc[keep], threshold
    kps = det.detect(gray, None)
    if not kps:
        return det, (), None, threshold
    resp = np.array([k.response for k in kps])
    top = np.argsort(-resp, kind="stable")[:cand]
    xy = np.array([kps[i].pt for i in top], np.float32)
    keep = top[spread(xy, resp[top], n, w, h, config.grid)]
    return det, [kps[i] for i in keep], None, threshold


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

    The detector threshold is lowered along the extractor's ``thresholds`` until
    ``max_features`` are found. ``start`` begins the ladder at that threshold instead of the
    first: a sequence's frames resemble each other, so the threshold an earlier frame settled
    on saves failed passes. With a feature cache (:mod:`vocabtree.features.cache`), features
    extracted before are returned from it.
    """
    root = cache.cache_dir()
    if root is None:
        return _extract_gray(gray, config, name, start)
    key = cache.cache_key(gray, config, start)
    hit = cache.load(root, key, _CACHED)
    if hit is not None:
        return Features(hit["xy"], hit["size"], hit["angle"], hit["descriptors"], int(hit["width"]),
                        int(hit["height"]), float(hit["threshold"]))
    f = _extract_gray(gray, config, name, start)
    cache.store(root, key, {"xy": f.xy, "size": f.size, "angle": f.angle, "descriptors": f.descriptors,
                            "width": f.width, "height": f.height, "threshold": f.threshold})
    return f


def to_detection(s: float) -> np.ndarray:
    """Original pixel -> detection pixel at scale ``s`` (pixel centres at integer + 0.5 scale
    alike), as a 3×3 map."""
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])


def work_image(gray: np.ndarray, config: FeatureConfig, factor: float = 1.0) -> tuple[np.ndarray, float]:
    """A gray image at the resolution features are detected at (at ``factor`` of it), and its
    scale to the original (:func:`work_scale` times ``factor``)."""
    h, w = gray.shape[:2]
    scale = work_scale(w, h, config) * factor
    if scale == 1.0:
        return gray, scale
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR), scale


def _extract_gray(gray: np.ndarray, config: FeatureConfig, name: object, start: float | None) -> Features:
    ex = extractor(config.kind)
    h, w = gray.shape[:2]
    work, scale = work_image(gray, config, ex.detection_factor(config))
    kps, desc = (), None
    ladder = ex.ladder(config)
    if start is not None:
        ladder = tuple(t for t in ladder if t <= start) or ladder[-1:]
    for step, threshold in enumerate(ladder):
        if step and ex.response_scale is not None:  # the first step fell short: the rest off the floor
            det, kps, desc, threshold = _detect(work, config, ex, ladder[-1], ladder[step:])
            break
        det, kps, desc, _ = _detect(work, config, ex, threshold)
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
    return Features(xy, size, angle, ex.finish(desc), int(w), int(h), threshold)


def extract(source: str | os.PathLike | bytes, feature: FeatureConfig | str | None = None,
            **changes: Any) -> Features:
    """Features of one image given as a path or as encoded bytes. ``feature``: a
    :class:`FeatureConfig`, or a kind (``"orb"``) as :meth:`Vocabulary.train` takes it; keyword
    ``changes`` (``max_features=500``) are applied to it, validated."""
    base = FeatureConfig(kind=feature) if isinstance(feature, str) else feature
    config = updated(base, FeatureConfig, changes)
    name = source_name(source)
    return extract_gray(decode(read_bytes(source), name, config.max_pixels), config, name)
