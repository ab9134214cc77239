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
   cannot change the outcome: when the homography already explains ``planar_ratio`` of the
   matches turned alike (the only ones its inliers can be), or when there are fewer of them than
   it would need to be verified.
4. **Acceptance.** A candidate is *verified* when its chosen model has at least ``min_inliers``
   inliers. A fundamental matrix fits random correspondences far more easily than a homography,
   and more of them the more tentative matches there are, so it needs
   ``min_inliers_fundamental`` inliers that are also ``min_share_fundamental`` of the matches.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .. import kernels
from ..config import VerifyConfig
from . import shape
from .geometry import homogeneous, sampson_sq, to_detection, to_work
from .matches import Side, guided_matches, tentative_matches


@dataclass(frozen=True, repr=False)
class Verification:
    """The outcome for one candidate. ``matrix`` maps query pixels (original resolution) to the
    candidate's; ``pairs`` are (query feature, candidate feature) index pairs of the inliers;
    ``consensus`` is how many matches the best single-correspondence hypothesis gathered (all
    matches when no feature shape is known), the spatial evidence of an unverified candidate;
    ``view``: 0 when the query itself was matched, k when its k-th affine view was
    (:mod:`vocabtree.verify.views`), whose features ``pairs[:, 0]`` then index; ``query_xy``:
    the inliers' query points in the query's pixels (:meth:`query_points`); ``support``: with
    guided matching, the inliers among the tentative matches, before it (:attr:`evidence`)."""

    verified: bool
    inliers: int
    model: str | None
    matrix: np.ndarray | None
    error: float
    matches: int
    pairs: np.ndarray
    consensus: int = 0
    view: int = 0
    query_xy: np.ndarray | None = None
    support: int | None = None

    @property
    def evidence(self) -> int:
        """What re-ranking compares: the inliers among the tentative matches. Guided matching adds
        inliers in proportion to an image's texture, not to how sure the match is: ranked by its
        count, the corridor's look-alike places overtook the right ones (recall@1 0.685 -> 0.586)."""
        return self.inliers if self.support is None else self.support

    def query_points(self, xy: np.ndarray) -> np.ndarray:
        """The inliers' points in the query (``xy``: the query's own feature coordinates)."""
        return self.query_xy if self.query_xy is not None else xy[self.pairs[:, 0]]

    def __repr__(self) -> str:
        state = "verified" if self.verified else "rejected"
        return f"Verification({state}, {self.model}, {self.inliers} of {self.matches} matches)"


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


def _refine_homography(h: np.ndarray, p: np.ndarray, r: np.ndarray, s: shape.Shapes, limit: float,
                       cfg: VerifyConfig, rounds: int = 3, polish: bool = True):
    """Least squares (normalised DLT) on the correspondences within half the threshold, repeated
    until they no longer change, then once more with OpenCV's Levenberg-Marquardt polish of the
    transfer error: the model is counted at the threshold but fitted on the most precise
    correspondences (without ``polish``: no such step, when guided matching refits the model next).
    Returns the model, its squared distances and shape agreement."""
    e2, agree = shape.check(h, p, r, s, cfg)
    sel = e2 <= limit / 4
    for _ in range(rounds):
        if sel.sum() < 8:
            break
        refined, ok = kernels.fit_homography(p, r, sel)
        if not ok:
            break
        h, (e2, agree) = refined, shape.check(refined, p, r, s, cfg)
        new = e2 <= limit / 4
        if (new == sel).all():
            break
        sel = new
    polished = cv2.findHomography(p[sel], r[sel], 0)[0] if polish and sel.sum() >= 8 else None
    if polished is not None:
        h, (e2, agree) = polished, shape.check(polished, p, r, s, cfg)
    return h, e2, agree


