"""End-to-end: the real ``vocabtree`` command on real photographs from ../shared/data."""

from __future__ import annotations

import json
import shutil

import pytest
from conftest import run


@pytest.fixture
def ukb(ukb56d, tmp_path):
    """A copy of the session's ukb56+d database (tests here change it), its vocabulary, images."""
    shutil.copytree(ukb56d["db"], tmp_path / "db")
    shutil.copy(ukb56d["vocab"], tmp_path / "v.vtv")
    return tmp_path, ukb56d["images"]


def test_query_json_contract(ukb):
    tmp, imgs = ukb
    out = run("query", tmp / "db", imgs[0], imgs[5], "--top", "4", "--json", "--no-verify")
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["query"] for r in lines] == [str(imgs[0]), str(imgs[5])]
    for q, r in zip((imgs[0], imgs[5]), lines, strict=True):
        res = r["results"]
        assert len(res) == 4 and set(res[0]) == {"id", "path", "score"}
        assert res[0]["path"] == str(q)  # exactly the string given to add
        assert [x["score"] for x in res] == sorted((x["score"] for x in res), reverse=True)
        group = int(q.stem[-5:]) // 4
        same = sum(int(x["path"][-9:-4]) // 4 == group for x in res if "ukbench" in x["path"])
        assert same >= 3
    # by default the candidates are verified: the same fields and more, verified results first
    out = run("query", tmp / "db", imgs[0], "--top", "4", "--json")
    res = json.loads(out.stdout)["results"]
    assert set(res[0]) == {"id", "path", "score", "inliers", "verified", "model"}
    assert res[0]["path"] == str(imgs[0]) and res[0]["verified"]
    flags = [x["verified"] for x in res]
    assert flags == sorted(flags, reverse=True)


def test_info_remove_and_duplicates(ukb, tmp_path):
    tmp, imgs = ukb
    info = json.loads(run("info", tmp / "db").stdout)
    n = info["images"]
    assert n == 93 and info["postings"] > 0 and info["vocabulary"]["depth"] == 4
    assert info["words"] == info["vocabulary"]["words"] > 1000
    again = run("add", tmp / "db", imgs[0])
    assert "1 already indexed" in again.stdout
    run("remove", tmp / "db", "0")
    assert json.loads(run("info", tmp / "db").stdout)["images"] == n - 1
    out = run("query", tmp / "db", imgs[0], "--top", "3", "--json")
    assert all(r["id"] != 0 for r in json.loads(out.stdout)["results"])
    bad = run("remove", tmp / "db", "0", ok=False)
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "no image with id 0" in bad.stderr


def test_batch_with_bad_files(ukb, tmp_path):
    tmp, imgs = ukb
    (tmp_path / "zero.jpg").write_bytes(b"")
    (tmp_path / "cut.jpg").write_bytes(imgs[1].read_bytes()[:5000])
    out = run("add", tmp_path / "db2", imgs[2], tmp_path / "zero.jpg", tmp_path / "cut.jpg", imgs[3],
              "--vocab", tmp / "v.vtv", ok=False)
    assert out.returncode == 1
    assert "added 2 images" in out.stdout
    assert "zero.jpg: empty file" in out.stderr and "cut.jpg: truncated" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["query", "/nonexistent/db", "x.jpg"], "/nonexistent/db: no such database"),
        (["add", "/tmp/vt-new-db-without-vocab", "x.jpg"], "give --vocab"),
        (["info", "/etc"], "/etc: not a vocabtree database"),
        (["train", "/nonexistent.jpg", "-o", "/tmp/x.vtv"], "no descriptors"),
    ],
)
def test_errors_are_one_line(args, message):
    out = run(*args, ok=False)
    assert out.returncode != 0
    assert message in out.stderr and "Traceback" not in out.stderr


