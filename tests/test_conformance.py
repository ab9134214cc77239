"""The conformance battery: every layout answers every call of the index interface as one plain
database of the same images does (faiss's ``IndexShards`` bar: the caller cannot tell). The
same synthetic images in a plain database, in three shards, and in three shards held by the
actors of a one-worker local Dask cluster; each test runs on the three (quick tier)."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from conftest import run, textured

import vocabtree as vt
from vocabtree.config import QueryConfig
from vocabtree.features import Upload, extract
from vocabtree.io.pairs import stored_query

LAYOUTS = ["plain", "sharded", "dask"]


@pytest.fixture(scope="module")
def built(vocab, image_dir, tmp_path_factory):
    """The eight synthetic images, added through the CLI in name order as one database and as
    three shards (the same ids: image k is shard k % 3's local id k // 3)."""
    root = tmp_path_factory.mktemp("conformance")
    run("add", root / "plain", image_dir, "--vocab", vocab)
    run("add", root / "sharded", image_dir, "--vocab", vocab, "--shards", "3")
    return root


@pytest.fixture(scope="module")
def cluster():
    from vocabtree.distributed import connect

    with connect("local:1") as client:
        yield client


@pytest.fixture(scope="module")
def reference(built):
    with vt.Database.open(built / "plain") as db:
        yield db


@pytest.fixture(params=LAYOUTS)
def layout(request, built, tmp_path):
    """A copy of the layout's database, opened as the layout opens it (writable: the tests may
    write), with the plain reference opened on its own copy."""
    kind = request.param
    source = built / ("plain" if kind == "plain" else "sharded")
    shutil.copytree(source, tmp_path / "db")
    shutil.copytree(built / "plain", tmp_path / "ref")
    dask = request.getfixturevalue("cluster") if kind == "dask" else None
    db = vt.open_database(tmp_path / "db", writable=False, dask=dask)
    ref = vt.Database.open(tmp_path / "ref")
    yield db, ref, tmp_path
    db.close()
    ref.close()


def hits(found) -> list[tuple]:
    return [(h.id, h.path, round(h.score, 5), None if h.verification is None else
             (h.verification.verified, h.verification.inliers)) for h in found]


def rows(found) -> list[dict]:
    """Catalogue rows less the time they were added (each layout was built by its own add)."""
    return [{k: v for k, v in r.items() if k != "added_at"} for r in found]


def test_catalogue_reads_answer_as_one_database(layout):
    db, ref, _ = layout
    assert len(db) == len(ref) == 8
    assert rows(db.rows()) == rows(ref.rows()) and rows(db.rows(3, 2)) == rows(ref.rows(3, 2))
    ids = [r["id"] for r in ref.rows()]
    assert db.paths(ids) == ref.paths(ids) and db.hashes() == ref.hashes()
    assert rows(db.entry(i) for i in ids) == rows(ref.entry(i) for i in ids)
    assert [db.locate(i) for i in ids] == [ref.locate(i) for i in ids]
    assert rows(db.rows_from(2, 3)) == rows(ref.rows_from(2, 3)) and db.count_below(5) == ref.count_below(5)
    paths = [r["path"] for r in ref.rows()[:3]]
    assert db.ids_of(paths) == ref.ids_of(paths)
    assert db.info()["images"] == ref.info()["images"] and db.vocabulary_digest == ref.vocabulary_digest
    np.testing.assert_allclose(db.idf(), ref.idf(), rtol=1e-6)


def test_scores_and_stored_features_answer_as_one_database(layout, image_dir):
    db, ref, _ = layout
    feats = extract(image_dir / "scene2_b.jpg", ref.vocabulary.feature)
    words = ref.vocabulary.quantize(feats.descriptors)
    for score in ("l1", "l2", "dot"):
        mine, theirs = db.scores(words, score=score), ref.scores(words, score=score)
        np.testing.assert_allclose(mine[: len(theirs)], theirs, rtol=1e-5)
        assert np.all(mine[len(theirs):] == -np.inf)  # shards' rows padded: ids no image has
    assert hits(db.query_words(words, top=5)) == hits(ref.query_words(words, top=5))
    ids = [r["id"] for r in ref.rows()]
    for i in ids:
        a, b = db.keypoints(i), ref.keypoints(i)
        assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)
    assert all(np.array_equal(x, y) for x, y in zip(db.words(ids), ref.words(ids), strict=True))
    sig = ref.vocabulary.embedding.signatures(feats.descriptors, words)
    mine, theirs = db.embedding_scores(sig, ids), ref.embedding_scores(sig, ids)
    assert mine.keys() == theirs.keys() and all(abs(mine[i] - theirs[i]) < 1e-9 for i in ids)
    v1, v2 = db.verify(feats, words, ids[:4]), ref.verify(feats, words, ids[:4])
    def outcome(found):
        return {i: (v.verified, v.inliers) for i, v in found.items()}

    assert outcome(v1) == outcome(v2)


@pytest.mark.parametrize("config", [QueryConfig(verify=False), QueryConfig(), QueryConfig(expand=0, top=3)])
def test_queries_from_an_image_its_features_or_the_store_answer_as_one_database(layout, image_dir, config):
    db, ref, _ = layout
    path = image_dir / "scene1_a.jpg"
    feats = extract(path, ref.vocabulary.feature)
    assert hits(db.query(path, config)) == hits(ref.query(path, config))
    assert hits(db.query(feats, config)) == hits(ref.query(feats, config))
    assert hits(db.query(stored_query(db, 3), config)) == hits(ref.query(stored_query(ref, 3), config))


def test_writes_then_reads_answer_as_one_database(layout):
    """An upload, then its removal, through each layout's writer: found as its own best match,
    then gone, as in one database."""
    db, ref, tmp = layout
    image = Upload("new.jpg", cv2.imencode(".jpg", textured(77))[1].tobytes())
    for index in (db, ref):
        with index.writer() as w:
            new = w.add([image]).ids
        index.refresh()
        assert len(new) == 1 and len(index) == 9
        best = index.query(image.data, top=1)[0]
        assert best.path == "new.jpg" and best.id == new[0]
        with index.writer() as w:
            w.remove(new)
        index.refresh()
        assert len(index) == 8 and all(h.path != "new.jpg" for h in index.query(image.data, top=8))