def _guided(q: Side, d: Side, fitted: tuple, limit: float, cfg: VerifyConfig, binary: bool) -> tuple:
    """Guided matching after an accepted homography ``fitted[0]`` (detection pixels), in rounds of
    :func:`_guided_round` from the model the last one refitted, until its matches no longer
    change (at most ``guided_rounds``): the matches of one round are those near the projections
    of the model it started from, so that one round keeps much of that model's error (graf img3:
    0.78 / 1.07 / 1.08 px at seeds 0 / 1 / 2 after one round, 0.49 / 0.46 / 0.66 once they
    settle). Returns (model, inliers, squared errors, query and candidate indices of the
    matches); ``fitted``, the same tuple for the tentative matches, when no round explains more."""
    out = fitted
    for _ in range(cfg.guided_rounds):
        new = _guided_round(q, d, out, limit, cfg, binary)
        if new is out:
            break
        settled = np.array_equal(new[3], out[3]) and np.array_equal(new[4], out[4])
        out = new
        if settled:
            break
    return out


def _guided_round(q: Side, d: Side, fitted: tuple, limit: float, cfg: VerifyConfig, binary: bool) -> tuple:
    """One round of guided matching from the homography ``fitted[0]``: every query feature matched
    against the candidate's features within ``guided_radius`` of its projection, whatever node
    they share (a compact store's codes through their own node's centre), the model refitted on
    that larger consensus by :func:`symmetric_fit`. Returns the same tuple as :func:`_guided`,
    or ``fitted`` itself when the guided matches explain fewer than it does."""
    h = fitted[0]
    u, v, w = homogeneous(h, q.work_xy)
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.stack((u / w, v / w), axis=1)
    gq, gd = guided_matches(q, d, proj, cfg.guided_radius, cfg.ratio, binary)
    if len(gq) <= int(fitted[1].sum()):
        return fitted
    p, r = to_work(q.xy[gq], q.scale), to_work(d.xy[gd], d.scale)
    sh = shape.shapes(q.size[gq].astype(np.float64) * q.scale, q.angle[gq].astype(np.float64),
                      d.size[gd].astype(np.float64) * d.scale, d.angle[gd].astype(np.float64))
    e2, agree = shape.check(h, p, r, sh, cfg)
    inl = (e2 <= limit) & agree
    if inl.sum() < fitted[1].sum():
        return fitted
    m = symmetric_fit(h, p[inl].astype(np.float64), r[inl].astype(np.float64))
    e2, agree = shape.check(m, p, r, sh, cfg)
    return m, (e2 <= limit) & agree, e2, gq, gd


def symmetric_fit(h: np.ndarray, p: np.ndarray, r: np.ndarray, iterations: int = 10) -> np.ndarray:
    """The homography minimising the symmetric transfer error (each match's error mapped forwards
    in the candidate plus backwards in the query; both sides' keypoints are noisy, and a
    forward-only fit leans towards one image), refined from ``h`` (:func:`kernels.symmetric_fit`,
    Levenberg-Marquardt). Returns ``h`` when there are fewer than 8 matches."""
    if len(p) < 8:
        return h
    return kernels.symmetric_fit(np.asarray(h, np.float64), np.ascontiguousarray(p, np.float64),
                                 np.ascontiguousarray(r, np.float64), iterations)


def _homography(p: np.ndarray, r: np.ndarray, sh: shape.Shapes, seed: np.ndarray, turn: np.ndarray,
                limit: float, cfg: VerifyConfig) -> dict[str, tuple]:
    """``{"homography": (model, inliers, squared errors)}`` (empty when none was fitted): the
    best hypothesis refined (LO), and minimal samples of the matches turned alike, which have far
    fewer outliers than all matches; the one with more inliers is kept. None can have more than
    all the matches: when the refined one explains them all (an image's duplicate), the samples
    are not drawn."""
    fits: dict[str, tuple] = {}
    for sampled in (False, True):
        if fits and fits["homography"][1].sum() == len(p):
            break
        h = _fit("homography", p[turn], r[turn], cfg)[0] if sampled else shape.refine(p, r, sh, seed, cfg)
        if h is not None:
            e2, agree = shape.check(h, p, r, sh, cfg)
            inl = (e2 <= limit) & agree
            if not fits or inl.sum() > fits["homography"][1].sum():
                fits["homography"] = (h, inl, e2)
    return fits


