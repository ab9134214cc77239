"""FAB-MAP: the Chow-Liu tree and the inverted likelihood against their definitions on random
data, the detector on the synthetic route, and the CLI's JSON contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROUTE_FRAMES as N
from conftest import run
from reference import chow_liu_parents, fabmap_log_likelihood

from vocabtree import Vocabulary, kernels
from vocabtree.config import FabMapConfig, FeatureConfig, LoopConfig
from vocabtree.errors import ParameterError
from vocabtree.features import extract_gray, frames
from vocabtree.loops import LoopDetector
from vocabtree.loops.fabmap import FabMap, chow_liu


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chow_liu_tree_is_the_maximum_spanning_tree_of_mutual_information(seed):
    rng = np.random.default_rng(seed)
    base = rng.random((30, 1)) < 0.5
    x = np.concatenate([base ^ (rng.random((30, 6)) < 0.2), rng.random((30, 6)) < 0.3], axis=1)
    count = x.sum(axis=0).astype(np.float64)
    both = (x.T.astype(np.float32) @ x.astype(np.float32))
    root = int(np.argmax(count))
    got = kernels.chow_liu_tree(both, count, float(len(x)), 0.5, root)
    ref, mi = chow_liu_parents(x.astype(int), 0.5, root)
    assert (got == -1).sum() == 1 and got[root] == -1  # a spanning tree of maximum weight (equal
    weight = [sum(mi[v, p] for v, p in enumerate(t) if p >= 0) for t in (got, ref)]  # weights may
    assert weight[0] == pytest.approx(weight[1], rel=1e-9)  # tie differently in the last digit)
    assert (got == ref).mean() > 0.8


class _Words:
    def __init__(self, n):
        self.n = n


def test_inverted_likelihood_is_fabmap_s_sum_over_every_word():
    rng = np.random.default_rng(3)
    n = 40
    training = [np.flatnonzero(rng.random(n) < 0.3) for _ in range(25)]
    cfg = FabMapConfig(p_detect=0.39, p_false=0.05, new_place="mean-field")
    fm = FabMap(_Words(n), training, cfg)
    places = [np.flatnonzero(rng.random(n) < 0.3) for _ in range(7)]
    for p in places:
        fm.add(p)
    query = np.zeros(n, bool)
    query[rng.random(n) < 0.3] = True
    ll, new = fm.log_likelihoods(query, len(places))
    for k, p in enumerate(places):
        dense = np.zeros(n, bool)
        dense[p] = True
        ref = fabmap_log_likelihood(query, dense, fm.parent, fm.marginal, fm.seen, fm.unseen, 0.39, 0.05)
        assert ll[k] == pytest.approx(ref, rel=1e-9)
    post, p_new = fm.posterior(np.flatnonzero(query), len(places))
    assert post.sum() + p_new == pytest.approx(1.0) and (post >= 0).all()
    parent, *_ = chow_liu(training, n, 0.5)
    assert (parent == -1).sum() == 1  # one tree over all the words
    with pytest.raises(ParameterError):
        chow_liu(training[:1], n, 0.5)


@pytest.mark.slow  # the whole route through FAB-MAP
def test_fabmap_on_the_route_calls_the_first_traversal_new(route):
    """What holds here; precision and recall are measured on the corridor (docs/loops.md). On
    this synthetic wall, second-traversal frames also match earlier second-traversal frames."""
    cfg = FeatureConfig(kind="orb")
    feats = [extract_gray(fr.image, cfg, fr.name) for fr in frames(str(route), 1)]
    voc = Vocabulary.train([f.descriptors for f in feats[:N]], feature=cfg, seed=0)
    det = LoopDetector(voc, LoopConfig(method="fabmap", exclude_recent=40, consistency=2),
                       training=feats[:N])
    results = [det.process(f) for f in feats]
    assert all(r.p_new == 1.0 for r in results[:40])  # no place old enough: new for certain
    revisits = [r.loop for r in results[N:] if r.loop]
    right = [lo for lo in revisits if abs(lo.match - (lo.frame - N)) <= 2]
    assert len(right) >= 20 and len(right) >= 0.7 * len(revisits)  # the second traversal is found
    # (this wall's texture also repeats within the first traversal, where FAB-MAP, unlike the
    # default detector's z-scores, accepts loops: docs/loops.md)
    assert all(r.p_match is not None for r in results[N:])
    with pytest.raises(ParameterError):
        LoopDetector(voc, LoopConfig(method="fabmap"))  # no training frames


def test_loops_method_fabmap_json(route, tmp_path):
    r = run("loops", route, "--method", "fabmap", "--feature", "orb", "--train-frames", str(N),
            "--exclude-recent", "40", "--consistency", "2", "--json", "--all-frames")
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    summary = rows[-1]["summary"]
    frames_ = rows[:-1]
    assert len(frames_) == summary["frames"] == 2 * N
    loops = [x for x in frames_ if "match" in x]
    assert len(loops) == summary["loops"]
    assert all({"frame", "match", "score", "inliers", "p_new", "p_match"} <= set(x) for x in loops)
    others = [x for x in frames_ if "match" not in x]
    assert all({"frame", "p_new", "reason"} <= set(x) for x in others)
    assert all(x["p_new"] == 1.0 for x in others if x["frame"] < 40)
    r = run("loops", route, "--method", "nope", ok=False)
    assert r.returncode == 2
