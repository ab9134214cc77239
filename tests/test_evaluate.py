"""Metrics against hand-computed cases, dataset layouts on synthetic trees, evaluate end to end."""

from __future__ import annotations

import json

import pytest
from conftest import run

import vocabtree as vt
from vocabtree import FormatError, Vocabulary
from vocabtree import eval as ev
from vocabtree.config import QueryConfig, TreeConfig


def test_average_precision_hand_cases():
    # hit at 1 (R .5, P 1), miss, hit at 3 (R 1, P 2/3): .5 + .5 * (1/2 + 2/3) / 2
    assert ev.average_precision([1, 0, 2], {1, 2}) == pytest.approx(0.5 + 0.5 * (0.5 + 2 / 3) / 2)
    # junk is skipped as if absent
    assert ev.average_precision([1, 9, 0, 2], {1, 2}, junk={9}) == pytest.approx(0.79166667)
    assert ev.average_precision([1], {1, 2}) == pytest.approx(0.5)
    assert ev.average_precision([], {1}) == 0.0
    assert ev.average_precision([3, 4], set()) == 0.0
    assert ev.average_precision([2, 1], {1, 2}) == pytest.approx(1.0)


def test_ns_score_and_recall():
    rankings = [[0, 1, 2, 3, 9], [5, 8, 4, 0], []]
    relevant = [{0, 1, 2, 3}, {4, 5, 6, 7}, {1}]
    assert ev.ns_score(rankings, relevant) == pytest.approx((4 + 2 + 0) / 3)
    assert ev.recall_at(rankings, relevant, 1) == pytest.approx(2 / 3)
    assert ev.recall_at([[8, 9, 4]], [{4}], 2) == 0.0
    assert ev.recall_at([], [], 5) == 0.0
    assert ev.ns_score([], []) == 0.0


def test_precision_recall_with_ties():
    pr = ev.precision_recall([0.9, 0.8, 0.8, 0.3], [True, False, True, True])
    assert pr["precision"] == pytest.approx([1.0, 2 / 3, 0.75])  # the two 0.8s are cut together
    assert pr["recall"] == pytest.approx([0.25, 0.5, 0.75])
    assert pr["recall_at_100_precision"] == pytest.approx(0.25)
    assert pr["auc"] == pytest.approx(0.25 + 0.25 * (1 + 2 / 3) / 2 + 0.25 * (2 / 3 + 0.75) / 2)
    empty = ev.precision_recall([], [])
    assert empty["auc"] == 0.0 and empty["recall_at_100_precision"] == 0.0
    assert ev.precision_recall([0.5], [False])["recall_at_100_precision"] == 0.0


