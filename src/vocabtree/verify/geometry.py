"""Geometry of verification: coordinates at detection resolution, and the squared 4-D distances
of correspondences to a homography and to a fundamental matrix."""

from __future__ import annotations

import numpy as np


def to_work(xy: np.ndarray, s: float) -> np.ndarray:
    return ((xy.astype(np.float64) + 0.5) * s - 0.5).astype(np.float32)


def to_detection(s: float) -> np.ndarray:
    """Original pixel -> detection pixel (pixel centres at integer + 0.5 scale alike)."""
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])


def transfer_sq(h: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    ph = np.c_[p, np.ones(len(p))] @ h.T
    w = ph[:, 2:3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return ((ph[:, :2] / w - r) ** 2).sum(axis=1)


def homography_sq(h: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Squared distance of each correspondence to the homography, in the joint 4-D space (about
    a quarter of the two squared transfer errors), comparable with the Sampson distance."""
    try:
        back = transfer_sq(np.linalg.inv(h), r, p)
    except np.linalg.LinAlgError:
        back = np.full(len(p), np.inf)
    return (transfer_sq(h, p, r) + back) / 4


def sampson_sq(f: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    ph = np.c_[p, np.ones(len(p))]
    rh = np.c_[r, np.ones(len(r))]
    fp = ph @ f.T
    ftr = rh @ f
    num = (rh * fp).sum(axis=1) ** 2
    den = fp[:, 0] ** 2 + fp[:, 1] ** 2 + ftr[:, 0] ** 2 + ftr[:, 1] ** 2
    return num / np.maximum(den, 1e-12)
