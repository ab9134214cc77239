"""Loop-closure detection: the detector on a synthetic route, the CLI on the corridor sequence."""

from __future__ import annotations

import json
from itertools import islice

import cv2
import numpy as np
import pytest
from conftest import ROUTE_FRAMES, run
from conftest import ROUTE_FRAMES as N
from reference import loop_paths as loop_paths_ref

from vocabtree import Vocabulary
from vocabtree.config import FeatureConfig, LoopConfig, TreeConfig
from vocabtree.errors import ImageError, ParameterError
from vocabtree.features import Features, Frame, extract_gray, frames, frames_for
from vocabtree.index import InvertedFile
from vocabtree.index import idf as idf_of
from vocabtree.loops import LoopDetector, sample_idf
from vocabtree.loops.pipeline import extracted
from vocabtree.loops.sequence import sequence_scores


def test_detector_finds_the_second_traversal(route):
    cfg = FeatureConfig(kind="orb")
    feats = [extract_gray(fr.image, cfg, fr.name) for fr in frames(str(route), 1)]
    assert len(feats) == 2 * N
    voc = Vocabulary.train([f.descriptors for f in feats[:N]], feature=cfg, seed=0)
    # frames closer than 40 never match: the second traversal can only meet the first
    det = LoopDetector(voc, LoopConfig(exclude_recent=40, sequence=10),
                       idf=sample_idf(voc, feats[:N]))
    results = [det.process(f) for f in feats[: 2 * N - 9]]  # second traversal up to frame 40
    loops = [r.loop for r in results if r.loop]
    assert all(lo.frame >= N for lo in loops)  # the first traversal never revisits
    assert len(loops) >= N // 3
    assert all(abs(lo.match - (lo.frame - N)) <= 1 for lo in loops)
    assert all(lo.verification.verified for lo in loops)
    assert {r.reason for r in results[:40]} <= {"first frame", "no frame old enough"}
    assert voc.embedding is None


def test_a_detector_weighs_words_as_its_vocabulary_does_unless_told_to_follow_the_frames(route):
    """``LoopDetector(vocab)`` scores with the idf the vocabulary carries from its training frames
    (the same answers as that idf given by hand); ``idf="frames"`` follows the frames seen."""
    cfg = FeatureConfig(kind="orb")
    feats = [extract_gray(fr.image, cfg, fr.name) for fr in frames(str(route), 1)]
    voc = Vocabulary.train([f.descriptors for f in feats[:N]], feature=cfg, seed=0)
    loops = LoopConfig(exclude_recent=12, sequence=5)
    mine, given = LoopDetector(voc, loops), LoopDetector(voc, loops, idf=sample_idf(voc, feats[:N]))
    followed = LoopDetector(voc, loops, idf="frames")
    got = [[(r.reason, r.score, r.loop and r.loop.match) for r in map(d.process, feats[:N + 20])]
           for d in (mine, given, followed)]
    assert got[0] == got[1] and sum(r[2] is not None for r in got[0]) >= 5
    assert not np.allclose(followed.db.idf(), mine.db.idf())
    with pytest.raises(ParameterError, match="idf 'training'"):
        LoopDetector(voc, idf="training")


def test_frames_join_the_database_in_batches_with_the_answers_of_one_at_a_time(route):
    """With a fixed idf a frame cannot match before ``exclude_recent`` more have come, so the
    detector adds them that many at a time (one segment, few merges): every answer, score and
    reason is the one of adding each frame as it comes."""
    cfg = FeatureConfig(kind="orb")
    feats = [extract_gray(fr.image, cfg, fr.name) for fr in frames(str(route), 1)]
    voc = Vocabulary.train([f.descriptors for f in feats[:N]], feature=cfg, seed=0)
    runs = []
    for batch in (None, 1):
        det = LoopDetector(voc, LoopConfig(exclude_recent=12, sequence=5), keep_scores=True,
                           idf=sample_idf(voc, feats[:N]))
        if batch is not None:
            det._batch = batch  # each frame into the database as it comes
        runs.append([det.process(f) for f in feats])
        assert len(det) == 2 * N
    batched, single = runs
    assert sum(r.loop is not None for r in batched) >= 5
    for a, b in zip(batched, single, strict=True):
        assert (a.reason, a.score, a.loop and (a.loop.frame, a.loop.match)) == \
            (b.reason, b.score, b.loop and (b.loop.frame, b.loop.match))
        if a.scores is not None:
            np.testing.assert_array_equal(a.scores, b.scores)


