"""Affine views of a query (ASIFT's tilts) and verification through them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import textured

from vocabtree import Database, FeatureConfig, ParameterError, Vocabulary
from vocabtree.eval import corner_error
from vocabtree.features import extract
from vocabtree.features.views import affine_views, extract_views, view_warp
from vocabtree.verify import Verification
from vocabtree.verify.views import better, through_view


@pytest.mark.parametrize("phi", [0.0, 30.0, 90.0, 135.0])
def test_view_warp_turns_the_image_into_its_box_and_squeezes_it(phi):
    w, h, tilt = 640, 480, 2.0
    rot, squeeze, (bw, bh), (vw, vh) = view_warp(w, h, phi, tilt)
    edges = rot @ np.array([[-0.5, w - 0.5, -0.5, w - 0.5], [-0.5, -0.5, h - 0.5, h - 0.5], [1, 1, 1, 1]])
    assert np.allclose(edges[:2].min(axis=1), -0.5)
    assert np.all(edges[0] <= bw - 0.5 + 1e-6) and np.all(edges[1] <= bh - 0.5 + 1e-6)
    # pixel centres: the box's edges go to the view's edges
    assert np.allclose(squeeze @ [-0.5, 0, 1], [-0.5, 0, 1])
    assert np.allclose((squeeze @ [bw - 0.5, 0, 1])[0], bw / tilt - 0.5)
    assert vw == round(bw / tilt) and vh == bh


def test_views_of_an_image(tmp_path):
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), textured(3))
    cfg = FeatureConfig(max_features=300)
    f = extract_views(path, cfg, 3)
    assert len(f.views) == 3 and len(f) == len(extract(path, cfg))
    for v in f.views:
        assert (v.features.width, v.features.height) == (640, 480) and 0 < len(v.features) <= 300
        back = np.c_[v.features.xy, np.ones(len(v.features))] @ np.linalg.inv(v.matrix).T
        assert back[:, 0].min() >= 0 and back[:, 0].max() < 640 and back[:, 1].max() < 480
    # the first view squeezes x by 2, the second also turns by 60 degrees
    assert np.allclose(f.views[0].matrix[:2, :2], [[0.5, 0], [0, 1]])
    assert np.isclose(np.linalg.det(f.views[1].matrix[:2, :2]), 0.5)
    assert f.subset(np.arange(10)).views == ()
    gray = np.full((480, 640), 128, np.uint8)  # a blank image: no view has features
    assert affine_views(gray, cfg, 2) == ()


def test_through_view_composes_the_model_and_maps_the_inliers_back():
    rng = np.random.default_rng(0)
    m = np.array([[0.35, 0.35, 10.0], [-0.7, 0.7, 500.0], [0, 0, 1]])  # query pixels -> view pixels
    h = np.array([[1.1, 0.1, 5.0], [0.05, 0.9, -3.0], [1e-4, 2e-4, 1.0]])  # view pixels -> candidate
    q = rng.random((50, 2)) * 600
    view_xy = (np.c_[q, np.ones(50)] @ m.T)[:, :2].astype(np.float32)

    class _View:
        matrix = m

        class features:
            xy = view_xy

    v = Verification(True, 50, "homography", h * 3.0, 0.5, 60, np.stack([np.arange(50)] * 2, axis=1))
    out = through_view(v, _View, 2)
    expected = np.c_[view_xy, np.ones(50)] @ h.T
    got = np.c_[q, np.ones(50)] @ out.matrix.T
    assert np.allclose(got[:, :2] / got[:, 2:], expected[:, :2] / expected[:, 2:], atol=1e-6)
    assert out.view == 2 and np.allclose(out.query_points(None), q, atol=1e-3)
    assert np.allclose(v.query_points(q), q)  # the query's own verification indexes its features
    rejected = Verification(False, 8, None, None, np.inf, 30, np.zeros((0, 2), np.int64), consensus=8)
    assert better(out, rejected) and not better(rejected, out)
    assert better(rejected, Verification(False, 5, None, None, np.inf, 30, np.zeros((0, 2), np.int64), 5))


def test_a_steep_view_verifies_through_the_affine_views(vocab, tmp_path):
    """The query, and the database's view of it from 67 degrees off its axis (x squeezed by 2.6
    after a turn of 40 degrees): the query does not verify it, its views do, with the true
    homography."""
    img = cv2.cvtColor(textured(5), cv2.COLOR_BGR2GRAY)
    turn = np.eye(3)
    turn[:2] = cv2.getRotationMatrix2D((320, 240), 40, 1.0)
    truth = np.array([[1 / 2.6, 0, 100], [0, 1, 40], [0, 0, 1]]) @ turn
    steep = cv2.warpAffine(cv2.GaussianBlur(img, (0, 0), 1.2), truth[:2], (520, 560))
    paths = []
    other = cv2.cvtColor(textured(6), cv2.COLOR_BGR2GRAY)
    for name, im in (("query", img), ("steep", steep), ("other", other)):
        paths.append(tmp_path / f"{name}.png")
        cv2.imwrite(str(paths[-1]), im)
    with Database.memory(Vocabulary.load(vocab)) as db:
        db.add(paths[1:], show_progress=False)
        with pytest.raises(ParameterError, match="affine_views"):
            db.query(extract(paths[0], db.vocabulary.feature), affine_views=4)
        plain = {h.path: h for h in db.query(paths[0])}
        assert not plain[str(paths[1])].verification.verified
        hits = {h.path: h for h in db.query(paths[0], affine_views=4)}
        v = hits[str(paths[1])].verification
        assert v.verified and v.model == "homography" and v.view >= 1
        assert corner_error(v.matrix, truth, 640, 480) < 2.0
        ours = v.query_points(None)
        theirs = db.keypoints(hits[str(paths[1])].id)["xy"][v.pairs[:, 1]]
        mapped = np.c_[ours, np.ones(len(ours))] @ truth.T
        assert np.median(np.linalg.norm(mapped[:, :2] - theirs, axis=1)) < 3.0
        assert not hits[str(paths[2])].verification.verified
