"""Whole-image descriptors: VLAD and the fused score against plain loops, a database that keeps
them on every layout, the query modes, the CLI and the service, and sequences held through stops."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import run, textured

from vocabtree import Database, SequenceMatcher, Vocabulary
from vocabtree.config import SEQUENCE_WHOLE, QueryConfig, SequenceConfig
from vocabtree.errors import ParameterError
from vocabtree.features import extract_gray
from vocabtree.features.whole import WholeImage, dense_sift, described, fused, hog_length, quantised, vlad
from vocabtree.sharding import ShardedDatabase

ONLY = QueryConfig(whole="only", verify=False, top=100)


def vlad_by_loops(desc: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD written out: nearest centre by a loop, residuals summed, rows normalised, then the
    signed square root and the L2 norm."""
    out = np.zeros(centres.shape, np.float64)
    for x in desc.astype(np.float64):
        k = int(np.argmin([np.sum((x - c) ** 2) for c in centres.astype(np.float64)]))
        out[k] += x - centres[k]
    for k in range(len(out)):
        n = np.linalg.norm(out[k])
        if n > 0:
            out[k] /= n
    v = out.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    return v / np.linalg.norm(v)


def test_vlad_matches_a_loop_over_the_descriptors():
    rng = np.random.default_rng(0)
    desc = rng.random((300, 16), dtype=np.float32) * 100
    centres = rng.random((7, 16), dtype=np.float32) * 100
    np.testing.assert_allclose(vlad(desc, centres), vlad_by_loops(desc, centres), atol=1e-5)


def test_a_block_that_does_not_vary_adds_nothing_to_the_fused_score():
    cos = np.array([[0.1, 0.5, 0.9], [0.3, 0.3, 0.3]])
    z = fused(cos)
    np.testing.assert_allclose(z, (cos[0] - cos[0].mean()) / cos[0].std())
    assert fused(np.zeros((2, 0))).shape == (0,)


def test_the_block_whose_best_image_stands_out_weighs_more():
    rng = np.random.default_rng(3)
    flat, peaked = rng.normal(0, 1, 50), rng.normal(0, 1, 50)
    peaked[7] = 9.0
    z = fused(np.stack([flat, peaked]))
    zs = [(b - b.mean()) / b.std() for b in (flat, peaked)]
    w = np.array([zs[0].max(), zs[1].max()]) ** 2
    np.testing.assert_allclose(z, (w[0] * zs[0] + w[1] * zs[1]) / w.sum())
    assert int(np.argmax(z)) == 7


def test_the_feature_cache_returns_the_dense_grid_exactly(tmp_path, monkeypatch):
    from vocabtree import runtime
    from vocabtree.features import cache

    gray = cv2.cvtColor(textured(5, (200, 300)), cv2.COLOR_BGR2GRAY)
    monkeypatch.setattr(cache, "_directory", None)  # restored after the test: the session's cache
    fresh = dense_sift(gray)
    runtime.configure(feature_cache=tmp_path / "c")
    first, second = dense_sift(gray), dense_sift(gray)
    assert len(list((tmp_path / "c").rglob("*.npz"))) == 1
    for d in (first, second):
        assert d.dtype == np.float32
        np.testing.assert_array_equal(d, fresh)
    assert len(fresh) > 1000


def test_an_image_too_narrow_for_the_dense_grid_keeps_a_zero_vlad_block(whole_voc):
    gray = np.random.default_rng(4).integers(0, 255, (32, 64), dtype=np.uint8)
    v = whole_voc.whole.describe(gray)
    assert not v[hog_length():].any() and v[:hog_length()].any()


def test_a_quantised_block_keeps_its_cosines():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 500)).astype(np.float32)
    qa, qb = quantised(a).astype(np.float64), quantised(b).astype(np.float64)
    exact = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    assert abs(qa @ qb / np.linalg.norm(qa) / np.linalg.norm(qb) - exact) < 0.01
    assert quantised(np.zeros(4)).tolist() == [0, 0, 0, 0]


def test_a_binary_vocabulary_describes_images_by_hog_alone():
    gray = np.random.default_rng(2).integers(0, 255, (120, 160), dtype=np.uint8)
    v = WholeImage().describe(gray)
    assert v.dtype == np.int8 and v.shape == (hog_length(),)


@pytest.fixture(scope="module")
def whole_voc(vocab) -> Vocabulary:
    return Vocabulary.load(vocab)


def test_the_whole_image_of_a_tree_aggregates_on_its_second_level(whole_voc):
    w = whole_voc.whole
    assert w.centres is not None and len(w.centres) == int((whole_voc.level == 2).sum())
    assert w.blocks == (hog_length(), w.centres.size)