def test_float_frames_are_compared_by_score_and_embedding(route):
    """SIFT frames: the similarity stage blends each old frame's score with its Hamming embedding
    similarity, (h + w s) / (1 + w); with ``embed_weight=None`` it is the score alone."""
    cfg = FeatureConfig(kind="sift", max_features=300)
    feats = [extract_gray(fr.image, cfg, fr.name) for fr in islice(frames(str(route), 1), 10)]
    voc = Vocabulary.train([f.descriptors for f in feats], TreeConfig(branching=6, depth=3), feature=cfg)
    kept = {}
    for w in (None, 0.5):
        det = LoopDetector(voc, LoopConfig(exclude_recent=3, sequence=2, embed_weight=w), keep_scores=True,
                           idf=sample_idf(voc, feats))
        kept[w] = [det.process(f).scores for f in feats][-1][:6]
    words = voc.quantize(feats[-1].descriptors, det.db.config.beam)
    h = det.db.embedding_scores(voc.embedding.signatures(feats[-1].descriptors, words), range(6))
    np.testing.assert_allclose(kept[0.5], [(h[j] + 0.5 * kept[None][j]) / 1.5 for j in range(6)], rtol=1e-6)
    assert not np.allclose(kept[0.5], kept[None])


def test_frames_are_extracted_ahead_in_order_and_alike_on_any_number_of_threads(route):
    """Each frame's detector starts where the frame ``LOOKAHEAD`` before it settled, so one thread
    and four give the same features; unreadable and featureless frames pass through in place."""
    cfg = FeatureConfig(kind="orb", max_features=200)
    seq = list(islice(frames(str(route), 1), 9))
    seq[3] = Frame(3, "broken", ImageError("broken: not an image"))
    seq[5] = Frame(5, "blank", np.zeros((60, 80), np.uint8))
    runs = [list(extracted(iter(seq), cfg, workers)) for workers in (1, 4)]
    for out in runs:
        assert [fr.name for fr, _, _ in out] == [fr.name for fr in seq]
        assert out[3][1] is seq[3].image and "no features" in str(out[5][1])
    for (_, a, _), (_, b, _) in zip(*runs, strict=True):
        assert type(a) is type(b)
        if isinstance(a, Features):
            np.testing.assert_array_equal(a.descriptors, b.descriptors)
            assert a.threshold == b.threshold
    # the first LOOKAHEAD frames start at the top of the ladder, as a lone frame does
    lone = extract_gray(seq[0].image, cfg, seq[0].name)
    np.testing.assert_array_equal(runs[0][0][1].descriptors, lone.descriptors)


def test_the_sequence_kernel_scores_every_path_as_its_numpy_twin():
    """kernels.loop_paths (through sequence_scores) against the NumPy twin: rows of growing
    length, speeds that land on halves (rounded to even) and paths that leave their rows."""
    rng = np.random.default_rng(7)
    for n_old, length, speeds in ((1, 1, (1.0,)), (30, 5, (1.0,)), (200, 20, (0.5, 1.0, 1.5)),
                                  (57, 8, (2.0, 0.75, 1.25))):
        rows = [rng.standard_normal(n_old - k) for k in range(length)]  # newest first: longest
        got = sequence_scores(rows, n_old, length, speeds)
        np.testing.assert_array_equal(got, loop_paths_ref(rows, n_old, speeds))
        assert np.isfinite(got).any() and (length == 1 or np.isinf(got).any())
    assert np.isinf(sequence_scores([np.zeros(4)], 4, 2, (1.0,))).all()  # history still too short