def test_ukb56_protocol_ns_score(ukb56d):
    """ukb56+d through train/add/query (one seed): the N-S score stays above 3.88, and
    verification never lowers it."""
    out = run("query", ukb56d["db"], ukb56d["ukb"], "--top", "20", "--verify", "--json")
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(rows) == 56 and all(len(r["results"]) == 20 for r in rows)
    out = run("query", ukb56d["db"], ukb56d["ukb"], "--top", "4", "--no-verify", "--json")
    unverified = [json.loads(line)["results"] for line in out.stdout.splitlines()]

    def group(path):
        name = path.rsplit("/", 1)[-1]
        return int(name[7:12]) // 4 if name.startswith("ukbench") else None

    def ns(rankings):
        return sum(sum(group(h["path"]) == group(r["query"]) for h in top[:4])
                   for r, top in zip(rows, rankings, strict=True)) / 56

    verified = ns([r["results"] for r in rows])
    plain = ns(unverified)
    assert plain >= 3.88 and verified >= plain


def test_graf_verified_homographies(shared_data, tmp_path):
    """graf img1-img6 + the distractors; img1 queries with --verify: img2-img4 are verified and
    their homographies are within 3 px (mean corner error) of the ground truth; with
    --affine-views img5 and img6 too."""
    import numpy as np

    from vocabtree.eval import corner_error

    graf, dis = shared_data / "graf", shared_data / "distractors" / "skimage"
    imgs = [graf / f"img{i}.ppm" for i in range(1, 7)]
    run("train", *imgs, dis, "-o", tmp_path / "v.vtv")
    run("add", tmp_path / "db", *imgs, dis, "--vocab", tmp_path / "v.vtv")
    out = json.loads(run("query", tmp_path / "db", imgs[0], "--verify", "--json", "--top", "10").stdout)
    by_name = {r["path"].rsplit("/", 1)[-1]: r for r in out["results"]}
    assert out["results"][0]["path"] == str(imgs[0]) and out["results"][0]["verified"]
    for k in (2, 3, 4):
        r = by_name[f"img{k}.ppm"]
        assert r["verified"] and r["model"]["type"] == "homography", r
        truth = np.loadtxt(graf / f"H1to{k}p")
        assert corner_error(np.array(r["model"]["matrix"]), truth, 800, 640) < 3.0
    # verified results come first, each with at least as many inliers as the next
    ver = [r["inliers"] for r in out["results"] if r["verified"]]
    assert ver == sorted(ver, reverse=True)
    assert all(not r["verified"] for r in out["results"][len(ver):])
    assert not any(r["verified"] for r in out["results"] if "graf" not in r["path"])
    # img5 (60 degrees) and img6 (70) verify only through the query's affine views
    assert not by_name["img5.ppm"]["verified"] and not by_name["img6.ppm"]["verified"]
    tilted = json.loads(run("query", tmp_path / "db", imgs[0], "--affine-views", "4", "--json").stdout)
    by_name = {r["path"].rsplit("/", 1)[-1]: r for r in tilted["results"]}
    for k in range(2, 7):
        r = by_name[f"img{k}.ppm"]
        assert r["verified"] and r["model"]["type"] == "homography", r
        truth = np.loadtxt(graf / f"H1to{k}p")
        assert corner_error(np.array(r["model"]["matrix"]), truth, 800, 640) < 3.0
    assert not any(r["verified"] for r in tilted["results"] if "graf" not in r["path"])
    png = tmp_path / "show.png"
    run("show", tmp_path / "db", imgs[0], "--top", "6", "--affine-views", "4", "-o", png)
    import cv2

    drawn = cv2.imread(str(png))
    assert drawn is not None and drawn.shape[0] >= 6 * 360
    for bad in (tmp_path / "out.xyz", tmp_path / "no" / "dir.png"):
        out = run("show", tmp_path / "db", imgs[0], "-o", bad, ok=False)
        assert out.returncode == 1 and "cannot write the image" in out.stderr
        assert "Traceback" not in out.stderr
