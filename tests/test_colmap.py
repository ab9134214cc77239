"""COLMAP in and out: a database made by pycolmap's own feature extraction (graf and three UKBench
groups) is trained on and indexed from its stored features, its pairs found, and the verified
matches written back let pycolmap's incremental mapper register the graf images with no other
matcher. Damaged and foreign databases are one-line errors."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest
from conftest import run

from vocabtree import Database
from vocabtree.io import colmap

pycolmap = pytest.importorskip("pycolmap")

GRAF = [f"img{k}.ppm" for k in range(1, 7)]
UKB = [f"ukbench{i:05d}.jpg" for i in range(12)]  # groups 0-2


@pytest.fixture(scope="module")
def colmap_db(shared_data, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("colmap")
    pycolmap.logging.log_dir = str(tmp)  # COLMAP's log files, otherwise left in the system temp folder
    images = tmp / "images"
    images.mkdir()
    for name in GRAF:
        shutil.copy(shared_data / "graf" / name, images / name)
    for name in UKB:
        shutil.copy(shared_data / "ukbench56" / "images" / name, images / name)
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.first_octave = 0  # no upsampled octave: 4x faster, ~1,500 features an image
    opts.num_threads = 1  # image ids in name order: COLMAP numbers images as its threads finish
    pycolmap.extract_features(tmp / "database.db", images, extraction_options=opts)
    run("train", "--colmap", tmp / "database.db", "-o", tmp / "v.vtv", "--depth", "4", "--seed", "0")
    run("add", tmp / "db", "--colmap", tmp / "database.db", "--vocab", tmp / "v.vtv")
    return tmp


def test_colmap_features_are_indexed_and_pair_the_groups(colmap_db):
    tmp = colmap_db
    with Database.open(tmp / "db") as db:
        names = sorted(r["path"] for r in db.rows())
        assert names == sorted(GRAF + UKB)
        con = sqlite3.connect(tmp / "database.db")
        first = con.execute("SELECT i.image_id, k.rows, k.data FROM images i "
                            "JOIN keypoints k USING (image_id) WHERE i.name = 'img1.ppm'").fetchone()
        kp = db.keypoints(db.ids_of(["img1.ppm"])["img1.ppm"][0])
        assert len(kp["xy"]) == first[1]  # every stored feature, in COLMAP's order
        stored = np.frombuffer(first[2], np.float32).reshape(first[1], -1)
        assert np.allclose(kp["xy"], stored[:, :2], atol=0.01)
    r = run("add", tmp / "db", "--colmap", tmp / "database.db")  # again: nothing new
    assert "added 0 images" in r.stdout and "18 already indexed" in r.stdout
    run("pairs", tmp / "db", "--top", "3", "--directed", "--verify", "-o", tmp / "pairs.txt")
    lines = (tmp / "pairs.txt").read_text().splitlines()
    assert len(lines) == 3 * 18 and len(set(lines)) == len(lines)
    partners: dict[str, set[str]] = {}
    for line in lines:
        a, b = line.split()
        assert a != b
        partners.setdefault(a, set()).add(b)
    found = [len(partners[name] & ({UKB[j] for j in range(4 * (i // 4), 4 * (i // 4) + 4)} - {name}))
             for i, name in enumerate(UKB)]
    assert min(found) >= 1 and sum(found) >= 30  # of 36 (33 here; the full-size run in docs/interop.md)


def test_written_matches_let_colmap_map_graf(colmap_db, tmp_path):
    tmp = colmap_db
    db_copy = tmp_path / "database.db"
    shutil.copy(tmp / "database.db", db_copy)
    run("pairs", tmp / "db", "--top", "5", "-o", tmp_path / "pairs.txt", "--colmap", db_copy,
        "--write-matches")
    con = sqlite3.connect(db_copy)
    ids = dict(con.execute("SELECT name, image_id FROM images"))
    graf = {ids[n] for n in GRAF}
    rows = con.execute("SELECT pair_id, rows, config FROM two_view_geometries").fetchall()
    assert rows and all(n >= 15 for _, n, _ in rows)
    graf_pairs = [divmod(p, colmap.MAX_IMAGE_ID) for p, _, _ in rows
                  if set(divmod(p, colmap.MAX_IMAGE_ID)) <= graf]
    assert len(graf_pairs) >= 5 and all(a < b for a, b in graf_pairs)
    matches = {p: n for p, n in con.execute("SELECT pair_id, rows FROM matches")}
    assert all(matches[p] == n for p, n, _ in rows)
    con.close()
    out = tmp_path / "sparse"
    out.mkdir()
    # one thread: with the seed, the mapper's result is the same in every run (threads made it vary)
    options = pycolmap.IncrementalPipelineOptions(min_model_size=3, image_names=GRAF, random_seed=0,
                                                  num_threads=1)
    models = pycolmap.incremental_mapping(db_copy, tmp / "images", out, options=options)
    registered = {im.name for m in models.values() for im in m.images.values()}
    assert registered == set(GRAF)


def test_foreign_and_damaged_colmap_databases_are_one_line_errors(colmap_db, tmp_path):
    tmp = colmap_db
    (tmp_path / "text.db").write_text("not sqlite at all" * 20)
    sqlite3.connect(tmp_path / "other.db").execute("CREATE TABLE t (x)").connection.commit()
    broken = tmp_path / "broken.db"
    shutil.copy(tmp / "database.db", broken)
    con = sqlite3.connect(broken)
    con.execute("UPDATE keypoints SET data = substr(data, 1, 40) WHERE image_id = 1")
    con.commit()
    con.close()
    for bad, why in ((tmp_path / "missing.db", "no such COLMAP database"),
                     (tmp_path / "text.db", "not an SQLite"),
                     (tmp_path / "other.db", "not a COLMAP database"), (broken, "values for")):
        r = run("add", tmp_path / "new", "--colmap", bad, "--vocab", tmp / "v.vtv", ok=False)
        assert r.returncode == 1 and why in r.stderr and r.stderr.count("\n") == 1, (bad, r.stderr)
    r = run("add", tmp_path / "new", tmp / "images", "--colmap", tmp / "database.db",
            "--vocab", tmp / "v.vtv", ok=False)
    assert r.returncode == 2 and "give no IMAGES" in r.stderr
    r = run("pairs", tmp / "db", "-o", tmp_path / "p.txt", "--write-matches", ok=False)
    assert r.returncode == 2 and "--colmap" in r.stderr
    r = run("train", "--colmap", tmp / "database.db", "--feature", "orb", "-o", tmp_path / "v.vtv", ok=False)
    assert r.returncode == 2 and "holds SIFT" in r.stderr
