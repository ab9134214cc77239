"""Geometric verification: tentative matches through the tree, robust model fitting, acceptance.

1. **Tentative matches.** Features are grouped by their tree node ``match_levels`` above the leaves
   (DBoW2's direct index); inside a node, a pair is kept when the two descriptors are mutual nearest
   neighbours and pass Lowe's ratio test. Only features of the same node are compared, about a
   hundredth of brute-force matching.
2. **Models.** OpenCV's USAC with MAGSAC++ scoring fits a homography (planar scenes, pure rotation)
   and a fundamental matrix (general 3-D scenes), in the coordinates features were detected at, so
   that thresholds in pixels mean the same for every image size.
3. **Model selection** by the homography's share of the fundamental matrix's inliers (COLMAP's
   rule for "planar or panoramic" pairs): a homography that explains ``planar_ratio`` of them is
   the model, else the fundamental matrix is. A fundamental matrix always fits some random points
   as well (7 points fix it, and its constraint is 1-D), so a planar scene's homography explains
   most but not all of them; Torr's GRIC, tried first, chose the fundamental matrix for graf
   img1-img4 for that reason (docs/verification.md). The fundamental matrix is not fitted when it
   cannot change the outcome: when the homography already explains ``planar_ratio`` of all
   tentative matches, or when there are fewer tentative matches than it would need to be verified.
4. **Acceptance.** A candidate is *verified* when its chosen model has at least ``min_inliers``
   inliers. A fundamental matrix fits random correspondences far more easily than a homography,
   and more of them the more tentative matches there are, so it needs
   ``min_inliers_fundamental`` inliers that are also ``min_share_fundamental`` of the matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..config import VerifyConfig
from .matches import Side, tentative_matches


@dataclass(frozen=True, repr=False)
class Verification:
    """The outcome for one candidate. ``matrix`` maps query pixels (original resolution) to the
    candidate's; ``pairs`` are (query feature, candidate feature) index pairs of the inliers."""

    verified: bool
    inliers: int
    model: str | None
    matrix: np.ndarray | None
    error: float
    matches: int
    pairs: np.ndarray

    def __repr__(self) -> str:
        state = "verified" if self.verified else "rejected"
        return f"Verification({state}, {self.model}, {self.inliers} of {self.matches} matches)"


def _to_work(xy: np.ndarray, s: float) -> np.ndarray:
    return ((xy.astype(np.float64) + 0.5) * s - 0.5).astype(np.float32)


def _affine(s: float) -> np.ndarray:
    """Original pixel -> detection pixel (pixel centres at integer + 0.5 scale alike)."""
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])


def _transfer_sq(h: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    ph = np.c_[p, np.ones(len(p))] @ h.T
    w = ph[:, 2:3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return ((ph[:, :2] / w - r) ** 2).sum(axis=1)


def _homography_sq(h: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Squared distance of each correspondence to the homography, in the joint 4-D space (about
    a quarter of the two squared transfer errors), comparable with the Sampson distance."""
    try:
        back = _transfer_sq(np.linalg.inv(h), r, p)
    except np.linalg.LinAlgError:
        back = np.full(len(p), np.inf)
    return (_transfer_sq(h, p, r) + back) / 4


def _sampson_sq(f: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    ph = np.c_[p, np.ones(len(p))]
    rh = np.c_[r, np.ones(len(r))]
    fp = ph @ f.T
    ftr = rh @ f
    num = (rh * fp).sum(axis=1) ** 2
    den = fp[:, 0] ** 2 + fp[:, 1] ** 2 + ftr[:, 0] ** 2 + ftr[:, 1] ** 2
    return num / np.maximum(den, 1e-12)


def _fit(kind: str, p: np.ndarray, r: np.ndarray, cfg: VerifyConfig):
    try:
        if kind == "homography":
            m, mask = cv2.findHomography(p, r, cv2.USAC_MAGSAC, cfg.threshold,
                                         maxIters=cfg.max_iters, confidence=cfg.confidence)
        else:
            m, mask = cv2.findFundamentalMat(p, r, cv2.USAC_MAGSAC, cfg.threshold_fundamental,
                                             cfg.confidence, cfg.max_iters)
    except cv2.error:
        return None, None
    if m is None or m.shape != (3, 3) or mask is None:
        return None, None
    return m.astype(np.float64), mask.ravel().astype(bool)


def _refine_homography(h: np.ndarray, p: np.ndarray, r: np.ndarray, limit: float, rounds: int = 3):
    """Least squares (OpenCV: DLT, then Levenberg-Marquardt) on the correspondences within half
    the threshold, repeated: the model is counted at the threshold but fitted on the most precise
    correspondences."""
    e2 = _homography_sq(h, p, r)
    for _ in range(rounds):
        sel = e2 <= limit / 4
        if sel.sum() < 8:
            break
        refined, _ = cv2.findHomography(p[sel], r[sel], 0)
        if refined is None:
            break
        h, e2 = refined, _homography_sq(refined, p, r)
    return h, e2


def verify_pair(q: Side, d: Side, cfg: VerifyConfig, binary: bool = False) -> Verification:
    """Match ``q`` against ``d``, fit both models, choose one, decide acceptance."""
    qi, di = tentative_matches(q, d, cfg.ratio, binary)
    none = Verification(False, 0, None, None, float("inf"), len(qi), np.zeros((0, 2), np.int64))
    if len(qi) < cfg.min_inliers:
        return none  # no model could be verified
    p, r = _to_work(q.xy[qi], q.scale), _to_work(d.xy[di], d.scale)
    # both error measures are squared 4-D distances: a transfer error of t pixels, or an epipolar
    # distance of t, is a 4-D distance of t / sqrt(2)
    limits = {"homography": cfg.threshold**2 / 2, "fundamental": cfg.threshold_fundamental**2 / 2}
    fits = {}
    for kind, error in (("homography", _homography_sq), ("fundamental", _sampson_sq)):
        if kind == "fundamental" and "homography" in fits and (
            fits["homography"][1].sum() >= cfg.planar_ratio * len(qi)
            or len(qi) < cfg.min_inliers_fundamental
        ):
            break  # the homography wins whatever the fundamental matrix finds, or F cannot verify
        m, mask = _fit(kind, p, r, cfg)
        if m is not None:
            e2 = error(m, p, r)
            fits[kind] = (m, mask & (e2 <= limits[kind]), e2)
    if not fits:
        return none
    n_h = int(fits["homography"][1].sum()) if "homography" in fits else -1
    n_f = int(fits["fundamental"][1].sum()) if "fundamental" in fits else -1
    kind = "homography" if n_h >= 4 and n_h >= cfg.planar_ratio * n_f else "fundamental"
    if kind not in fits:
        return none
    m, inl, e2 = fits[kind]
    if kind == "homography":
        m, e2 = _refine_homography(m, p, r, limits[kind])
        inl = e2 <= limits[kind]
    n = int(inl.sum())
    if kind == "homography":
        verified = n >= cfg.min_inliers
    else:
        verified = n >= cfg.min_inliers_fundamental and n >= cfg.min_share_fundamental * len(qi)
    aq, ad = _affine(q.scale), _affine(d.scale)
    if kind == "homography":
        m = np.linalg.inv(ad) @ m @ aq
        m = m / m[2, 2] if abs(m[2, 2]) > 1e-12 else m
    else:
        m = ad.T @ m @ aq
        m = m / np.linalg.norm(m)
    err = float(np.sqrt(e2[inl]).mean()) if n else float("inf")
    return Verification(verified, n, kind, m, err, len(qi), np.c_[qi[inl], di[inl]])
