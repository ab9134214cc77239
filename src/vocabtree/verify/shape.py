"""Feature shape in verification (Philbin et al. 2007, "fast spatial matching").

A SIFT, ORB, BRISK or AKAZE feature has a scale and an orientation, so one correspondence
already fixes a similarity transform. Hypotheses from single correspondences need one inlier,
not four (a homography) or seven (a fundamental matrix), so they find the model where random
sampling of minimal sets does not: at 10 % inliers, 500 samples of four draw an all-inlier set
with probability 5 %. The best hypothesis is refined (affine, then homography) on its
consensus, as LO-RANSAC refines a sample's model.

The same shapes check an inlier: a homography predicts the rotation and scale change at every
point (its Jacobian), and a true correspondence agrees with them where a random one, which
happens to fall near the transferred point, rarely does.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import kernels
from ..config import VerifyConfig
from .geometry import homogeneous, homography_sq


@dataclass(frozen=True)
class Shapes:
    """Per tentative match: log of the scale change and rotation (radians) from query to
    candidate, both NaN where a feature's shape is unknown."""

    log_scale: np.ndarray
    rotation: np.ndarray

    @property
    def known(self) -> np.ndarray:
        return np.isfinite(self.log_scale) & np.isfinite(self.rotation)


def shapes(size_q: np.ndarray, angle_q: np.ndarray, size_d: np.ndarray, angle_d: np.ndarray) -> Shapes:
    """Scale change and rotation of each match from the two features' sizes (work pixels) and
    angles (degrees); a size <= 0 or a negative angle (OpenCV's "none") is unknown."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ls = np.log(np.where((size_q > 0) & (size_d > 0), size_d / size_q, np.nan))
    ok = (angle_q >= 0) & (angle_d >= 0)
    rot = np.where(ok, np.radians(angle_d.astype(np.float64) - angle_q), np.nan)
    return Shapes(ls.astype(np.float64), _wrap(rot))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def local_similarity(h: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log scale and rotation of homography ``h`` at points ``p`` (from its Jacobian)."""
    x, y, w = homogeneous(h, p)
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    u, v = x / w, y / w
    # J = (H[:2, :2] - u h3[:2]) / w
    j00 = (h[0, 0] - u * h[2, 0]) / w
    j01 = (h[0, 1] - u * h[2, 1]) / w
    j10 = (h[1, 0] - v * h[2, 0]) / w
    j11 = (h[1, 1] - v * h[2, 1]) / w
    det = np.abs(j00 * j11 - j01 * j10)
    with np.errstate(divide="ignore"):
        ls = 0.5 * np.log(np.maximum(det, 1e-300))
    return ls, np.arctan2(j10 - j01, j00 + j11)


def agrees(h: np.ndarray, p: np.ndarray, s: Shapes, cfg: VerifyConfig) -> np.ndarray:
    """Whether each match's own rotation and scale agree with what ``h`` predicts at its query
    point (True where its shape is unknown)."""
    _, tr, ts = _tolerances(cfg)
    ls, rot = local_similarity(h, p)
    with np.errstate(invalid="ignore"):
        ok = (np.abs(_wrap(s.rotation - rot)) <= tr) & (np.abs(s.log_scale - ls) <= ts)
    return ok | ~s.known


def hypothesis(p: np.ndarray, r: np.ndarray, s: Shapes, cfg: VerifyConfig) -> tuple[np.ndarray, float]:
    """Consensus (boolean mask) and rotation of the best similarity that a single correspondence
    defines (every match, and rotation NaN, when no shape is known). Up to ``max_hypotheses``
    correspondences are tried, evenly spread over the matches."""
    known = np.flatnonzero(s.known)
    if len(known) == 0:
        return np.ones(len(p), bool), float("nan")
    spread = np.linspace(0, len(known) - 1, min(len(known), cfg.max_hypotheses)).astype(np.int64)
    hyps = known[np.unique(spread)]
    tol, tr, ts = _tolerances(cfg)
    ls = np.where(s.known, s.log_scale, 1e9)  # unknown shapes never vote
    rot = np.where(s.known, s.rotation, 0.0)
    p, r = np.ascontiguousarray(p, np.float64), np.ascontiguousarray(r, np.float64)
    m = int(hyps[np.argmax(kernels.similarity_votes(p, r, ls, rot, hyps, tol * tol, tr, ts))])
    sc, t = np.exp(s.log_scale[m]), s.rotation[m]
    e = (p - p[m]) @ (sc * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])).T + r[m] - r
    with np.errstate(invalid="ignore"):
        inl = ((e**2).sum(axis=1) <= tol * tol) & (np.abs(_wrap(s.rotation - t)) <= tr) \
            & (np.abs(s.log_scale - s.log_scale[m]) <= ts)
    return inl, float(t)


def turned(s: Shapes, rotation: float, cfg: VerifyConfig) -> np.ndarray:
    """Matches whose rotation is within ``shape_rotation`` of ``rotation``, and those of unknown
    shape (all of them when ``rotation`` is NaN): a scene seen from two viewpoints turns its
    features alike, a random match turns them anyhow."""
    if not np.isfinite(rotation):
        return np.ones(len(s.rotation), bool)
    with np.errstate(invalid="ignore"):
        return (np.abs(_wrap(s.rotation - rotation)) <= _tolerances(cfg)[1]) | ~s.known


def refine(p: np.ndarray, r: np.ndarray, s: Shapes, seed: np.ndarray, cfg: VerifyConfig,
           rounds: int = 4) -> np.ndarray | None:
    """LO step on a hypothesis's consensus ``seed``: an affine fit (least median of squares),
    counted within half the hypothesis tolerance, then homographies refitted by least squares
    on their own inliers (``threshold``, shapes agreeing). None without shapes or consensus."""
    if seed.sum() < 3 or not s.known.any():
        return None
    a = cv2.estimateAffine2D(p[seed], r[seed], method=cv2.LMEDS)[0] if seed.sum() >= 6 else None
    if a is None:
        a = np.linalg.lstsq(np.c_[p[seed], np.ones(seed.sum())], r[seed], rcond=None)[0].T
    h = np.vstack([a, [0, 0, 1]]).astype(np.float64)
    tol = _tolerances(cfg)[0]
    u, v, _ = homogeneous(h, p)  # the affine map: w = 1
    inl = ((u - r[:, 0]) ** 2 + (v - r[:, 1]) ** 2 <= (tol / 2) ** 2) & agrees(h, p, s, cfg)
    for _ in range(rounds):
        if inl.sum() < 4:
            break
        fit, _ = cv2.findHomography(p[inl], r[inl], 0)
        if fit is None:
            break
        h = fit
        new = (homography_sq(h, p, r) <= cfg.threshold**2 / 2) & agrees(h, p, s, cfg)
        if (new == inl).all():
            break
        inl = new
    return h


def _tolerances(cfg: VerifyConfig) -> tuple[float, float, float]:
    """Hypothesis transfer tolerance (detection pixels), rotation (radians), log scale."""
    return cfg.hypothesis_tolerance, np.radians(cfg.shape_rotation), np.log(cfg.shape_scale)
