"""Geometry of verification: coordinates at detection resolution, and the squared 4-D distance
of correspondences to a fundamental matrix (to a homography: :func:`kernels.homography_check`)."""

from __future__ import annotations

import numpy as np

from ..features.extractors import to_detection

__all__ = ["homogeneous", "sampson_sq", "to_detection", "to_work"]


def to_work(xy: np.ndarray, s: float) -> np.ndarray:
    return ((xy.astype(np.float64) + 0.5) * s - 0.5).astype(np.float32)


def homogeneous(m: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three homogeneous coordinates of ``m @ (x, y, 1)`` for each row of ``p``."""
    x, y = p[:, 0].astype(np.float64), p[:, 1].astype(np.float64)
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2], m[1, 0] * x + m[1, 1] * y + m[1, 2],
            m[2, 0] * x + m[2, 1] * y + m[2, 2])


def sampson_sq(f: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    a, b, c = homogeneous(f, p)  # epipolar lines of p in the second image
    at, bt, _ = homogeneous(f.T, r)  # and of r in the first
    num = (r[:, 0] * a + r[:, 1] * b + c) ** 2
    den = a**2 + b**2 + at**2 + bt**2
    return num / np.maximum(den, 1e-12)
