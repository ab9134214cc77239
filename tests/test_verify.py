"""Geometric verification: the matching kernel, model fitting and selection, re-ranking."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import reference

from vocabtree import kernels
from vocabtree.errors import ParameterError
from vocabtree.eval import corner_error
from vocabtree.features import extractor
from vocabtree.verify import Side, Verification, VerifyConfig, contrast, contrast_floor, rerank, verify_pair
from vocabtree.verify.models import symmetric_fit
from vocabtree.verify.rerank import spatial_score


@pytest.mark.parametrize("binary", [False, True])
def test_match_kernel_matches_reference(binary):
    rng = np.random.default_rng(3)
    for trial in range(5):
        nq, nd, dim = 120, 150, (32 if binary else 16)
        if binary:
            qd = rng.integers(0, 256, (nq, dim), dtype=np.uint8)
            dd = rng.integers(0, 256, (nd, dim), dtype=np.uint8)
        else:  # integer-valued, as stored SIFT: float32 sums are exact, ties are real
            qd = rng.integers(0, 8, (nq, dim)).astype(np.float32)
            dd = rng.integers(0, 8, (nd, dim)).astype(np.float32)
        dd[:40] = qd[:40]  # some exact correspondences
        qn = rng.integers(0, 6, nq).astype(np.int32)
        dn = rng.integers(0, 6, nd).astype(np.int32)
        dn[:40] = qn[:40]
        ratio = 0.8 if binary else 0.64
        qo, do = np.argsort(qn, kind="stable"), np.argsort(dn, kind="stable")
        fn = kernels.match
        qi, di = fn(qd, qo, qn[qo], dd, do, dn[do], np.float32(ratio))
        ri, rj = reference.match(qd, qn, dd, dn, ratio, binary)
        np.testing.assert_array_equal(qi, ri)
        np.testing.assert_array_equal(di, rj)
        if trial == 0:
            assert len(qi) >= 20


def test_margins_against_match_codes_match_as_the_definition():
    """A compact store's verification: the query's float margins against stored 128-bit codes."""
    rng = np.random.default_rng(11)
    for trial in range(5):
        nq, nd = 100, 130
        margins = rng.integers(-6, 7, (nq, 128)).astype(np.float32)  # integers: exact sums, real ties
        codes = rng.integers(0, 2**63, (nd, 2), dtype=np.uint64)
        codes[:30] = np.packbits(margins[:30] > 0, axis=1, bitorder="little").view("<u8").reshape(30, 2)
        qn = rng.integers(0, 5, nq).astype(np.int32)
        dn = rng.integers(0, 5, nd).astype(np.int32)
        dn[:30] = qn[:30]
        qo, do = np.argsort(qn, kind="stable"), np.argsort(dn, kind="stable")
        qi, di = kernels.match(margins, qo, qn[qo], codes, do, dn[do], np.float32(0.9))
        ri, rj = reference.match(margins, qn, codes, dn, 0.9, False)
        np.testing.assert_array_equal(qi, ri)
        np.testing.assert_array_equal(di, rj)
        if trial == 0:
            assert len(qi) >= 20


def test_match_kernel_empty_and_disjoint_nodes():
    d = np.zeros((3, 4), np.float32)
    order = np.arange(3)
    qi, di = kernels.match(d, order, np.array([0, 0, 0], np.int32), d, order,
                               np.array([1, 1, 1], np.int32), np.float32(0.8))
    assert len(qi) == len(di) == 0
    qi, _ = kernels.match(d[:0], order[:0], np.zeros(0, np.int32), d, order,
                              np.zeros(3, np.int32), np.float32(0.8))
    assert len(qi) == 0


def _descriptors(rng, n):
    return rng.integers(0, 120, (n, 128)).astype(np.float32)


def _pair(rng, xy_q, xy_d, n_out, q_scale=1.0, d_scale=1.0, size=(640, 480), h=None):
    """Sides whose first len(xy_q) features correspond; n_out random features on each side.
    Corresponding features turn and grow as homography ``h`` does where they are (as a detector
    would find them); without ``h`` their shape is unknown (OpenCV's angle -1)."""
    n = len(xy_q)
    desc = _descriptors(rng, n)
    q_desc = np.concatenate([desc, _descriptors(rng, n_out)])
    d_desc = np.concatenate([desc + rng.normal(0, 1, desc.shape).astype(np.float32),
                             _descriptors(rng, n_out)])
    w, ht = size
    q_xy = np.concatenate([xy_q, rng.random((n_out, 2)) * [w, ht]]).astype(np.float32)
    d_xy = np.concatenate([xy_d, rng.random((n_out, 2)) * [w, ht]]).astype(np.float32)
    nodes = np.zeros(n + n_out, np.int32)  # one node: matching is by descriptor alone
    q_size = rng.uniform(2, 20, n + n_out).astype(np.float32)
    q_angle = rng.uniform(0, 360, n + n_out).astype(np.float32)
    d_size = rng.uniform(2, 20, n + n_out).astype(np.float32)
    d_angle = rng.uniform(0, 360, n + n_out).astype(np.float32)
    if h is None:
        q_angle[:n] = d_angle[:n] = -1
    else:
        log_scale, rotation = reference.local_similarity(h, xy_q.astype(np.float64))
        d_size[:n] = q_size[:n] * np.exp(log_scale) * rng.uniform(0.9, 1.1, n)
        d_angle[:n] = (q_angle[:n] + np.degrees(rotation) + rng.normal(0, 5, n)) % 360
    return (Side(q_xy, extractor("sift").storable(q_desc), nodes, q_scale, q_size, q_angle),
            Side(d_xy, extractor("sift").storable(d_desc), nodes, d_scale, d_size, d_angle))


def _apply(h, xy):
    p = np.c_[xy, np.ones(len(xy))] @ h.T
    return p[:, :2] / p[:, 2:]


TRUE_H = np.array([[0.9, 0.15, 30.0], [-0.1, 1.05, 12.0], [2e-4, 1e-4, 1.0]])


def test_planar_scene_gives_the_homography():
    rng = np.random.default_rng(0)
    xy = rng.random((150, 2)) * [600, 440] + 20
    q, d = _pair(rng, xy, _apply(TRUE_H, xy) + rng.normal(0, 0.3, (150, 2)), n_out=100, h=TRUE_H)
    v = verify_pair(q, d, VerifyConfig())
    assert v.verified and v.model == "homography"
    assert 140 <= v.inliers <= 160
    assert corner_error(v.matrix, TRUE_H, 640, 480) < 1.0
    true_pairs = (v.pairs[:, 0] == v.pairs[:, 1]) & (v.pairs[:, 0] < 150)
    assert true_pairs.mean() > 0.95


def test_matrix_maps_original_pixels_whatever_the_detection_scale():
    # a 160x120 query detected at 4x, a 640x480 result at 1x: the matrix is in original pixels
    rng = np.random.default_rng(1)
    small = rng.random((120, 2)) * [150, 110] + 5
    h = np.array([[4.0, 0.0, 10.0], [0.0, 4.0, 5.0], [0.0, 0.0, 1.0]])
    q, d = _pair(rng, small, _apply(h, small) + rng.normal(0, 0.5, (120, 2)), n_out=60,
                 q_scale=4.0, size=(160, 120), h=h)
    v = verify_pair(q, d, VerifyConfig())
    assert v.verified and v.model == "homography"
    assert corner_error(v.matrix, h, 160, 120) < 1.0


def test_general_scene_gives_the_fundamental_matrix():
    rng = np.random.default_rng(2)
    n = 200
    pts = np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(4, 20, n)]  # deep scene
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    a = 0.2
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([1.5, 0.2, 0.3])

    def project(x):
        p = x @ k.T
        return p[:, :2] / p[:, 2:]

    xy_q = project(pts)
    xy_d = project(pts @ rot.T + t) + rng.normal(0, 0.3, (n, 2))
    q, d = _pair(rng, xy_q, xy_d, n_out=80)
    v = verify_pair(q, d, VerifyConfig())
    assert v.model == "fundamental" and v.verified
    assert v.inliers >= 0.9 * n
    # x_d^T F x_q = 0 for the true correspondences, in original pixels
    e = np.abs(np.sum(np.c_[xy_d, np.ones(n)] * (np.c_[xy_q, np.ones(n)] @ v.matrix.T), axis=1))
    line = np.linalg.norm((np.c_[xy_q, np.ones(n)] @ v.matrix.T)[:, :2], axis=1)
    assert np.median(e / line) < 1.0


