"""Hamming embedding: signatures are projections thresholded at the node centre, stored with each
feature (and recomputed alike where they are missing), and re-rank a query's shortlist."""

from __future__ import annotations

import numpy as np
import pytest

from vocabtree import Database, FeatureConfig, IndexConfig, QueryConfig, TreeConfig, Vocabulary
from vocabtree.errors import ParameterError
from vocabtree.features import extract
from vocabtree.vocab.embedding import FUSION_MIN, Fusion, blend


def test_each_bit_says_whether_a_coordinate_lies_above_the_node_centres(vocab):
    voc = Vocabulary.load(vocab)
    emb = voc.embedding
    word = np.array([3])
    centre = voc.centres[emb.nodes(word)[0]].astype(np.float64)
    p = emb.projection.astype(np.float64)
    for k in (0, 17, 63):
        desc = centre + 0.5 * p[k] - 0.01 * (p.sum(axis=0) - p[k])  # above in k, below elsewhere
        assert int(emb.bits(desc[None].astype(np.float32), word)[0]) == 1 << k
    assert emb.bits(np.zeros((0, 128), np.float32), np.zeros(0, np.int64)).shape == (0,)


def test_binary_vocabularies_have_no_embedding(image_dir):
    voc = Vocabulary.train(sorted(image_dir.glob("*.jpg"))[:2], TreeConfig(branching=4, depth=2),
                           feature=FeatureConfig(kind="orb", max_features=200))
    assert voc.embedding is None
    db = Database.memory(voc)
    db.add(sorted(image_dir.glob("*.jpg"))[:2], show_progress=False)
    assert db.query(sorted(image_dir.glob("*.jpg"))[0], verify=False)[0].id == 0  # scored without it
    with pytest.raises(ParameterError, match="no Hamming embedding"):
        db.signatures([0])


def test_stored_signatures_are_those_of_the_stored_descriptors(ukb56d, tmp_path, monkeypatch):
    with Database.create(tmp_path / "full", ukb56d["vocab"], IndexConfig(keypoints="full")) as db:
        db.add(ukb56d["images"][:8], show_progress=False)
        ids = [0, 5, 7]
        stored = db.signatures(ids)
        many = db.stored._keypoints_many
        assert all({"sig", "twins"} <= set(db.keypoints(i)) for i in ids)
        similar = db.embedding_scores(stored[0], ids)  # the stored signatures compared joined
        # a database written before signatures were stored computes the same ones
        monkeypatch.setattr(db.stored, "_keypoints_many", lambda ids, keys=None: [
            {k: v for k, v in kp.items() if k not in ("sig", "twins")} for kp in many(ids, keys)])
        for a, b in zip(stored, db.signatures(ids), strict=True):
            for x, y in zip((a.nodes, a.bits, a.twins), (b.nodes, b.bits, b.twins), strict=True):
                np.testing.assert_array_equal(x, y)
        assert db.embedding_scores(stored[0], ids) == similar  # and compares them one by one alike