def touch(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")


def test_ukbench_layout(tmp_path):
    for i in range(8):
        touch(tmp_path / "ukb" / f"ukbench{i:05d}.jpg")
    touch(tmp_path / "ukb" / "notes.jpg")  # not a UKBench name: ignored
    touch(tmp_path / "d" / "a.png")
    p = ev.ukbench(tmp_path / "ukb", [tmp_path / "d"])
    assert len(p.database) == 9 and len(p.queries) == 8
    assert p.relevant[5] == {4, 5, 6, 7}
    with pytest.raises(FormatError, match="no ukbenchNNNNN"):
        ev.ukbench(tmp_path / "d")


def test_groups_layout(tmp_path):
    for name in ("a1.jpg", "a2.jpg", "b1.png", "a3.jpg", "loose.jpg"):
        touch(tmp_path / "g" / name)
    touch(tmp_path / "d" / "x.png")
    gt = tmp_path / "gt.json"
    gt.write_text(json.dumps({"a1.jpg": "a", "a2.jpg": "a", "a3.jpg": "a", "b1.png": "b"}))
    p = ev.groups(tmp_path / "g", gt, [tmp_path / "d"])
    names = [n.rsplit("/", 1)[-1] for n in p.database]
    assert names[:4] == sorted(["a1.jpg", "a2.jpg", "a3.jpg", "b1.png"]) and names[4] == "x.png"
    assert len(p.queries) == 4 and p.junk == [{0}, {1}, {2}, {3}]  # the image not in gt: ignored
    a1 = names.index("a1.jpg")
    assert p.relevant[a1] == {names.index("a2.jpg"), names.index("a3.jpg")}
    assert p.relevant[names.index("b1.png")] == set()
    gt.write_text("[1, 2]")
    with pytest.raises(FormatError, match="gt.json: cannot read ground truth"):
        ev.groups(tmp_path / "g", gt)
    gt.write_text(json.dumps({"other.jpg": "a"}))
    with pytest.raises(FormatError, match="none of the images"):
        ev.groups(tmp_path / "g", gt)


def test_holidays_layout(tmp_path):
    for n in (100000, 100001, 100002, 100100, 100101):
        touch(tmp_path / f"{n}.jpg")
    p = ev.holidays(tmp_path)
    assert [q.rsplit("/", 1)[1] for q in p.queries] == ["100000.jpg", "100100.jpg"]
    assert p.relevant == [{1, 2}, {4}] and p.junk == [{0}, {3}]


def test_oxford_layout(tmp_path):
    for n in ("all_souls_1", "all_souls_2", "all_souls_3", "other"):
        touch(tmp_path / "img" / f"{n}.jpg")
    gt = tmp_path / "gt"
    gt.mkdir()
    (gt / "all_souls_1_query.txt").write_text("oxc1_all_souls_1 10 20 300.5 400\n")
    (gt / "all_souls_1_good.txt").write_text("all_souls_2\n")
    (gt / "all_souls_1_ok.txt").write_text("all_souls_1\n")
    (gt / "all_souls_1_junk.txt").write_text("all_souls_3\n")
    p = ev.oxford(tmp_path / "img", gt)
    assert p.queries[0].endswith("all_souls_1.jpg") and p.boxes == [(10, 20, 300.5, 400)]
    assert p.relevant == [{0, 1}] and p.junk == [{2}]


def test_vpr_and_homography_layouts(tmp_path):
    for i in range(4):
        touch(tmp_path / "ref" / f"{i:07d}.jpg")
        touch(tmp_path / "query" / f"{i:07d}.jpg")
    (tmp_path / "gt.json").write_text(json.dumps({"0": [0, 1], "2": [1, 2, 3], "3": [9]}))
    p = ev.vpr(tmp_path / "ref", tmp_path / "query", tmp_path / "gt.json")
    assert len(p.queries) == 3 and p.relevant == [{0, 1}, {1, 2, 3}, set()]
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(FormatError, match="bad.json: cannot read ground truth"):
        ev.vpr(tmp_path / "ref", tmp_path / "query", tmp_path / "bad.json")
    for n in ("img1.ppm", "img2.ppm", "img3.ppm"):
        touch(tmp_path / "seq" / n)
    (tmp_path / "seq" / "H1to2p").write_text("1 0 5\n0 1 0\n0 0 1\n")
    h = ev.homography(tmp_path / "seq")
    assert h.queries[0].endswith("img1.ppm") and h.relevant == [{1, 2}] and h.junk == [{0}]
    assert list(h.homographies) == [1] and h.homographies[1][0, 2] == 5
    (tmp_path / "seq" / "H1to3p").write_text("1 0 5\n0 1 x\n")
    with pytest.raises(FormatError, match="H1to3p: not a 3x3 matrix"):
        ev.homography(tmp_path / "seq")


def test_evaluate_homography_on_graf(shared_data, tmp_path):
    from vocabtree.cli import main

    seq = shared_data / "graf"
    settings = ev.Settings(tree=TreeConfig(depth=3), query=QueryConfig(verify=True))
    res = ev.run(ev.homography(seq), settings, tmp_path / "work")
    assert set(res["ranks"]) == {f"img{i}.ppm" for i in range(2, 7)}
    assert res["ranks"]["img2.ppm"] == 1  # the smallest viewpoint change ranks first
    assert res["recall@1"] == 1.0  # the query itself (in the database) is no miss
    errors = res["corner_error"]
    assert all(errors[f"img{i}.ppm"] < 3.0 for i in (2, 3, 4)), errors
    assert main(["evaluate", "homography", str(seq), "--depth", "3", "--plot", str(tmp_path / "ap.png")]) == 0
    assert (tmp_path / "ap.png").stat().st_size > 1000


def test_evaluate_ukbench_reproduces_train_add_query(ukb56d, tmp_path):
    """`evaluate ukbench --vocab V` gives exactly the N-S score of add / query --top 4 with V
    (16 UKBench photos and the skimage distractors)."""
    root = tmp_path / "ukb"
    root.mkdir()
    for src in ukb56d["images"][:16]:
        (root / src.name).symlink_to(src)
    dis = ukb56d["distractors"] / "skimage"
    out = json.loads(run("evaluate", "ukbench", root, "--distractors", dis, "--vocab", ukb56d["vocab"],
                         "--json", "--workdir", tmp_path / "work").stdout)
    run("add", tmp_path / "db", root, dis, "--vocab", ukb56d["vocab"])
    lines = run("query", tmp_path / "db", root, "--top", "4", "--json").stdout.splitlines()
    group = [int(json.loads(x)["query"][-9:-4]) // 4 for x in lines]
    hits = [sum(h["path"].endswith(".jpg") and "ukbench" in h["path"] and int(h["path"][-9:-4]) // 4 == g
                for h in json.loads(x)["results"]) for x, g in zip(lines, group, strict=True)]
    assert out["ns_score"] == pytest.approx(sum(hits) / len(hits), abs=1e-12)
    assert out["queries"] == 16 and out["database_images"] == 31 and 0.9 < out["map"] <= 1
    assert out["settings"]["depth"] == 4  # the vocabulary was reused, not trained again:
    reused = Vocabulary.load(tmp_path / "work" / "vocabulary.vtv")
    assert reused.digest == Vocabulary.load(ukb56d["vocab"]).digest


def test_evaluate_extracts_as_its_feature_options_say(graf_vocab, tmp_path):
    _, seq = graf_vocab
    out = json.loads(run("evaluate", "homography", seq, "--first-octave", "0", "--depth", "2", "--json",
                         "--workdir", tmp_path / "evaluation").stdout)
    assert out["settings"]["first_octave"] == 0
    assert vt.Vocabulary.load(tmp_path / "evaluation" / "vocabulary.vtv").feature.first_octave == 0
    bad = run("evaluate", "homography", seq, "--feature", "orb", "--first-octave", "0", ok=False)
    assert bad.returncode != 0 and len(bad.stderr.strip().splitlines()) == 1
    assert "first_octave applies to SIFT kinds only" in bad.stderr