def verify_pair(q: Side, d: Side, cfg: VerifyConfig, binary: bool = False) -> Verification:
    """Match ``q`` against ``d``, find the best single-correspondence hypothesis, fit both
    models, choose one, decide acceptance (then guided matching, :func:`_guided`)."""
    qi, di = tentative_matches(q, d, cfg.ratio, binary)
    none = Verification(False, 0, None, None, float("inf"), len(qi), np.zeros((0, 2), np.int64))
    if len(qi) < cfg.min_inliers:
        return none  # no model could be verified
    p, r = to_work(q.xy[qi], q.scale), to_work(d.xy[di], d.scale)
    sh = shape.shapes(q.size[qi].astype(np.float64) * q.scale, q.angle[qi].astype(np.float64),
                      d.size[di].astype(np.float64) * d.scale, d.angle[di].astype(np.float64))
    seed, rotation = shape.hypothesis(p, r, sh, cfg)
    # rejected before any model: the best hypothesis's consensus is what the pair reached
    consensus = int(seed.sum())
    unfit = replace(none, inliers=consensus, pairs=np.stack((qi[seed], di[seed]), axis=1),
                    consensus=consensus)
    if consensus < cfg.min_consensus:  # nothing agrees with any correspondence: unrelated
        return unfit
    # both error measures are squared 4-D distances: a transfer error of t pixels, or an epipolar
    # distance of t, is a 4-D distance of t / sqrt(2)
    limits = {"homography": cfg.threshold**2 / 2, "fundamental": cfg.threshold_fundamental**2 / 2}
    turn = shape.turned(sh, rotation, cfg)  # matches turned as the best hypothesis turns them
    fits: dict[str, tuple] = _homography(p, r, sh, seed, turn, limits["homography"], cfg)
    n_h = int(fits["homography"][1].sum()) if fits else 0
    if n_h < cfg.planar_ratio * turn.sum() and turn.sum() >= cfg.min_inliers_fundamental:
        m, _ = _fit("fundamental", p[turn], r[turn], cfg)
        if m is not None:
            e2 = sampson_sq(m, p, r)
            fits["fundamental"] = (m, (e2 <= limits["fundamental"]) & turn, e2)
    n_f = int(fits["fundamental"][1].sum()) if "fundamental" in fits else -1
    kind = "homography" if n_h >= 4 and n_h >= cfg.planar_ratio * n_f else "fundamental"
    if kind not in fits:
        return unfit
    m, inl, e2 = fits[kind]
    if kind == "homography":
        m, e2, agree = _refine_homography(m, p, r, sh, limits[kind], cfg, polish=cfg.guided_radius <= 0)
        inl = (e2 <= limits[kind]) & agree
    n = int(inl.sum())
    if kind == "homography":
        verified = n >= cfg.min_inliers
    else:
        verified = n >= cfg.min_inliers_fundamental and n >= cfg.min_share_fundamental * len(qi)
    matches, support = len(qi), None
    if verified and kind == "homography" and cfg.guided_radius > 0:
        support = n
        m, inl, e2, qi, di = _guided(q, d, (m, inl, e2, qi, di), limits[kind], cfg, binary)
        n = int(inl.sum())
    err = float(np.sqrt(e2[inl]).mean()) if n else float("inf")
    return Verification(verified, n, kind, _in_pixels(m, kind, q, d), err, matches,
                        np.stack((qi[inl], di[inl]), axis=1), consensus, support=support)


def _in_pixels(m: np.ndarray, kind: str, q: Side, d: Side) -> np.ndarray:
    """A model fitted at detection resolution, in the two images' original pixels."""
    aq, ad = to_detection(q.scale), to_detection(d.scale)
    if kind == "homography":
        m = np.linalg.inv(ad) @ m @ aq
        return m / m[2, 2] if abs(m[2, 2]) > 1e-12 else m
    m = ad.T @ m @ aq
    return m / np.linalg.norm(m)