def test_an_image_is_closest_to_itself_then_to_its_group(ukb56d):
    with Database.open(ukb56d["db"]) as db:
        ids = [r["id"] for r in db.rows()]
        for i in (0, 9, 22):  # UKBench groups of 4 consecutive images
            sims = db.embedding_scores(db.signatures([i])[0], ids)
            assert sims[i] == pytest.approx(1.0)
            assert max(v for j, v in sims.items() if j != i) < 1.0
            mates = [j for j in range(4 * (i // 4), 4 * (i // 4) + 4) if j != i]
            assert np.median([sims[j] for j in mates]) > np.percentile(list(sims.values()), 90)


def test_the_shortlist_is_scored_by_the_fusion_and_the_rest_below_it(ukb56d):
    with Database.open(ukb56d["db"]) as db:
        feats = extract(ukb56d["images"][13], db.vocabulary.feature)
        plain = db.query(feats, QueryConfig(top=60, verify=False, embed_top=0))
        assert [h.score for h in plain] == sorted((h.score for h in plain), reverse=True)
        hits = db.query(feats, QueryConfig(top=60, verify=False, embed_top=30))
        assert [h.score for h in hits] == sorted((h.score for h in hits), reverse=True)
        assert {h.id for h in hits[:30]} == {h.id for h in plain[:30]}
        assert [h.id for h in hits[30:]] == [h.id for h in plain[30:]]
        words = db.vocabulary.quantize(feats.descriptors, db.config.beam)
        sig = db.vocabulary.embedding.signatures(feats.descriptors, words)
        scores = {h.id: h.score for h in plain}
        sims = db.embedding_scores(sig, [h.id for h in plain[:30]])
        fusion = Fusion.of(np.array(list(sims.values())), np.array([scores[i] for i in sims]), 1.0)
        want = {i: float(fusion(h, scores[i])) for i, h in sims.items()}
        assert {h.id: h.score for h in hits[:30]} == pytest.approx(want)
        assert {h.id: h.score for h in hits[30:]} == pytest.approx({i: float(fusion(0.0, scores[i]))
                                                                   for i in scores if i not in want})
        assert hits[0].path.endswith(ukb56d["images"][13].name) and hits[0].score == pytest.approx(1.0)
        # min_score applies to the scores the hits carry
        kept = db.query(feats, QueryConfig(top=60, verify=False, embed_top=30, min_score=hits[5].score))
        assert [h.id for h in kept] == [h.id for h in hits[:6]]


def test_the_fusion_standardises_each_score_against_the_shortlist():
    rng = np.random.default_rng(7)
    h, s = rng.gamma(2.0, 0.0015, 100), 0.075 + rng.normal(0, 0.005, 100)
    fusion = Fusion.of(h, s, 1.0)
    assert fusion(1.0, 1.0) == pytest.approx(1.0)  # the same image
    assert fusion(np.median(h), np.median(s)) == pytest.approx(0.0)  # a typical candidate
    # a candidate one spread above the median in the similarity ties one a spread above in score
    mad = [float(np.median(np.abs(x - np.median(x)))) for x in (h, s)]
    assert fusion(np.median(h) + mad[0], np.median(s)) == pytest.approx(
        float(fusion(np.median(h), np.median(s) + mad[1])))
    # the ranking is that of the sum of the two standardised scores, whatever their scales
    z = (h - np.median(h)) / mad[0] + (s - np.median(s)) / mad[1]
    assert list(np.argsort(-fusion(h, s))) == list(np.argsort(-z))
    # too few candidates to tell what an unrelated one scores: the plain blend
    few = Fusion.of(h[: FUSION_MIN - 1], s[: FUSION_MIN - 1], 0.25)
    assert few(h[:3], s[:3]) == pytest.approx((h[:3] + 0.25 * s[:3]) / 1.25)
    assert Fusion.of(np.zeros(20), s[:20], 1.0)(0.0, s[0]) == pytest.approx(
        float(((s[0] - np.median(s[:20])) / np.median(np.abs(s[:20] - np.median(s[:20])))) /
              (1 + (1 - np.median(s[:20])) / np.median(np.abs(s[:20] - np.median(s[:20]))))))


def test_blend():
    out = blend({1: 1.0, 2: 0.5, 3: 0.0}, {1: 1.0, 2: 0.4, 3: -0.2}, 0.25)
    assert out == pytest.approx({1: 1.0, 2: 0.6 / 1.25, 3: -0.05 / 1.25})


def test_joined_signatures_are_one_image(vocab):
    emb = Vocabulary.load(vocab).embedding
    rng = np.random.default_rng(5)
    a, b = (rng.integers(0, 200, (n, 128)).astype(np.float32) for n in (30, 20))
    wa, wb = rng.integers(0, 50, 30), rng.integers(0, 50, 20)
    joined = emb.joined([emb.signatures(a, wa), emb.signatures(b, wb)])
    whole = emb.signatures(np.concatenate([a, b]), np.concatenate([wa, wb]))
    for got, want in zip((joined.nodes, joined.bits, joined.twins), (whole.nodes, whole.bits, whole.twins),
                         strict=True):
        np.testing.assert_array_equal(got, want)
    assert len(joined) == 50 and joined.twins.min() >= 1.0  # each feature matches itself
