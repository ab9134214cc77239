"""Voting through the inverted file equals the dense brute-force definition of every score."""

from __future__ import annotations

import json

import numpy as np
import pytest
import reference
from conftest import run

from vocabtree.config import SCORES, WEIGHTINGS
from vocabtree.index import InvertedFile, bag_of_words, idf, top_k


def random_bows(rng, n, n_words):
    bows = []
    for _ in range(n):
        words = rng.zipf(1.3, int(rng.integers(5, 60))) % n_words
        bows.append(bag_of_words(words))
    return bows


@pytest.mark.parametrize("score", list(SCORES))
@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_vote_equals_dense_reference(score, weighting):
    rng = np.random.default_rng(7)
    n_words = 200
    bows = random_bows(rng, 30, n_words)
    inv = InvertedFile(n_words, weighting)
    inv.add(bows[:12])
    inv.add(bows[12:])  # two segments
    inv.refresh()
    # votes add up in float32: near q.d = 1, l2's 1 - sqrt(1 - q.d) amplifies that rounding
    atol = 1e-3 if score == "l2" else 1e-4
    for q in random_bows(rng, 5, n_words) + [bows[3]]:
        got = inv.scores(*q, score=score)
        want = reference.dense_scores(bows, q, n_words, weighting, score)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=atol)


@pytest.mark.parametrize("score", list(SCORES))
def test_remove_and_compact_keep_scores_exact(score):
    rng = np.random.default_rng(8)
    n_words = 150
    bows = random_bows(rng, 20, n_words)
    inv = InvertedFile(n_words)
    inv.add(bows)
    gone = [2, 5, 11]
    inv.remove(np.array(gone), [bows[i] for i in gone])
    inv.refresh()
    live = [i for i in range(20) if i not in gone]
    q = random_bows(rng, 1, n_words)[0]
    want = reference.dense_scores([bows[i] for i in live], q, n_words, "tf-idf", score)
    got = inv.scores(*q, score=score)
    assert np.all(np.isneginf(got[gone]))
    atol = 1e-3 if score == "l2" else 1e-4
    np.testing.assert_allclose(got[live], want, rtol=1e-4, atol=atol)
    assert inv.maybe_compact(force=True) == 0
    inv.refresh()
    assert inv.n_postings == sum(len(bows[i][0]) for i in live)
    np.testing.assert_allclose(inv.scores(*q, score=score)[live], want, rtol=1e-4, atol=atol)


def test_idf_guards():
    # one image indexed: every idf would be ln(1/1) = 0; the floor keeps scores meaningful
    inv = InvertedFile(10)
    inv.add([bag_of_words(np.array([1, 2, 3]))])
    inv.refresh()
    assert np.all(inv.idf > 0)
    s = inv.scores(*bag_of_words(np.array([1, 2, 3])))
    assert s[0] == pytest.approx(1.0, abs=1e-5)
    assert idf(np.array([0, 1, 4]), 4).tolist() == pytest.approx([np.log(4), np.log(4), 1e-3])


@pytest.mark.parametrize("score", list(SCORES))
def test_zero_fixed_idf_words_vote_nothing(score):
    # a fixed idf (DBoW2's weights) can be 0; such words add nothing, even to chi2 and KL
    fixed = np.ones(10, np.float32)
    fixed[[0, 1]] = 0.0
    bows = [bag_of_words(np.array([0, 1, 2 + i, 2 + i])) for i in range(4)]
    inv = InvertedFile(10, idf=fixed)
    inv.add(bows)
    inv.refresh()
    s = inv.scores(*bows[2], score=score)
    assert np.all(np.isfinite(s)) and int(np.argmax(s)) == 2
    if score == "dot":  # normalised by the feature count, which the zero-weight words are part of
        return
    without = InvertedFile(10, idf=fixed)
    without.add([bag_of_words(np.array([2 + i, 2 + i])) for i in range(4)])
    without.refresh()
    np.testing.assert_allclose(s, without.scores(*bag_of_words(np.array([4, 4])), score=score),
                               rtol=1e-6)


def test_stop_words_drop_frequent_words():
    bows = [bag_of_words(np.array([0, 1, i + 2])) for i in range(5)]
    inv = InvertedFile(10)
    inv.add(bows)
    inv.refresh()
    q = bag_of_words(np.array([0, 1, 4]))
    full = inv.scores(*q)
    stopped = inv.scores(*q, stop_words=2)  # words 0 and 1 are in every image
    assert stopped[2] > 0 and np.count_nonzero(stopped > 0) == 1
    assert np.count_nonzero(full > 0) == 5


def test_top_k_orders_and_breaks_ties_by_id():
    s = np.array([0.5, 0.9, -np.inf, 0.9, 0.1, 0.5], dtype=np.float32)
    assert top_k(s, 3).tolist() == [1, 3, 0]
    assert top_k(s, 10).tolist() == [1, 3, 0, 5, 4]
    assert top_k(np.full(3, -np.inf), 2).tolist() == []


@pytest.mark.parametrize("score", list(SCORES))
def test_the_same_image_scores_1_under_every_score(score, vocab, image_dir, tmp_path):
    """What docs/cli.md says a perfect match scores, bag of words alone and fused with the
    embedding, through the real CLI."""
    db = tmp_path / "db"
    run("add", db, image_dir, "--vocab", vocab, "--score", score)
    image = sorted(image_dir.glob("*.jpg"))[2]
    for extra in (["--embed-top", "0"], []):
        out = run("query", db, image, "--json", "--no-verify", "--top", "2", *extra)
        first, second = json.loads(out.stdout)["results"]
        assert first["path"] == str(image) and first["score"] == pytest.approx(1.0, abs=1e-5), (extra, first)
        assert second["score"] < first["score"]


def test_identical_bags_score_exactly_one_whatever_the_voting_order():
    """The cause of the flaky test: l2 turns the voted dot product q.d (float32, good to about one
    unit in the last place, 1.2e-7) into 1 - sqrt(1 - q.d), so an image's score against itself was
    0.99965 or 1.0 depending on the order its postings were summed in (one segment, or one per
    image). Distances below float32's resolution are now zero: 1.0 in every order, every run."""
    from vocabtree.index import InvertedFile, idf

    rng = np.random.default_rng(1)
    bows = [(w := np.unique(rng.integers(0, 200, 60)).astype(np.int32), rng.integers(1, 4, len(w)))
            for _ in range(30)]
    dynamic = InvertedFile(200)
    dynamic.add(bows)
    dynamic.refresh()
    fixed = InvertedFile(200, idf=idf(dynamic.df, 30))
    for b in bows:  # one segment per image: another summation order
        fixed.add([b])
        fixed.refresh()
    for score in ("l1", "l2", "chi2", "bhattacharyya"):
        for i in range(30):
            a, d = fixed.scores(*bows[i], score=score), dynamic.scores(*bows[i], score=score)
            assert a[i] == pytest.approx(1.0, abs=1e-5) and d[i] == pytest.approx(1.0, abs=1e-5), score
            np.testing.assert_allclose(a, d, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(dynamic.scores(*bows[i], score=score), d)  # run to run
