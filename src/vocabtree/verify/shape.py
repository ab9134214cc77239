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
from .geometry import homogeneous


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


def check(h: np.ndarray, p: np.ndarray, r: np.ndarray, s: Shapes,
          cfg: VerifyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each match's squared 4-D distance to homography ``h``, and whether its own rotation and
    scale change agree with what ``h`` predicts at its query point (its Jacobian; True where
    its shape is unknown)."""
    _, tr, ts = _tolerances(cfg)
    return kernels.homography_check(np.asarray(h, np.float64), p, r, s.log_scale, s.rotation, tr, ts)


def hypothesis(p: np.ndarray, r: np.ndarray, s: Shapes, cfg: VerifyConfig) -> tuple[np.ndarray, float]:
    """Consensus (boolean mask) and rotation of the best similarity that a single correspondence
    defines (every match, and rotation NaN, when no shape is known). Up to ``max_hypotheses``
    correspondences are tried, evenly spread over the matches (:func:`kernels.best_similarity`)."""
    tol, tr, ts = _tolerances(cfg)
    inl, m = kernels.best_similarity(np.ascontiguousarray(p, np.float64), np.ascontiguousarray(r, np.float64),
                                     s.log_scale, s.rotation, cfg.max_hypotheses, tol * tol, tr, ts)
    return inl, float(s.rotation[m]) if m >= 0 else float("nan")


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
    inl = ((u - r[:, 0]) ** 2 + (v - r[:, 1]) ** 2 <= (tol / 2) ** 2) & check(h, p, r, s, cfg)[1]
    for _ in range(rounds):
        fit, ok = kernels.fit_homography(p, r, inl)
        if not ok:
            break
        h = fit
        e2, agree = check(h, p, r, s, cfg)
        new = (e2 <= cfg.threshold**2 / 2) & agree
        if (new == inl).all():
            break
        inl = new
    return h


def _tolerances(cfg: VerifyConfig) -> tuple[float, float, float]:
    """Hypothesis transfer tolerance (detection pixels), rotation (radians), log scale."""
    return cfg.hypothesis_tolerance, np.radians(cfg.shape_rotation), np.log(cfg.shape_scale)
