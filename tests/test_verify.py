"""Geometric verification: the matching kernel, model fitting and selection, re-ranking."""

from __future__ import annotations

import numpy as np
import pytest
import reference

from vocabtree import kernels
from vocabtree.errors import ParameterError
from vocabtree.eval import corner_error
from vocabtree.features import extractor
from vocabtree.verify import Side, Verification, VerifyConfig, rerank, verify_pair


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


def _pair(rng, xy_q, xy_d, n_out, q_scale=1.0, d_scale=1.0, size=(640, 480)):
    """Sides whose first len(xy_q) features correspond; n_out random features on each side."""
    n = len(xy_q)
    desc = _descriptors(rng, n)
    q_desc = np.concatenate([desc, _descriptors(rng, n_out)])
    d_desc = np.concatenate([desc + rng.normal(0, 1, desc.shape).astype(np.float32),
                             _descriptors(rng, n_out)])
    w, h = size
    q_xy = np.concatenate([xy_q, rng.random((n_out, 2)) * [w, h]]).astype(np.float32)
    d_xy = np.concatenate([xy_d, rng.random((n_out, 2)) * [w, h]]).astype(np.float32)
    nodes = np.zeros(n + n_out, np.int32)  # one node: matching is by descriptor alone
    return (Side(q_xy, extractor("sift").storable(q_desc), nodes, q_scale),
            Side(d_xy, extractor("sift").storable(d_desc), nodes, d_scale))


def _apply(h, xy):
    p = np.c_[xy, np.ones(len(xy))] @ h.T
    return p[:, :2] / p[:, 2:]


TRUE_H = np.array([[0.9, 0.15, 30.0], [-0.1, 1.05, 12.0], [2e-4, 1e-4, 1.0]])


def test_planar_scene_gives_the_homography():
    rng = np.random.default_rng(0)
    xy = rng.random((150, 2)) * [600, 440] + 20
    q, d = _pair(rng, xy, _apply(TRUE_H, xy) + rng.normal(0, 0.3, (150, 2)), n_out=100)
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
                 q_scale=4.0, size=(160, 120))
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


def test_unrelated_images_are_not_verified():
    rng = np.random.default_rng(4)
    q, d = _pair(rng, np.zeros((0, 2)), np.zeros((0, 2)), n_out=400)
    v = verify_pair(q, d, VerifyConfig())
    assert not v.verified


def test_too_few_matches_fit_nothing():
    rng = np.random.default_rng(5)
    xy = rng.random((10, 2)) * 600
    q, d = _pair(rng, xy, xy + 3, n_out=0)
    v = verify_pair(q, d, VerifyConfig())
    assert not v.verified and v.model is None and v.matches == 10 and v.inliers == 0


def test_rerank_verified_first_by_inliers_then_error_then_score_order():
    def ver(ok, n, err):
        return Verification(ok, n, "homography", np.eye(3), err, n, np.zeros((0, 2), np.int64))

    results = {1: ver(False, 5, 1.0), 2: ver(True, 30, 1.0), 3: ver(True, 30, 0.5), 4: ver(True, 80, 2)}
    assert rerank([1, 2, 3, 4, 5], results) == [4, 3, 2, 1, 5]
    assert rerank([7, 8], {}) == [7, 8]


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