def test_similarity_votes_match_reference():
    rng = np.random.default_rng(7)
    for n in (1, 40, 300):
        p, r = rng.random((n, 2)) * 600, rng.random((n, 2)) * 600
        r[: n // 2] = p[: n // 2] * 1.3 + 20  # half of them agree on one similarity
        log_scale = rng.normal(0, 0.5, n)
        rotation = rng.uniform(-np.pi, np.pi, n)
        log_scale[: n // 2], rotation[: n // 2] = np.log(1.3), 0.1
        hyps = np.arange(0, n, 3, dtype=np.int64)
        args = (p, r, log_scale, rotation, hyps, 30.0**2, np.radians(30), np.log(2))
        np.testing.assert_array_equal(kernels.similarity_votes(*args), reference.similarity_votes(*args))


def test_best_similarity_matches_reference():
    rng = np.random.default_rng(11)
    for n, cap in ((1, 300), (40, 300), (300, 300), (500, 120)):
        p, r = rng.random((n, 2)) * 600, rng.random((n, 2)) * 600
        r[: n // 3] = p[: n // 3] * 1.3 + 20  # a third of them agree on one similarity
        log_scale, rotation = rng.normal(0, 0.5, n), rng.uniform(-np.pi, np.pi, n)
        log_scale[: n // 3], rotation[: n // 3] = np.log(1.3), 0.1
        log_scale[n // 2:: 7] = np.nan  # unknown shapes neither vote nor count
        args = (p, r, log_scale, rotation, cap, 30.0**2, np.radians(30), np.log(2))
        inl, m = kernels.best_similarity(*args)
        ref_inl, ref_m = reference.best_similarity(*args)
        assert m == ref_m
        np.testing.assert_array_equal(inl, ref_inl)
    inl, m = kernels.best_similarity(p, r, np.full(len(p), np.nan), rotation, 300, 900.0, 0.5, 0.7)
    assert m == -1 and inl.all()


def test_homography_kernels_match_reference():
    rng = np.random.default_rng(12)
    for _ in range(5):
        h = TRUE_H + rng.normal(0, 1e-3, (3, 3)) * [[1, 1, 100], [1, 1, 100], [1e-3, 1e-3, 0]]
        p = (rng.random((200, 2)) * 600).astype(np.float32)
        r = (_apply(h, p) + rng.normal(0, 2, (200, 2))).astype(np.float32)
        log_scale, rotation = rng.normal(0, 0.3, 200), rng.uniform(-np.pi, np.pi, 200)
        rotation[::9] = np.nan
        e2, ok = kernels.homography_check(h, p, r, log_scale, rotation, 0.5, 0.7)
        ref_e2, ref_ok = reference.homography_check(h, p.astype(np.float64), r.astype(np.float64),
                                                    log_scale, rotation, 0.5, 0.7)
        np.testing.assert_allclose(e2, ref_e2, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(ok, ref_ok)
        mask = rng.random(200) < 0.6
        fit, good = kernels.fit_homography(p, r, mask)
        ref = reference.fit_homography(p[mask].astype(np.float64), r[mask].astype(np.float64))
        assert good
        np.testing.assert_allclose(_apply(fit, p), _apply(ref, p), atol=1e-6)
    exact = _apply(TRUE_H, p[:4].astype(np.float64))
    np.testing.assert_allclose(kernels.fit_homography(p[:4], exact, np.ones(4, bool))[0], TRUE_H, rtol=1e-6)
    for degenerate in (np.zeros((6, 2)), np.c_[np.arange(6.0), 2 * np.arange(6.0)], p[:3]):
        assert not kernels.fit_homography(degenerate, r[: len(degenerate)], np.ones(len(degenerate), bool))[1]
    # a singular model has no backward transfer: no match is within any distance of it
    assert np.isinf(kernels.homography_check(np.zeros((3, 3)), p, r, log_scale, rotation, 0.5, 0.7)[0]).all()


def test_local_similarity_is_the_homographys_jacobian():
    rng = np.random.default_rng(8)
    xy = rng.random((20, 2)) * 600
    log_scale, rotation = reference.local_similarity(TRUE_H, xy)
    eps = 1e-4
    for k, (x, y) in enumerate(xy):
        j = np.c_[(_apply(TRUE_H, [[x + eps, y]]) - _apply(TRUE_H, [[x - eps, y]]))[0],
                  (_apply(TRUE_H, [[x, y + eps]]) - _apply(TRUE_H, [[x, y - eps]]))[0]] / (2 * eps)
        assert log_scale[k] == pytest.approx(0.5 * np.log(abs(np.linalg.det(j))), abs=1e-6)
        assert rotation[k] == pytest.approx(np.arctan2(j[1, 0] - j[0, 1], j[0, 0] + j[1, 1]), abs=1e-6)


def test_few_inliers_among_many_outliers_are_found_by_their_shapes():
    """20 true correspondences among 300 matches (6 %): four-point samples of them are all
    inliers once in 10^5 draws, but one correspondence with its scale and orientation is a
    hypothesis; the random ones, whose shapes disagree, do not count."""
    rng = np.random.default_rng(9)
    xy = rng.random((20, 2)) * [600, 440] + 20
    q, d = _pair(rng, xy, _apply(TRUE_H, xy) + rng.normal(0, 0.3, (20, 2)), n_out=280, h=TRUE_H)
    v = verify_pair(q, d, VerifyConfig())
    assert v.verified and v.model == "homography" and 18 <= v.inliers <= 22
    assert corner_error(v.matrix, TRUE_H, 640, 480) < 3.0
    # the best similarity hypothesis gathered most of them (a homography is not a similarity)
    assert VerifyConfig().min_consensus <= v.consensus <= v.inliers


def _outcome(ok: bool, inliers: int, err: float = 1.0, consensus: int = 0) -> Verification:
    """A homography outcome as verify_pair reports it, for the ranking rules."""
    return Verification(ok, inliers, "homography", np.eye(3), err, 100, np.zeros((0, 2), np.int64), consensus)


def test_contrast_asks_candidates_to_stand_out_from_the_others():
    def ver(n):
        return _outcome(n >= 12, n)

    def judged(counts):
        tried = {i: ver(n) for i, n in enumerate(counts)}
        return contrast(tried, contrast_floor(tried, VerifyConfig()))

    photos = judged([40, 13, 3, 4, 2, 5, 3, 4])
    assert [v.verified for v in photos.values()] == [True, True] + [False] * 6
    # a corridor whose places all look alike: 12-16 inliers everywhere, none stands out
    assert not any(v.verified for v in judged([16, 14, 12, 13, 15, 12, 14, 13]).values())
    # near-duplicates all verify: the bar never exceeds contrast_cap
    assert all(v.verified for v in judged([300, 280, 310, 290]).values())
    assert contrast_floor({0: ver(16), 1: ver(14)}, VerifyConfig()) is None
    assert all(v.verified for v in judged([16, 14]).values())
    # a floor set by one query's candidates applies to more of them (those expansion lifts)
    assert [v.verified for v in contrast({0: ver(13), 1: ver(40)}, 14.0).values()] == [False, True]


def test_unrelated_images_are_not_verified():
    rng = np.random.default_rng(4)
    q, d = _pair(rng, np.zeros((0, 2)), np.zeros((0, 2)), n_out=400)
    v = verify_pair(q, d, VerifyConfig())
    assert not v.verified and v.consensus < VerifyConfig().min_consensus


def test_too_few_matches_fit_nothing():
    rng = np.random.default_rng(5)
    xy = rng.random((10, 2)) * 600
    q, d = _pair(rng, xy, xy + 3, n_out=0)
    v = verify_pair(q, d, VerifyConfig())
    assert not v.verified and v.model is None and v.matches == 10 and v.inliers == 0


def test_rerank_verified_first_by_inliers_then_error_then_spatial_score_then_order():
    ver = _outcome

    results = {1: ver(False, 5, 1.0, 5), 2: ver(True, 30, 1.0), 3: ver(True, 30, 0.5), 4: ver(True, 80, 2),
               6: ver(False, 9, 1.0, 29), 7: ver(False, 0, 1.0, 0)}
    scores = {1: 0.5, 6: 0.3, 7: 0.9}
    # 6 has less score but more consensus: 0.3 ln 30 > 0.5 ln 6; 7 has no consensus at all
    assert rerank([7, 1, 2, 3, 4, 5, 6], results, scores) == [4, 3, 2, 6, 1, 7, 5]
    assert rerank([7, 8], {}, {}) == [7, 8]
    # expansion: a tried candidate the expanded query no longer scores ranks last of the tried
    kl = {1: ver(False, 5, 1.0, 5), 6: ver(False, 9, 1.0, 9)}
    assert rerank([9, 1], kl, {1: -3.0}) == [1, 6, 9]


def test_spatial_score_orders_similarities_and_dissimilarities_alike():
    assert spatial_score(0.5, 9) > spatial_score(0.5, 3) > spatial_score(0.5, 0) == 0
    assert spatial_score(-2.0, 9) > spatial_score(-2.0, 3) > spatial_score(-2.0, 0)
    assert spatial_score(-2.0, 0) == float("-inf")


def test_storable_descriptors():
    sift = np.array([[0.0, 3.0, 255.0, 17.0]], np.float32)
    np.testing.assert_array_equal(extractor("sift").storable(sift), [[0, 3, 255, 17]])
    root = np.array([[0.0, 0.5, 1.0]], np.float32)
    np.testing.assert_array_equal(extractor("rootsift").storable(root), [[0, 128, 255]])
    orb = np.array([[1, 2, 250]], np.uint8)
    assert extractor("orb").storable(orb).dtype == np.uint8
    np.testing.assert_array_equal(extractor("orb").storable(orb), orb)


@pytest.mark.parametrize("kw", [{"ratio": 0}, {"ratio": 1.5}, {"threshold": 0}, {"min_inliers": 3},
                                {"planar_ratio": 0}, {"match_levels": -1}])
def test_bad_config(kw):
    with pytest.raises(ParameterError):
        VerifyConfig(**kw)


@pytest.mark.parametrize("shifted", [False, True])
def test_guided_match_kernel_matches_reference(shifted):
    rng = np.random.default_rng(5)
    nq, nd = 80, 90
    proj = rng.random((nq, 2)) * 60
    proj[3] = np.nan  # a point the model sends to infinity
    dxy = rng.random((nd, 2)) * 60
    qnode, dnode = rng.integers(0, 3, nq).astype(np.int32), rng.integers(0, 3, nd).astype(np.int32)
    by_x = np.argsort(dxy[:, 0], kind="stable")
    none = np.zeros((1, 1), np.float32)
    if shifted:  # rotated query descriptors against codes around their own node centres
        rq = rng.standard_normal((nq, 128)).astype(np.float32)
        off = rng.standard_normal((nd, 128)).astype(np.float32) * 0.3
        codes = reference_codes(rng.standard_normal((nd, 128)) > 0)
        qd, dd = rq, codes
        dist = np.stack([reference.margin_distances(rq - off[j], codes[j:j + 1])[:, 0] for j in range(nd)], 1)
        same = np.ones((nq, nd), bool)
        got = kernels.guided_match(proj, dxy, by_x, 8.0, qd, qnode, dd, dnode, False, np.float32(0.8),
                                   rq, off, np.arange(nd), True)
    else:
        qd, dd = _descriptors(rng, nq), _descriptors(rng, nd)
        dist = reference.distances(qd, dd)
        same = qnode[:, None] == dnode[None, :]
        got = kernels.guided_match(proj, dxy, by_x, 8.0, qd, qnode, dd, dnode, True, np.float32(0.64),
                                   none, none, np.zeros(nd, np.int64), False)
    want = reference.guided_match(proj, dxy, 8.0, dist, same, 0.8 if shifted else 0.64)
    assert len(want[0]) >= 8
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def reference_codes(bits: np.ndarray) -> np.ndarray:
    return np.packbits(bits, axis=1, bitorder="little").view("<u8").astype(np.uint64)


def test_symmetric_fit_kernel_matches_reference():
    rng = np.random.default_rng(8)
    for n in (8, 50, 300):
        xy = rng.random((n, 2)) * [600, 440] + 20
        r = _apply(TRUE_H, xy) + rng.normal(0, 1.0, (n, 2))
        start = TRUE_H + np.diag([0.02, -0.01, 0])
        np.testing.assert_allclose(kernels.symmetric_fit(start, xy, r, 10),
                                   reference.symmetric_fit(start, xy, r), rtol=1e-6, atol=1e-9)


def test_symmetric_fit_recovers_the_homography_from_both_sides_noise():
    rng = np.random.default_rng(2)
    xy = rng.random((200, 2)) * [600, 440] + 20
    r = _apply(TRUE_H, xy)
    exact = symmetric_fit(np.eye(3), xy, r)
    assert corner_error(exact, TRUE_H, 640, 480) < 1e-4
    noisy_p, noisy_r = xy + rng.normal(0, 0.5, xy.shape), r + rng.normal(0, 0.5, r.shape)
    start = TRUE_H + np.diag([0.01, -0.01, 0])
    fitted = symmetric_fit(start, noisy_p, noisy_r)
    forward = cv2.findHomography(noisy_p, noisy_r, 0)[0]
    assert corner_error(fitted, TRUE_H, 640, 480) < min(0.5, corner_error(forward, TRUE_H, 640, 480) + 0.05)
    assert symmetric_fit(start, xy[:5], r[:5]) is start  # too few matches: unchanged


def test_guided_matching_rounds_settle_where_the_matches_no_longer_change():
    """From a model a few pixels off, one round of guided matching finds only the matches near
    its projections; rounds from each refitted model gather the rest, and from where they settle
    another round changes nothing."""
    from vocabtree.verify.models import _guided

    rng = np.random.default_rng(11)
    xy = rng.random((300, 2)) * [600, 440] + 20
    q, d = _pair(rng, xy, _apply(TRUE_H, xy) + rng.normal(0, 0.3, (300, 2)), n_out=100, h=TRUE_H)
    off = TRUE_H @ np.array([[1.01, 0, -2.5], [0, 0.99, 2.0], [0, 0, 1]])  # 1-6 px off
    none = (off, np.zeros(0, bool), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))
    limit = VerifyConfig().threshold ** 2 / 2

    def err(m):
        return corner_error(m, TRUE_H, 640, 480)

    assert 2.0 < err(off) < 6.0
    one = _guided(q, d, none, limit, VerifyConfig(guided_rounds=1), False)
    settled = _guided(q, d, none, limit, VerifyConfig(), False)
    assert settled[1].sum() > one[1].sum() >= 100
    assert err(settled[0]) < 0.5 * err(one[0]) and err(settled[0]) < 0.3
    again = _guided(q, d, settled, limit, VerifyConfig(guided_rounds=1), False)
    np.testing.assert_array_equal(again[3], settled[3])
    np.testing.assert_array_equal(again[4], settled[4])


def test_guided_matching_finds_what_the_ratio_test_in_the_node_dropped():
    rng = np.random.default_rng(4)
    xy = rng.random((150, 2)) * [600, 440] + 20
    q, d = _pair(rng, xy, _apply(TRUE_H, xy) + rng.normal(0, 0.3, (150, 2)), n_out=100, h=TRUE_H)
    # look-alikes of 110 true matches elsewhere in the candidate: the ratio test within the node
    # rejects those 110, a model knows where to look
    twin = np.arange(40, 150)

    def more(a: np.ndarray, extra: np.ndarray) -> np.ndarray:
        return np.concatenate([a, extra.astype(a.dtype)])

    far = rng.random((len(twin), 2)) * [640, 480]
    d = replace(d, xy=more(d.xy, far), descriptors=more(d.descriptors, d.descriptors[twin]),
                nodes=more(d.nodes, d.nodes[twin]), size=more(d.size, d.size[twin]),
                angle=more(d.angle, d.angle[twin]))
    plain = verify_pair(q, d, VerifyConfig(guided_radius=0))
    guided = verify_pair(q, d, VerifyConfig())
    assert plain.verified and guided.verified
    assert plain.inliers < 60 and guided.inliers >= 140  # the 110 with a look-alike come back
    assert guided.support == plain.inliers and guided.evidence == plain.inliers
    assert plain.support is None and plain.evidence == plain.inliers
    assert corner_error(guided.matrix, TRUE_H, 640, 480) < 0.5


def test_an_image_against_its_duplicate_draws_no_homography_samples(vocab, image_dir, tmp_path, monkeypatch):
    """When the homography refined from the best hypothesis already explains every tentative
    match (an image against its own copy), no sample can explain more: USAC is not run, and
    the outcome is the one it would have kept; another view of the scene is sampled."""
    import vocabtree.verify.models as models
    from vocabtree import Database
    from vocabtree.features import extract

    a, b = image_dir / "scene0_a.jpg", image_dir / "scene0_b.jpg"
    with Database.create(tmp_path / "db", vocab) as db:
        db.add([a], show_progress=False)
        fits: list[str] = []
        fit = models._fit
        monkeypatch.setattr(models, "_fit", lambda kind, *args: fits.append(kind) or fit(kind, *args))
        for image, sampled in ((a, False), (b, True)):
            f = extract(image, db.vocabulary.feature)
            fits.clear()
            v = db.verify(f, db.vocabulary.quantize(f.descriptors, db.config.beam), [0])[0]
            assert v.verified and v.model == "homography"
            assert ("homography" in fits) == sampled
            assert (v.support == v.matches) != sampled