def test_a_loop_must_continue_the_last_one_for_a_while():
    """Within ``continuity`` frames of the last loop (frame 100 -> 50), a match must lie within
    ``island_gap`` + half the frames since of where that match, advancing at one of the
    velocities, would be; later, or with ``continuity=0``, any match may follow."""
    voc = Vocabulary.train([np.random.default_rng(0).integers(0, 256, (200, 32), np.uint8)],
                           TreeConfig(branching=4, depth=2), feature=FeatureConfig(kind="orb"))
    det = LoopDetector(voc, LoopConfig(velocities=(1.0, 0.5), island_gap=3, continuity=20))
    det._last = (100, 50)
    assert det._continues(104, 54) and det._continues(104, 52) and det._continues(104, 59)
    assert not det._continues(104, 60) and not det._continues(104, 45)
    assert det._continues(120, 70) and not det._continues(120, 90) and det._continues(121, 90)
    det = LoopDetector(voc, LoopConfig(continuity=0))
    det._last = (100, 50)
    assert det._continues(101, 10)


def test_fixed_idf_gives_the_scores_of_the_final_idf():
    rng = np.random.default_rng(1)
    bows = []
    for _ in range(30):
        w = np.unique(rng.integers(0, 200, 60)).astype(np.int32)
        bows.append((w, rng.integers(1, 4, len(w)).astype(np.int64)))
    dynamic = InvertedFile(200)
    dynamic.add(bows)
    dynamic.refresh()
    fixed = InvertedFile(200, idf=idf_of(dynamic.df, 30))
    for b in bows:  # one at a time: no image's norms are recomputed
        fixed.add([b])
        fixed.refresh()
    for score in ("l1", "l2"):
        np.testing.assert_allclose(fixed.scores(*bows[3], score=score),
                                   dynamic.scores(*bows[3], score=score), rtol=1e-5, atol=1e-6)
    with pytest.raises(ParameterError):
        InvertedFile(200, idf=np.ones(5))


def test_bad_configs():
    for kw in ({"exclude_recent": 0}, {"sequence": 0}, {"velocities": ()}, {"velocities": (0.0,)},
               {"embed_weight": -1.0}):
        with pytest.raises(ParameterError):
            LoopConfig(**kw)


@pytest.mark.slow  # writes and reads a video
def test_cli_on_a_video_and_a_plot(route, tmp_path):
    video = tmp_path / "route.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240))
    for p in sorted(route.glob("*.jpg")):
        writer.write(cv2.imread(str(p)))
    writer.release()
    out = run("loops", video, "--feature", "orb", "--exclude-recent", "40", "--sequence", "10",
              "--train-frames", str(N), "--json", "--plot", tmp_path / "sim.png")
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    summary = rows[-1]["summary"]
    assert summary["frames"] == 2 * N and summary["loops"] == len(rows) - 1 >= N // 3
    for r in rows[:-1]:
        assert set(r) == {"frame", "match", "score", "inliers", "path", "match_path", "time_s",
                          "match_time_s"}
        assert r["time_s"] == pytest.approx(r["frame"] / 10)  # 10 frames a second
        assert r["match_time_s"] == pytest.approx(r["match"] / 10)
        assert r["path"] == f"{video}#{r['frame']}" and r["match_path"] == f"{video}#{r['match']}"
        if r["frame"] - N <= 40:  # closer than 40 frames to the second traversal's start
            assert abs(r["match"] - (r["frame"] - N)) <= 1
    drawn = cv2.imread(str(tmp_path / "sim.png"))
    assert drawn.shape[:2] == (660, 792)  # 7.2 x 6 inches at 110 dpi: the matrix and its colour bar
    red = (drawn[:, :, 2] > 200) & (drawn[:, :, 1] < 80) & (drawn[:, :, 0] < 80)
    assert red.sum() > 20  # the accepted loops are marked
    # every other frame: half the frames; 4 s at 10 frames a second = 20 of those frames
    out = run("loops", video, "--feature", "orb", "--every", "2", "--exclude-recent", "4s",
              "--sequence", "5", "--train-frames", "25", "--json")
    assert json.loads(out.stdout.splitlines()[-1])["summary"]["frames"] == N
    assert frames_for("4s", str(video), every=2) == 20 and frames_for("7", str(video), 1) == 7
    with pytest.raises(ParameterError, match="needs a video"):
        frames_for("4s", str(route), 1)
    with pytest.raises(ParameterError, match="not a number"):
        frames_for("four", str(video), 1)


