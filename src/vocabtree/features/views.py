"""Affine views of a query image (ASIFT, Morel & Yu 2009): the image seen as if tilted away from
the camera, so that its features match those of a photo taken 50–70° off its axis, where SIFT's
own invariance (about 45°) ends.

A view rotates the image by an angle φ, blurs it along x against aliasing and squeezes x by the
tilt t: a camera turned by arccos(1/t) about the image's vertical axis after rolling by φ. The
views are extracted at the image's detection resolution; their features are reported in view
pixels at the original image's scale (:class:`View`), so that verification compares them with
a database image's features exactly as it compares the query's own.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..config import AFFINE_TILT, FeatureConfig
from ..errors import ImageError
from .decode import decode, read_bytes, source_name
from .extractors import Features, extract_gray, to_detection, work_image
from .whole import WholeImage, described

#: ASIFT's anti-aliasing: a Gaussian of 0.8·sqrt(t² − 1) pixels along the squeezed axis.
ALIAS_SIGMA = 0.8


@dataclass(frozen=True, repr=False)
class View:
    """One affine view: ``matrix`` (3×3) maps the image's original pixels to the view's pixels
    (at the original's scale), in which ``features`` are given; ``features.width`` and
    ``height`` are the original image's, so its detection scale is the original's."""

    matrix: np.ndarray
    features: Features

    def __repr__(self) -> str:
        return f"View({len(self.features)} features)"


def view_warp(width: int, height: int, phi: float, tilt: float) -> tuple[np.ndarray, np.ndarray,
                                                                         tuple[int, int], tuple[int, int]]:
    """For an image of ``width`` x ``height`` pixels: the rotation by ``phi`` degrees into its
    bounding box and the squeeze of x by ``tilt`` (two 3×3 pixel maps), the box's size and the
    view's."""
    rot = np.eye(3)
    rot[:2] = cv2.getRotationMatrix2D((0.0, 0.0), phi, 1.0)
    corners = rot @ np.array([[-0.5, width - 0.5, -0.5, width - 0.5],
                              [-0.5, -0.5, height - 0.5, height - 0.5], [1, 1, 1, 1]])
    lo, hi = corners[:2].min(axis=1), corners[:2].max(axis=1)
    rot[:2, 2] -= lo + 0.5
    w, h = int(np.ceil(hi[0] - lo[0] - 1e-6)), int(np.ceil(hi[1] - lo[1] - 1e-6))
    squeeze = np.array([[1 / tilt, 0, 0.5 / tilt - 0.5], [0, 1, 0], [0, 0, 1]])
    return rot, squeeze, (w, h), (max(1, round(w / tilt)), h)


def _view(work: np.ndarray, s: float, phi: float, tilt: float, config: FeatureConfig,
          name: object, width: int, height: int) -> View:
    """The view of the detection-resolution image ``work`` (``s``: its scale to the original)."""
    rot, squeeze, box, (vw, vh) = view_warp(work.shape[1], work.shape[0], phi, tilt)
    turned = cv2.warpAffine(work, rot[:2], box, flags=cv2.INTER_LINEAR)
    blurred = cv2.GaussianBlur(turned, (0, 0), sigmaX=ALIAS_SIGMA * np.sqrt(tilt * tilt - 1), sigmaY=0.01)
    image = cv2.warpAffine(blurred, squeeze[:2], (vw, vh), flags=cv2.INTER_LINEAR)
    # the view is at detection resolution already: extract it as it is
    f = extract_gray(image, replace(config, min_side=1, max_side=max(vw, vh)), name)
    back = np.linalg.inv(squeeze @ rot)
    pts = np.c_[f.xy, np.ones(len(f))] @ back.T  # the features' centres in the work image
    r = 0.5 * f.size
    inside = ((pts[:, 0] >= r) & (pts[:, 0] <= work.shape[1] - 1 - r)
              & (pts[:, 1] >= r) & (pts[:, 1] <= work.shape[0] - 1 - r))
    f = f.subset(inside)  # not the corners the rotation left at the view's border
    unscale = np.linalg.inv(to_detection(s))
    xy = (np.c_[f.xy, np.ones(len(f))] @ unscale.T)[:, :2].astype(np.float32)
    feats = Features(xy, (f.size / s).astype(np.float32), f.angle, f.descriptors, width, height, f.threshold)
    return View(unscale @ squeeze @ rot @ to_detection(s), feats)


def affine_views(gray: np.ndarray, config: FeatureConfig, count: int, tilt: float = AFFINE_TILT,
                 name: object = "<image>") -> tuple[View, ...]:
    """``count`` views of an 8-bit gray image, tilted by ``tilt`` at rotations 180°/``count``
    apart (the first unrotated); a view without features is left out."""
    if count == 0:
        return ()
    h, w = gray.shape[:2]
    work, s = work_image(gray, config)

    def view(k: int) -> View | None:
        try:
            return _view(work, s, 180.0 * k / count, tilt, config, name, w, h)
        except ImageError:  # a view of a nearly blank image can have no features
            return None

    # OpenCV releases the GIL: the views are extracted side by side
    with ThreadPoolExecutor(max(1, min(count, os.cpu_count() or 1))) as pool:
        return tuple(v for v in pool.map(view, range(count)) if v is not None)


def extract_views(source: str | os.PathLike | bytes, config: FeatureConfig, count: int,
                  whole: WholeImage | None = None) -> Features:
    """Features of one image given as a path or as encoded bytes, with ``count`` affine views
    (0: none, as :func:`~vocabtree.features.extract`) and its whole-image descriptor when
    ``whole`` is given."""
    name = source_name(source)
    return gray_views(decode(read_bytes(source), name, config.max_pixels), config, count, whole, name)


def gray_views(gray: np.ndarray, config: FeatureConfig, count: int, whole: WholeImage | None = None,
               name: object = "<image>") -> Features:
    """Features of a decoded 8-bit gray image with ``count`` affine views and, given ``whole``,
    its whole-image descriptor: what :func:`extract_views` gives once the image is decoded."""
    feats = replace(extract_gray(gray, config, name), views=affine_views(gray, config, count, name=name))
    return described(feats, gray, whole)
