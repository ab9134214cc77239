"""One index for every layout: the service, ``update-vocab``, ``list`` and the other commands answer
a sharded database, and one whose shards are held by Dask actors, as they answer one database of
the same images."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import kill_after, run, textured, wait_until, writing
from fastapi.testclient import TestClient
from test_serve import AUTH, KEY, jpeg, post_image, upload

import vocabtree as vt
from vocabtree.config import ServeConfig
from vocabtree.serve import Service, create_app

#: Every 5th UKBench image: the queries the tests compare (benchmarks/layouts.py asks all 56).
EVERY = 5


@pytest.fixture(scope="module")
def sharded(ukb56d, tmp_path_factory):
    """ukb56+d in 3 shards, built through the CLI with the same vocabulary (ids equal the plain
    database's: image k goes to shard k % 3 as local id k // 3)."""
    db = tmp_path_factory.mktemp("layouts") / "db3"
    run("add", db, ukb56d["ukb"], ukb56d["distractors"], "--vocab", ukb56d["vocab"], "--shards", "3")
    return db


def answers(client, images, **params) -> list[list[tuple]]:
    """(id, path, score, inliers, verified) of each result of each query, through the API."""
    out = []
    for path in images:
        r = post_image(client, path.read_bytes(), **params)
        assert r.status_code == 200, r.text
        out.append([(h["id"], h["path"], h["score"], h.get("inliers"), h.get("verified"))
                    for h in r.json()["results"]])
    return out


def same(a: list[list[tuple]], b: list[list[tuple]]) -> None:
    """The same ids, paths and order, scores within 1e-5 and the same verification."""
    def but_scores(x):
        return [[(i, p, n, v) for i, p, _, n, v in q] for q in x]

    def scores(x):
        return [s for q in x for _, _, s, _, _ in q]

    assert but_scores(a) == but_scores(b)
    np.testing.assert_allclose(scores(a), scores(b), rtol=1e-5)


def served(path, **kw) -> tuple[Service, TestClient]:
    service = Service(path, ServeConfig(write_wait=5), api_key=KEY, **kw)
    return service, TestClient(create_app(service))


@pytest.mark.parametrize("layout", ["sharded", "dask local:2"])
def test_the_service_answers_every_layout_as_one_database(ukb56d, sharded, layout):
    images = ukb56d["images"][::EVERY]
    one, one_client = served(ukb56d["db"])
    many, many_client = served(sharded, dask="local:2" if layout.startswith("dask") else None)
    with one_client, many_client:
        assert many_client.get("/api/health").json()["images"] == 93
        for params in ({"verify": "false"}, {"verify": "true"}):
            same(answers(many_client, images, top=8, **params), answers(one_client, images, top=8, **params))
        page = {"offset": 40, "limit": 7}

        def rows(client):
            return [{k: v for k, v in r.items() if k != "added_at"}
                    for r in client.get("/api/images", params=page).json()["images"]]

        assert rows(many_client) == rows(one_client) and len(rows(one_client)) == 7
        assert many_client.get("/api/images/41").json()["path"] == \
            one_client.get("/api/images/41").json()["path"]
    many.close()
    one.close()


def test_a_real_scheduler_and_two_workers_serve_the_shards(ukb56d, sharded, scheduler):
    images = ukb56d["images"][::2 * EVERY]
    one, one_client = served(ukb56d["db"])
    many, many_client = served(sharded, dask=scheduler)
    with one_client, many_client:
        same(answers(many_client, images, top=6, verify="true"),
             answers(one_client, images, top=6, verify="true"))
    many.close()
    one.close()


@pytest.mark.parametrize("dask", [None, "local:2"])
def test_uploads_go_to_the_least_filled_shard_and_deletes_to_the_right_one(ukb56d, sharded, tmp_path, dask):
    db = tmp_path / "db3"
    shutil.copytree(sharded, db)
    service, client = served(db, dask=dask)
    query = ukb56d["images"][12].read_bytes()
    errors, answered = [], []

    def ask():
        for _ in range(3):
            r = post_image(client, query, top=4)
            (answered if r.status_code == 200 and r.json()["results"][0]["id"] == 12 else errors).append(r)

    with client:
        threads = [threading.Thread(target=ask) for _ in range(2)]
        for t in threads:
            t.start()
        ids = [upload(client, f"u{k}.jpg", jpeg(textured(60 + k))).json()["ids"][0] for k in range(4)]
        for t in threads:
            t.join()
        assert not errors and len(answered) == 6
        # 31 images in each shard: the uploads go to shards 0, 1, 2, then 0 again
        assert [i % 3 for i in ids] == [0, 1, 2, 0] and ids[:3] == [93, 94, 95]
        for k, i in enumerate(ids):
            assert post_image(client, jpeg(textured(60 + k)), top=1).json()["results"][0]["id"] == i
        r = client.delete(f"/api/images/{ids[1]}", headers=AUTH)
        assert r.status_code == 200 and r.json()["images"] == 96
        assert client.get(f"/api/images/{ids[1]}").status_code == 404
        assert client.delete("/api/images/1000", headers=AUTH).status_code == 404
    service.close()
    with vt.ShardedDatabase.open(db) as d:
        assert [len(s) for s in d.shards] == [33, 31, 32]
        assert d.shards[1].paths([ids[1] // 3]) == {} and d.shards[0].paths([ids[3] // 3])


def test_sharded_pages_are_read_from_where_they_start(ukb56d, sharded, tmp_path):
    db = tmp_path / "db3"
    shutil.copytree(sharded, db)
    run("remove", db, "0", "4", "5", "50", "92")
    with vt.open_database(db) as d:
        everything = d.rows()
        assert [r["id"] for r in everything] == sorted(set(range(93)) - {0, 4, 5, 50, 92})
        for offset, limit in ((0, 3), (1, 4), (3, 10), (45, 5), (86, 10), (88, 3), (500, 2)):
            assert d.rows(offset, limit) == everything[offset: offset + limit], (offset, limit)
    out = [json.loads(line) for line in
           run("list", db, "--offset", "2", "--limit", "3", "--json").stdout.splitlines()]
    assert [r["id"] for r in out] == [3, 6, 7]


def _update(db, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vocabtree.cli", "--no-progress", "-q", "update-vocab",
                             str(db), "--seed", "1", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _query_json(db, images) -> list[str]:
    return run("query", db, *images, "--top", "6", "--json", "--verify").stdout.splitlines()


def test_update_vocab_on_shards_is_the_update_of_one_database(ukb56d, sharded, tmp_path):
    images = ukb56d["images"][::EVERY]
    one, many = tmp_path / "db", tmp_path / "db3"
    shutil.copytree(ukb56d["db"], one)
    shutil.copytree(sharded, many)
    reader = vt.open_database(many)
    for db in (one, many):
        assert _update(db).wait() == 0
    with vt.open_database(one) as a, vt.open_database(many) as b:
        assert a.vocabulary_digest == b.vocabulary_digest and b.info()["vocabulary"]["updated"]
        np.testing.assert_allclose(a.idf(), b.idf(), rtol=1e-6)
    assert _query_json(many, images) == [q.replace(str(one), str(many)) for q in _query_json(one, images)]
    assert reader.refresh() and reader.vocabulary_digest != vt.Database.open(ukb56d["db"]).vocabulary_digest
    assert reader.query(images[3], top=1)[0].path == str(images[3])
    reader.close()
    assert sorted(p.name for p in many.iterdir()) == ["shard-000-v1", "shard-001-v1", "shard-002-v1",
                                                      "shards.json", "vocabulary.vtv"]
    run("add", many, ukb56d["images"][0].parent / "ukbench00000.jpg")  # already indexed: nothing to do
    run("remove", many, "7")
    assert len(vt.open_database(many)) == 92


def test_queries_go_on_during_a_sharded_update_and_kill_9_keeps_the_old_answers(ukb56d, sharded, tmp_path):
    """Readers answer throughout an update; killed at any point before its one switch, an update
    leaves the old answers, after it the new ones of an update run to its end: never a mixture."""
    probe = ukb56d["images"][9:10]
    db, done = tmp_path / "db3", tmp_path / "done"
    shutil.copytree(sharded, db)
    shutil.copytree(sharded, done)
    old = _query_json(db, probe)
    t0 = time.monotonic()
    proc = _update(done)
    assert wait_until(lambda: writing(done / "shard-000") or proc.poll() is not None)  # under way
    answered = 0
    with vt.open_database(done) as reader:
        while proc.poll() is None:
            reader.refresh()
            hits = reader.query(probe[0], top=3)
            assert hits[0].path == str(probe[0])
            answered += 1
    took = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr.read()
    assert answered >= 1
    assert sorted(p.name for p in done.iterdir() if p.is_dir()) == [f"shard-00{k}-v1" for k in range(3)]
    new = _query_json(done, probe)
    assert new != old
    for share in (0.3, 0.75):  # in the training, in the copies' re-quantisation
        kill_after(_update(db), share * took)
        got = _query_json(db, probe)
        assert got in (old, new), share
        if got != old:
            shutil.rmtree(db)
            shutil.copytree(sharded, db)


def test_every_command_reads_every_layout(ukb56d, sharded, tmp_path):
    query = ukb56d["images"][3]
    run("pairs", sharded, "-o", tmp_path / "pairs.txt", "--top", "2")
    assert len((tmp_path / "pairs.txt").read_text().splitlines()) >= 93
    run("show", sharded, query, "-o", tmp_path / "show.png", "--top", "3")
    assert (tmp_path / "show.png").stat().st_size > 1000
    info = json.loads(run("info", sharded).stdout)
    assert info["shards"] == 3 and info["images"] == 93
    listed = [json.loads(line) for line in
              run("list", sharded, "--limit", "3", "--offset", "90", "--json").stdout.splitlines()]
    assert [r["id"] for r in listed] == [90, 91, 92]
    r = run("serve", sharded, "--dask", "nowhere", ok=False)
    assert r.returncode == 2 and "tcp://host:port" in r.stderr


def test_shards_weighed_by_their_vocabulary_rank_as_one_database_and_read_no_postings(vocab, image_dir,
                                                                                       tmp_path, monkeypatch):
    """``--idf vocabulary``: every shard scores with the word weights the vocabulary carries, so
    16 shards rank as one database weighed so, and opening them, an upload to one, the refresh
    and the first query after it read no postings at all (with ``idf images`` the open alone reads
    every shard's)."""
    from vocabtree import kernels

    pics = [str(p) for p in sorted(image_dir.glob("*.jpg"))]
    for name, extra in (("one", []), ("sixteen", ["--shards", "16"])):
        run("add", tmp_path / name, *pics[:7], "--vocab", vocab, "--idf", "vocabulary", *extra)
    ranked = [[(r["path"], round(r["score"], 5)) for r in json.loads(
        run("query", tmp_path / name, pics[7], "--json", "--no-verify").stdout)["results"]]
        for name in ("one", "sixteen")]
    assert ranked[0] == ranked[1] and len(ranked[0]) == 7
    assert json.loads(run("info", tmp_path / "sixteen").stdout)["idf"] == "vocabulary"
    reads = []
    real = kernels.accumulate_norms
    monkeypatch.setattr(kernels, "accumulate_norms", lambda *a: (reads.append(a[0].size), real(*a))[1])
    with vt.open_database(tmp_path / "sixteen") as reader:
        with vt.open_database(tmp_path / "sixteen", writable=True) as writer:
            writer.add([pics[7]])
        assert reader.refresh() and reader.query(pics[7], verify=False)[0].path == pics[7]
    assert reads == []
    with vt.Database.open(tmp_path / "one") as plain:
        assert plain.config.idf == "vocabulary" and np.array_equal(plain.idf(), vt.Vocabulary.load(vocab).idf)


def test_a_sharded_writer_twin_and_a_refresh_that_changed_nothing_read_no_postings(vocab, image_dir, tmp_path,
                                                                                    monkeypatch):
    """Norms are recomputed from the postings only when the idf a shard scores with changes: not
    for a writer twin (it shares the reader's shards and their idf), nor for a refresh after
    which every shard scores as before, nor when opening one shard (its own idf is the
    collection's: the stored norms hold)."""
    from vocabtree import kernels

    db = tmp_path / "db"
    run("add", db, *[str(p) for p in sorted(image_dir.glob("*.jpg"))], "--vocab", vocab, "--shards", "4")
    reads = []
    real = kernels.accumulate_norms
    monkeypatch.setattr(kernels, "accumulate_norms", lambda *a: (reads.append(a[0].size), real(*a))[1])
    with vt.open_database(db) as reader:
        opened = len(reads)
        with reader.writer():
            pass
        reader.refresh()
        assert opened > 0 and len(reads) == opened
    run("add", tmp_path / "one", *[str(p) for p in sorted(image_dir.glob("*.jpg"))], "--vocab", vocab,
        "--shards", "1")
    before = len(reads)
    with vt.open_database(tmp_path / "one") as alone:  # the collection's idf is the shard's own
        assert len(alone) == 8 and len(reads) == before
