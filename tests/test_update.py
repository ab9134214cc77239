"""update-vocab: a database retrained on its own descriptors keeps its images, ids, paths
and metadata, answers as one made afresh with the new vocabulary (the N-S gain is measured in
benchmarks/update.py), is read by other processes throughout, and survives kill -9 at any point
of the update."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest
from conftest import kill_after, run, wait_until, writing

from vocabtree import Database
from vocabtree.storage.store import DATA

UKB = [f"ukbench{i:05d}.jpg" for i in range(16)]


@pytest.fixture(scope="module")
def foreign_db(shared_data, tmp_path_factory):
    """16 UKBench images + the distractors, indexed with a vocabulary of the distractors alone."""
    tmp = tmp_path_factory.mktemp("update")
    dis = shared_data / "distractors"
    run("train", dis, "-o", tmp / "d.vtv", "--depth", "3", "--seed", "0")
    run("add", tmp / "db", *[shared_data / "ukbench56" / "images" / n for n in UKB], dis,
        "--vocab", tmp / "d.vtv")
    return tmp


def queries(db_path, shared_data) -> list[str]:
    return run("query", db_path, *[shared_data / "ukbench56" / "images" / n for n in UKB[::3]], "--top", "5",
               "--json").stdout.splitlines()


def test_update_keeps_the_images_and_answers_as_a_fresh_database(foreign_db, shared_data, tmp_path):
    db_path = tmp_path / "db"
    shutil.copytree(foreign_db / "db", db_path)
    with Database.open(db_path) as db:
        before = {r["id"]: r["path"] for r in db.rows()}
        old_digest = db.vocabulary_digest
    reader = Database.open(db_path)  # open across the update: follows it on refresh
    r = run("update-vocab", db_path, "--seed", "1")
    assert "retrained on" in r.stdout
    # the same as a database made afresh from the same images with the new vocabulary
    with Database.open(db_path) as db:
        shutil.copy(db.core.st.vocabulary_path(), tmp_path / "new.vtv")
    run("add", tmp_path / "fresh", *[shared_data / "ukbench56" / "images" / n for n in UKB],
        shared_data / "distractors", "--vocab", tmp_path / "new.vtv")
    assert queries(db_path, shared_data) == [q.replace(str(tmp_path / "fresh"), str(db_path))
                                             for q in queries(tmp_path / "fresh", shared_data)]
    with Database.open(db_path) as db:
        assert {r["id"]: r["path"] for r in db.rows()} == before
        info = db.info()
        assert info["vocabulary"]["updated"] and db.vocabulary_digest != old_digest
        assert info["vocabulary"]["sha256"] == db.vocabulary.digest
        gen = db.core.st.generation
        named = set(gen["segments"]) | {gen["state"], gen["vocabulary"]} | db.core.st.catalog.keypoint_files()
        assert set(os.listdir(db_path / DATA)) == named  # the old generation's files are gone
    assert reader.refresh() and reader.vocabulary.digest != old_digest
    hits = reader.query(shared_data / "ukbench56" / "images" / UKB[5], top=1)
    assert hits[0].path.endswith(UKB[5])
    reader.close()
    r = run("add", db_path, shared_data / "ukbench56" / "images", "--vocab", foreign_db / "d.vtv", ok=False)
    assert r.returncode == 2 and "not this database's vocabulary" in r.stderr
    run("add", db_path, shared_data / "ukbench56" / "images" / "ukbench00020.jpg")
    run("remove", db_path, "0")
    with Database.open(db_path) as db:
        assert len(db) == len(before)
        hits = db.query(shared_data / "ukbench56" / "images" / "ukbench00020.jpg", top=1)
        assert hits[0].path.endswith("ukbench00020.jpg")


def _update(db_path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "--no-progress", "-q", "update-vocab",
                             str(db_path), "--depth", "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _answers(db_path, probe) -> tuple[str, list]:
    with Database.open(db_path) as db:
        return db.vocabulary_digest, [(h.id, round(h.score, 6)) for h in db.query(probe, top=5)]


def test_queries_succeed_during_the_update_and_kill_9_keeps_the_database(foreign_db, shared_data, tmp_path):
    """Killed at any point, an update leaves the old answers, or (once it committed) the new ones
    of an update run to its end: never a mixture."""
    db_path = tmp_path / "db"
    shutil.copytree(foreign_db / "db", db_path)
    probe = shared_data / "ukbench56" / "images" / UKB[9]
    old = _answers(db_path, probe)
    done = tmp_path / "done"
    shutil.copytree(foreign_db / "db", done)
    t0 = time.monotonic()
    assert _update(done).wait() == 0
    took = time.monotonic() - t0
    new = _answers(done, probe)
    assert new[0] != old[0]
    for share in (0.15, 0.45, 0.75):  # into the sampling, the training, the re-quantisation
        kill_after(_update(db_path), share * took)
        got = _answers(db_path, probe)
        assert got in (old, new), share
        if got == new:  # it had committed: start again from the old state
            shutil.rmtree(db_path)
            shutil.copytree(foreign_db / "db", db_path)
    with Database.open(db_path, writable=True) as db:  # a writer clears what the kills left
        gen = db.core.st.generation
        named = set(gen["segments"]) | {gen["state"]} | db.core.st.catalog.keypoint_files()
        assert set(os.listdir(db_path / DATA)) == named
    proc = _update(db_path)
    assert wait_until(lambda: writing(db_path) or proc.poll() is not None)  # the update is under way
    answered = []
    while writing(db_path):  # before its commit: the old generation answers, every time
        answered.append(_answers(db_path, probe))
    assert proc.wait() == 0, proc.stderr.read()
    assert answered and all(a == old for a in answered[:-1])  # the last may follow the commit
    assert _answers(db_path, probe)[0] != old[0]
    with Database.open(db_path) as db:
        assert db.info()["vocabulary"]["depth"] == 4


def test_update_on_dask_workers_is_the_local_update(foreign_db, shared_data, tmp_path):
    pytest.importorskip("distributed")
    for name in ("local", "dask"):
        shutil.copytree(foreign_db / "db", tmp_path / name)
    run("update-vocab", tmp_path / "local", "--seed", "2")
    run("update-vocab", tmp_path / "dask", "--seed", "2", "--dask", "local:2")
    with Database.open(tmp_path / "local") as a, Database.open(tmp_path / "dask") as b:
        assert a.vocabulary_digest == b.vocabulary_digest
    assert queries(tmp_path / "dask", shared_data) == queries(tmp_path / "local", shared_data)


def test_the_update_says_where_its_descriptors_came_from(vocab, image_dir, tmp_path):
    """A compact store (the default) keeps codes, not descriptors: its images are read again, and
    the report says so; a full store's descriptors are read from the database alone."""
    images = tmp_path / "imgs"
    shutil.copytree(image_dir, images)
    for keypoints, says in (("compact", "descriptors read again from 8 images"),
                            ("full", "stored descriptors of 8 images")):
        db = tmp_path / keypoints
        run("add", db, images, "--vocab", vocab, "--keypoints", keypoints)
        out = run("update-vocab", db, "--depth", "2", "--branching", "4")
        assert says in out.stdout, out.stdout
    with Database.open(tmp_path / "full", writable=True) as db:
        assert db.update_vocabulary(depth=2, branching=4)["descriptors"] == "stored"
    (images / "scene0_a.jpg").unlink()  # a compact store needs its images; a full one never reads them
    out = run("update-vocab", tmp_path / "compact", ok=False)
    assert out.returncode == 1 and out.stderr.count("\n") == 1 and "scene0_a.jpg" in out.stderr
    assert run("update-vocab", tmp_path / "full", "--depth", "2").returncode == 0
