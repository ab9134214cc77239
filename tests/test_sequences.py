"""Sequence queries across traversals: the matcher on a synthetic route (forwards, backwards,
faster, with a gap, online), its path kernel against NumPy, and the CLI on the corridor."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROUTE_FRAMES as N
from conftest import run
from reference import sequence_paths as sequence_paths_ref

from vocabtree import Database, SequenceMatcher, Vocabulary
from vocabtree.config import FeatureConfig, QueryConfig, SequenceConfig
from vocabtree.errors import ParameterError
from vocabtree.features import extract
from vocabtree.kernels import sequence_paths
from vocabtree.loops.traversal import centre

ORB = FeatureConfig(kind="orb", max_features=300)


@pytest.fixture(scope="module")
def traversals(route):
    """The route's first traversal as an in-memory reference database, and the second's features."""
    ref = [extract(route / f"a_{k:02d}.jpg", ORB) for k in range(N)]
    query = [extract(route / f"b_{k:02d}.jpg", ORB) for k in range(N)]
    voc = Vocabulary.train([f.descriptors for f in ref], feature=ORB, seed=0)
    db = Database.memory(voc)
    db.add_features(ref, [f"a_{k:02d}" for k in range(N)])
    return db, query


def answers(db, frames, **changes):
    matcher = SequenceMatcher(db, SequenceConfig(**changes), QueryConfig(verify=False))
    return [matcher.process(f) for f in frames]


def test_the_path_kernel_matches_numpy():
    rng = np.random.default_rng(3)
    for n, r in ((1, 7), (10, 50), (4, 3)):
        history = rng.standard_normal((n, r))
        speeds = np.array([-2.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.37, 2.8])
        np.testing.assert_allclose(sequence_paths(history, speeds), sequence_paths_ref(history, speeds))


def test_a_path_follows_its_speed_and_steps_off_the_reference_add_nothing():
    history = np.zeros((3, 5))
    history[0, 4], history[1, 3], history[2, 2] = 3.0, 3.0, 3.0  # a diagonal at speed 1
    paths = sequence_paths(history, np.array([1.0, -1.0]))
    assert paths[0, 4] == pytest.approx(3.0)
    assert paths[0, 1] == pytest.approx(0.0)  # its steps back fall off the reference
    assert paths[1].max() == pytest.approx(1.0)  # backwards, it meets the diagonal once


def test_the_match_is_the_centre_of_the_evidence_peak():
    evidence = np.array([0, 0, 1, 3, 5, 3, 3, 0, 0, 0], float)
    assert centre(evidence, 4, 0) == 4
    assert centre(evidence, 4, 2) == 4  # 2*1 + 3*3 + 4*5 + 5*3 + 6*3 over 15: 4.27
    assert centre(np.ones(6), 2, 2) == 2  # flat: the best frame


def test_a_forward_traversal_is_matched_frame_by_frame_at_speed_one(traversals):
    db, query = traversals
    got = answers(db, query, length=5)
    assert [a.frames for a in got[:6]] == [1, 2, 3, 4, 5, 5]  # the first frames use what there is
    assert got[0].speed is None
    late = got[5:]
    assert all(abs(a.match - a.frame) <= 1 for a in late)
    assert np.median([a.speed for a in late]) == pytest.approx(1.0, abs=0.13)
    assert all(a.single is not None for a in got)
    assert all(a.score is not None and a.score > 0 for a in late)


def test_a_reversed_traversal_is_found_at_a_negative_speed(traversals):
    db, query = traversals
    got = answers(db, query[::-1], length=5)
    late = got[5:]
    assert all(abs(a.match - (N - 1 - a.frame)) <= 1 for a in late)
    assert np.median([a.speed for a in late]) == pytest.approx(-1.0, abs=0.13)


def test_a_traversal_with_every_second_frame_dropped_runs_at_speed_two(traversals):
    db, query = traversals
    got = answers(db, query[::2], length=5)
    late = got[5:]
    assert all(abs(a.match - 2 * a.frame) <= 1 for a in late)
    assert np.median([a.speed for a in late]) == pytest.approx(2.0, abs=0.25)


def test_an_answer_uses_only_the_frames_up_to_it(traversals):
    db, query = traversals
    a = answers(db, query[:20], length=5)
    b = answers(db, query[:12] + query[30:38], length=5)  # the same first 12 frames, then elsewhere
    assert [(x.match, x.score, x.speed) for x in a[:12]] == [(x.match, x.score, x.speed) for x in b[:12]]


def test_an_unreadable_frame_is_a_gap_the_sequence_goes_on_through(traversals):
    db, query = traversals
    matcher = SequenceMatcher(db, SequenceConfig(length=5), QueryConfig(verify=False))
    got = [matcher.process(f) for f in query[:10]]
    gap = matcher.process(b"not an image")
    assert gap.match is None and gap.score is None and gap.reason.startswith("skipped: ")
    assert gap.frame == 10 and gap.to_json()["reason"] == gap.reason
    after = [matcher.process(f) for f in query[11:20]]
    assert [a.frame for a in after] == list(range(11, 20))
    assert all(abs(a.match - a.frame) <= 1 for a in got[5:] + after)


def test_the_reference_can_be_given_in_any_order_and_must_exist(traversals):
    db, query = traversals
    backwards = list(range(N))[::-1]
    matcher = SequenceMatcher(db, SequenceConfig(length=5), QueryConfig(verify=False), reference=backwards)
    got = [matcher.process(f) for f in query[:12]]
    assert all(abs(a.match - a.frame) <= 1 for a in got[5:])  # image ids, whatever their order
    assert np.median([a.speed for a in got[5:]]) < 0  # the reference now runs the other way
    with pytest.raises(ParameterError, match="not in the database"):
        SequenceMatcher(db, reference=[0, 1, 10_000])
    with pytest.raises(ParameterError):
        SequenceConfig(speeds=(1.0, float("nan")))


def test_verification_reports_on_the_sequence_match(traversals):
    db, query = traversals
    matcher = SequenceMatcher(db, SequenceConfig(length=5), QueryConfig(verify_top=1))
    got = [matcher.process(f) for f in query[:10]]
    assert all(a.verification is not None for a in got)
    row = got[-1].to_json("b")
    assert {"frame", "query", "match", "id", "score", "speed", "frames", "verified", "inliers",
            "single", "ms"} <= set(row)
    assert row["single"]["match"] == got[-1].single.path


@pytest.mark.slow
def test_query_sequence_answers_every_corridor_frame_better_than_single_images(shared_data, tmp_path):
    c = shared_data / "corridor"
    db, voc = tmp_path / "db", tmp_path / "v.vtv"
    run("train", str(c / "ref"), "-o", str(voc), "--depth", "4")
    run("add", str(db), str(c / "ref"), "--vocab", str(voc))
    frames = tmp_path / "first-part.txt"  # an @listfile: 40 of the 111 frames are enough here
    frames.write_text("".join(f"{c / 'query'}/{k:07d}.jpg\n" for k in range(40)))
    out = run("query", str(db), "--sequence", "8", f"@{frames}", "--json", "--no-verify")
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["frame"] for r in rows] == list(range(40))
    gt = json.loads((c / "ground_truth.json").read_text())
    ids = {r["match"] for r in rows}
    assert all(m.startswith(str(c / "ref")) for m in ids)
    correct = [int(r["match"].rsplit("/", 1)[1][:-4]) in gt[str(r["frame"])] for r in rows]
    single = [int(r["single"]["match"].rsplit("/", 1)[1][:-4]) in gt[str(r["frame"])] for r in rows]
    assert np.mean(correct) >= 0.85 and np.mean(correct) > np.mean(single) + 0.15
    bad = run("query", str(db), "--sequence", "8", str(c / "query"), str(c / "ref"), ok=False)
    assert bad.returncode != 0 and "one query traversal" in bad.stderr and "Traceback" not in bad.stderr


def test_each_frames_single_answer_is_its_query_and_its_row_is_not_scored_twice(traversals, monkeypatch):
    """The matcher builds on the frame's own query (the pipeline's trace): its single-image
    results are ``query``'s, and the database is scored once a frame."""
    db, frames_ = traversals
    matcher = SequenceMatcher(db, SequenceConfig(length=4), QueryConfig(verify=False))
    calls = []
    scores = type(db).scores

    def counted(self, *a, **k):
        calls.append(1)
        return scores(self, *a, **k)

    monkeypatch.setattr(type(db), "scores", counted)
    for frame in frames_[:6]:
        calls.clear()
        answer = matcher.process(frame)
        assert len(calls) == 1
        assert [h.id for h in answer.hits] == [h.id for h in db.query(frame, QueryConfig(verify=False))]