def test_each_image_finds_itself_first_by_its_whole_image_descriptor(whole_voc, image_dir, tmp_path):
    images = sorted(image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", whole_voc, whole=True) as db:
        report = db.add(images)
        for i, img in zip(report.ids, images, strict=True):
            hits = db.query(img, ONLY)
            assert hits[0].id == i and hits[0].path == str(img)
            assert len(hits) == len(images)


def test_sharded_and_plain_databases_rank_by_the_whole_image_alike(whole_voc, image_dir, tmp_path):
    images = sorted(image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "plain", whole_voc, whole=True) as plain, \
            ShardedDatabase.create(tmp_path / "sharded", whole_voc, 3, whole=True) as sharded:
        plain.add(images)
        sharded.add(images)
        for mode in ("only", "fuse"):
            cfg = QueryConfig(whole=mode, verify=False, top=8)
            for img in images[:4]:
                a, b = plain.query(img, cfg), sharded.query(img, cfg)
                assert [h.path for h in a] == [h.path for h in b]
                # the same sums, in another order: equal to float32's precision
                np.testing.assert_allclose([h.score for h in a], [h.score for h in b], atol=1e-5)


def test_a_removed_image_leaves_the_whole_image_ranking(whole_voc, image_dir, tmp_path):
    images = sorted(image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", whole_voc, whole=True) as db:
        ids = db.add(images).ids
        db.remove([ids[0]])
        assert ids[0] not in [h.id for h in db.query(images[0], ONLY)]
        assert len(db.query(images[0], ONLY)) == len(images) - 1


def test_a_database_without_whole_descriptors_answers_as_before_and_refuses_whole_queries(
        whole_voc, image_dir, tmp_path):
    images = sorted(image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", whole_voc) as db:
        db.add(images)
        before = [(h.id, h.score) for h in db.query(images[0], QueryConfig(verify=False))]
        with pytest.raises(ParameterError, match="without whole-image descriptors"):
            db.query(images[0], ONLY)
        assert [(h.id, h.score) for h in db.query(images[0], QueryConfig(verify=False))] == before
        assert "whole_ids" not in db.keypoints(0)


def test_fuse_keeps_the_bag_of_words_shortlist_and_adds_the_whole_image_best(whole_voc, image_dir, tmp_path):
    images = sorted(image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", whole_voc, whole=True) as db:
        db.add(images)
        fused_hits = db.query(images[1], QueryConfig(whole="fuse", verify=False, top=8))
        assert fused_hits[0].path == str(images[1])
        assert len({h.id for h in fused_hits}) == len(images)


def test_the_cli_adds_with_whole_descriptors_and_queries_by_them(vocab, image_dir, tmp_path):
    db = tmp_path / "db"
    run("add", db, image_dir, "--vocab", vocab, "--whole")
    out = run("query", db, image_dir / "scene2_a.jpg", "--whole", "only", "--no-verify", "--json").stdout
    assert json.loads(out.splitlines()[0])["results"][0]["path"].endswith("scene2_a.jpg")
    bad = run("query", db, image_dir / "scene2_a.jpg", "--whole", "sometimes", ok=False)
    assert bad.returncode == 2 and "--whole" in bad.stderr
    plain = tmp_path / "plain"
    run("add", plain, image_dir, "--vocab", vocab)
    refused = run("query", plain, image_dir / "scene2_a.jpg", "--whole", "only", ok=False)
    assert refused.returncode != 0 and "without whole-image descriptors" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


def test_the_service_queries_by_whole_image_descriptors(vocab, image_dir, tmp_path):
    from fastapi.testclient import TestClient

    from vocabtree.serve import Service, create_app

    db = tmp_path / "db"
    run("add", db, image_dir, "--vocab", vocab, "--whole")
    service = Service(db)
    with TestClient(create_app(service)) as client:
        body = (image_dir / "scene3_b.jpg").read_bytes()
        r = client.post("/api/query?whole=only&verify=false", content=body)
        assert r.status_code == 200 and r.json()["results"][0]["path"].endswith("scene3_b.jpg")
        r = client.post("/api/query?whole=never", content=body)
        assert r.status_code == 400 and "whole" in r.json()["error"]
    service.close()


@pytest.mark.slow  # a real sequence: every frame extracted and described
def test_a_whole_image_sequence_follows_the_route(route, whole_voc):
    frames = 20  # of the route's 50: enough for the sequence to settle and follow
    db = Database.memory(whole_voc, whole=True)
    db.add([route / f"a_{k:02d}.jpg" for k in range(frames)])
    matcher = SequenceMatcher(db, SEQUENCE_WHOLE, QueryConfig(whole="only", verify=False))
    answers = [matcher.process(route / f"b_{k:02d}.jpg") for k in range(frames)]
    assert np.mean([a.match == k for k, a in enumerate(answers)]) >= 0.9


@pytest.mark.slow  # a real sequence: every frame extracted and described
def test_hold_crosses_a_stop_at_the_speed_the_route_was_followed(route, whole_voc):
    """Both traversals stand still for fifteen frames (the same picture each time), longer than the
    sequence: without hold the standing frames are told apart by chance, with hold the answer
    moves on frame by frame."""
    frames = [cv2.imread(str(route / f"a_{k:02d}.jpg"), cv2.IMREAD_GRAYSCALE) for k in range(30)]
    stop = frames[:10] + [frames[10]] * 15 + frames[11:20]
    db = Database.memory(whole_voc, whole=True)
    db.add([cv2.imencode(".png", f)[1].tobytes() for f in stop[:10]])
    # the standing frames differ by a pixel: content the database has not seen yet
    for k, f in enumerate(stop[10:]):
        g = f.copy()
        g[0, k] = 255 - g[0, k]
        db.add([cv2.imencode(".png", g)[1].tobytes()])
    grays = [cv2.imread(str(route / f"b_{k:02d}.jpg"), cv2.IMREAD_GRAYSCALE) for k in range(20)]
    described_once = [described(extract_gray(g, whole_voc.feature), g, db.whole) for g in grays]
    query = described_once[:10] + [described_once[10]] * 15 + described_once[11:20]  # extracted once

    def matches(hold: float) -> list[int | None]:
        cfg = SequenceConfig(**{**SEQUENCE_WHOLE.__dict__, "hold": hold, "length": 5})
        m = SequenceMatcher(db, cfg, QueryConfig(whole="only", verify=False))
        return [m.process(q).match for q in query]

    held = matches(SEQUENCE_WHOLE.hold)
    assert held[10:25] == list(range(10, 25))
    assert held[25:] == list(range(25, 34))
    assert matches(0.0)[10:25] != list(range(10, 25))


@pytest.mark.parametrize("shards", [None, 2])
def test_add_whole_gives_an_old_database_the_descriptors_and_the_same_ranking(vocab, image_dir, tmp_path,
                                                                              shards):
    old, new = tmp_path / "old", tmp_path / "new"
    extra = [] if shards is None else ["--shards", str(shards)]
    run("add", old, image_dir, "--vocab", vocab, *extra)
    run("add", new, image_dir, "--vocab", vocab, "--whole", *extra)
    query = ["query", image_dir / "scene1_b.jpg", "--whole", "only", "--no-verify", "--json", "--top", "8"]
    assert run("query", old, *query[1:], ok=False).returncode != 0
    assert "described 8 images" in run("add-whole", old).stdout
    assert "already" in run("add-whole", old).stdout
    ranked = [[(r["path"], round(r["score"], 3)) for r in json.loads(run(*query[:1], db, *query[1:]).stdout
                                                                     .splitlines()[0])["results"]]
              for db in (old, new)]
    assert ranked[0] == ranked[1]
    # the bag of words answers as it did
    bow = ["query", image_dir / "scene1_b.jpg", "--json"]
    assert json.loads(run(bow[0], old, *bow[1:]).stdout)["results"] == \
        json.loads(run(bow[0], new, *bow[1:]).stdout)["results"]


def test_add_whole_refuses_an_image_that_changed_since_it_was_added(vocab, image_dir, tmp_path):
    images = tmp_path / "imgs"
    images.mkdir()
    for p in sorted(image_dir.glob("scene0*.jpg")):
        (images / p.name).write_bytes(p.read_bytes())
    db = tmp_path / "db"
    run("add", db, images, "--vocab", vocab)
    cv2.imwrite(str(images / "scene0_a.jpg"), np.zeros((480, 640, 3), np.uint8))
    r = run("add-whole", db, ok=False)
    assert r.returncode != 0 and "changed since it was added" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert run("query", db, images / "scene0_b.jpg", "--whole", "only", ok=False).returncode != 0


def test_a_query_too_small_for_local_features_is_ranked_by_its_whole_image_unverified(whole_voc):
    from conftest import textured

    frames = [cv2.cvtColor(textured(20 + k, (32, 64)), cv2.COLOR_BGR2GRAY) for k in range(4)]
    db = Database.memory(whole_voc, whole=True)
    db.add([cv2.imencode(".png", f)[1].tobytes() for f in frames])
    query = cv2.imencode(".png", frames[2])[1].tobytes()
    hits = db.query(query, QueryConfig(whole="only"))
    assert hits[0].id == 2 and all(h.verification is None for h in hits)