def test_cli_errors_are_one_line(route, tmp_path):
    for args, message in (
        (["loops", tmp_path / "missing.avi"], "file not found"),
        (["loops", tmp_path / "nothing.txt"], "not a directory, @listfile or video file"),
        (["loops", route, "--velocities", "1,x"], "--velocities"),
    ):
        out = run(*args, ok=False)
        assert out.returncode != 0 and message in out.stderr and "Traceback" not in out.stderr
    # a broken frame is skipped with a warning, the rest is processed
    lst = tmp_path / "frames.txt"
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 not a jpeg")
    paths = sorted(str(p) for p in route.glob("a_*.jpg"))
    lst.write_text("\n".join([paths[0], str(broken), *paths[1:]]) + "\n")
    out = run("loops", f"@{lst}", "--feature", "orb", "--train-frames", "10", "--json")
    assert "broken.jpg" in out.stderr
    assert json.loads(out.stdout.splitlines()[-1])["summary"]["frames"] == N + 1  # every position read


@pytest.mark.parametrize(("method", "least_recall"), [("default", 0.52), ("fabmap", 0.35)])
def test_corridor_sequence_precision_and_recall(shared_data, tmp_path, method, least_recall):
    """The issue's protocol: ref 0-110 then query 0-110; default settings (SIFT), both detectors:
    no wrong loop (a wrong loop corrupts a SLAM map), and recall above the floor. FAB-MAP's
    min_p 0.06 alone accepted 3 wrong loops on OpenCV 4.14; min_p 0.09 with 0.03 to carry on an
    accepted loop gives 1.00 / 0.423 (docs/loops.md)."""
    c = shared_data / "corridor"
    refs, queries = sorted((c / "ref").glob("*.jpg")), sorted((c / "query").glob("*.jpg"))
    gt = {int(k): set(v) for k, v in json.loads((c / "ground_truth.json").read_text()).items()}
    lst = tmp_path / "sequence.txt"
    lst.write_text("\n".join(map(str, refs + queries)) + "\n")
    out = run("loops", f"@{lst}", "--json", "--all-frames", "--method", method).stdout.splitlines()
    rows = [json.loads(line) for line in out[:-1]]
    loops = [r for r in rows if "match" in r]
    n = len(refs)
    correct = [r for r in loops
               if r["frame"] >= n and r["match"] < n and r["match"] in gt[r["frame"] - n]]
    assert loops and len(correct) == len(loops)  # precision 1.00
    # 0.604 with OpenCV 4.14 / NumPy 2.4 / numba 0.68 and the compact store's margin distance (0.532
    # with full descriptors; 0.577 on the versions of 2026-11; 0.486 before the continuity stage):
    # the figure moves with OpenCV's SIFT, the precision does not
    assert len(correct) / len(queries) >= least_recall
    if method == "fabmap":
        return
    # the wrong candidates it turned down jumped from the place just found into the revisit itself
    jumps = [r for r in rows if r.get("reason", "").startswith("does not continue the loop of frame")]
    assert jumps and all(r["frame"] >= n for r in jumps)


def test_loop_frames_are_positions_in_the_input(route, tmp_path):
    paths = sorted(str(p) for p in route.glob("*.jpg"))
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 not a jpeg")
    listing = [paths[0], str(broken), *paths[1:]]
    (tmp_path / "seq.txt").write_text("\n".join(listing) + "\n")
    out = run("loops", f"@{tmp_path / 'seq.txt'}", "--feature", "orb", "--exclude-recent", "40",
              "--sequence", "10", "--train-frames", str(ROUTE_FRAMES), "--json")
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    loops, summary = rows[:-1], rows[-1]["summary"]
    assert summary["skipped"] == 1 and summary["frames"] == 2 * ROUTE_FRAMES + 1  # every position read
    assert "vocabtree: warning: frame 1 skipped:" in out.stderr
    assert loops and all(listing[r["frame"]] == r["path"] and listing[r["match"]] == r["match_path"]
                         for r in loops)
