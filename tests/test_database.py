"""Database: add / query / remove / reopen, duplicates, bad files, damaged files, crashes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import CLI, debris, images, one_line_error, run, textured

import vocabtree as vt
from vocabtree import Busy, Database, Error, FormatError, ParameterError, Vocabulary
from vocabtree.config import INT64_MAX, IndexConfig, QueryConfig
from vocabtree.eval import corner_error
from vocabtree.features import extract
from vocabtree.verify.rerank import spatial_score


def test_add_query_remove_reopen(vocab, image_dir, tmp_path):
    imgs = sorted(str(p) for p in image_dir.glob("*.jpg"))
    db = Database.create(tmp_path / "db", vocab)
    rep = db.add(imgs)
    assert rep.ids == list(range(8)) and not rep.skipped
    for i, p in enumerate(imgs):
        hits = db.query(p, top=2)
        assert hits[0].id == i and hits[0].path == p
        # the other view of the same scene comes second
        assert hits[1].path.split("_")[0] == p.split("_")[0]
    db.remove([0])
    assert len(db) == 7 and all(h.id != 0 for h in db.query(imgs[0], top=8))
    db.close()
    with Database.open(tmp_path / "db") as again:
        assert len(again) == 7
        assert again.query(imgs[1], top=1)[0].id == 1
        info = again.info()
        assert info["images"] == 7 and info["postings"] > 0 and info["bytes_on_disk"] > 0
        kp = again.keypoints(1)
        assert len(kp["xy"]) == len(kp["words"]) == again.rows()[0]["n_features"]


def test_duplicates_and_bad_files_are_skipped(vocab, image_dir, tmp_path):
    imgs = sorted(str(p) for p in image_dir.glob("*.jpg"))
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "text.png").write_text("not a png")
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(imgs[:2])
        rep = db.add([imgs[0], str(tmp_path / "empty.jpg"), imgs[2], str(tmp_path / "text.png"),
                      str(tmp_path / "gone.jpg"), imgs[2]])
        assert rep.ids == [2]
        assert [d[0] for d in rep.duplicates] == [imgs[0], imgs[2]]
        reasons = [r for _, r in rep.skipped]
        assert any("empty.jpg: empty file" in r for r in reasons)
        assert any("text.png: not an image" in r for r in reasons)
        assert any("gone.jpg: file not found" in r for r in reasons)
        assert len(db) == 3


def _idf_by_definition(db):
    """ln(N / N_t) over the images in ``db``, from their stored words (floor 1e-3, unseen: ln N)."""
    df = np.zeros(db.vocabulary.n_nodes)
    rows = db.rows()
    for r in rows:
        df[np.unique(db.vocabulary.terms(db.keypoints(r["id"])["words"], db.config.score_levels))] += 1
    return np.maximum(np.log(len(rows) / np.maximum(df, 1)), 1e-3)


def test_idf_follows_adds_and_removes(vocab, image_dir, tmp_path):
    imgs = sorted(str(p) for p in image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(imgs[:1])
        assert db.query(imgs[0], top=1)[0].score == pytest.approx(1.0, abs=1e-4)  # N = 1 works
        np.testing.assert_allclose(db.idf(), 1e-3)  # every term is in the one image, or unseen
        db.add(imgs[1:])
        np.testing.assert_allclose(db.idf(), _idf_by_definition(db), rtol=1e-6)
        db.remove([3, 4])
        assert len(db) == 6
        np.testing.assert_allclose(db.idf(), _idf_by_definition(db), rtol=1e-6)


def test_open_errors(vocab, tmp_path):
    with pytest.raises(FormatError, match="no such database"):
        Database.open(tmp_path / "nothing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(FormatError, match="not a vocabtree database"):
        Database.open(tmp_path / "plain")
    Database.create(tmp_path / "db", vocab).close()
    header = tmp_path / "db" / "vocabtree.json"
    h = json.loads(header.read_text())
    header.write_text(json.dumps({**h, "format_version": 99}))
    with pytest.raises(FormatError, match="format 99 is newer"):
        Database.open(tmp_path / "db")
    header.write_text(json.dumps(h))
    (tmp_path / "db" / "catalog.sqlite").write_bytes(b"garbage" * 100)
    with pytest.raises(FormatError, match="catalog.sqlite: damaged catalogue"):
        Database.open(tmp_path / "db")


def test_truncated_array_file_is_reported(vocab, image_dir, tmp_path):
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(sorted(str(p) for p in image_dir.glob("*.jpg"))[:3])
    seg = next((tmp_path / "db" / "data").glob("seg-*.vta"))
    seg.write_bytes(seg.read_bytes()[:200])
    with pytest.raises(FormatError, match=f"{seg.name}: file is truncated"):
        Database.open(tmp_path / "db")


def test_second_writer_is_refused(vocab, tmp_path):
    with Database.create(tmp_path / "db", vocab), pytest.raises(Busy, match="another process"):
        Database.open(tmp_path / "db", writable=True)


@pytest.mark.slow  # kills a real add process
def test_sigkill_during_add_leaves_a_consistent_database(vocab, tmp_path):
    src = tmp_path / "imgs"
    src.mkdir()
    for i in range(24):
        cv2.imwrite(str(src / f"{i:02d}.png"), textured(100 + i))
    db = tmp_path / "db"
    cmd = [sys.executable, "-m", "vocabtree.cli", "add", str(db), str(src), "--vocab", str(vocab),
           "--batch-size", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    committed = 0
    while time.time() < deadline and committed < 2:
        time.sleep(0.05)
        try:
            con = sqlite3.connect(f"file:{db / 'catalog.sqlite'}?mode=ro", uri=True)
            committed = con.execute("SELECT count(*) FROM images").fetchone()[0]
            con.close()
        except sqlite3.Error:
            pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert committed >= 2
    with Database.open(db) as d:
        n = len(d)
        assert 2 <= n <= 24 and n == len(d.rows())  # the commits made before the kill, whole
        assert d.query(str(src / "00.png"), top=1)[0].path == str(src / "00.png")
    # re-running the same add finishes the job
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    with Database.open(db) as d:
        assert len(d) == 24
        assert sorted(r["path"] for r in d.rows()) == sorted(str(p) for p in src.glob("*.png"))
        for name in ("05.png", "23.png"):
            assert d.query(str(src / name), top=1)[0].path == str(src / name)
    leftovers = [p.name for p in (db / "data").iterdir() if p.suffix == ".part"]
    assert leftovers == []


def test_add_features_api(vocab, tmp_path):
    feats = [extract(cv2.imencode(".png", textured(50 + i))[1].tobytes()) for i in range(3)]
    with Database.create(tmp_path / "db", vocab) as db:
        assert db.add_features(feats, ["x", "y", "z"]) == [0, 1, 2]
        assert db.query(feats[1], top=1)[0].path == "y"


@pytest.mark.slow  # a second writer process
def test_refresh_picks_up_another_writers_commits(vocab, image_dir, tmp_path):
    imgs = sorted(str(p) for p in image_dir.glob("*.jpg"))
    db = Database.create(tmp_path / "db", vocab)
    db.add(imgs[:1])
    reader = Database.open(tmp_path / "db")  # maps generation N ...
    for p in imgs[1:]:
        db.add([p])  # ... while the writer commits and merges segments away
    db.add_features([extract(cv2.imencode(".png", textured(70 + i))[1].tobytes()) for i in range(3)],
                    ["a", "b", "c"])
    assert len(reader) == 1 and reader.query(imgs[0], top=1)[0].path == imgs[0]  # its snapshot
    assert reader.refresh() is True and reader.refresh() is False
    assert len(reader) == 11 and reader.query(imgs[5], top=1)[0].path == imgs[5]
    assert [r["path"] for r in reader.rows(offset=8, limit=2)] == ["a", "b"]
    reader.close()
    db.close()
    with pytest.raises(Error, match="closed"):
        reader.query(imgs[0])
    assert repr(reader) == "Database(closed)"


@pytest.mark.parametrize("kind", ["sift", "orb"])
def test_verify_finds_the_rotated_view_and_its_similarity(kind, image_dir, tmp_path):
    """Each scene's view b is scene a rotated by 12 degrees and scaled by 0.9: a homography."""
    imgs = sorted(str(p) for p in image_dir.glob("*.jpg"))
    voc = Vocabulary.train(imgs, feature=kind, seed=0)
    a_views = [p for p in imgs if p.endswith("_a.jpg")]
    with Database.create(tmp_path / "db", voc) as db:
        db.add(a_views)
        m = np.vstack([cv2.getRotationMatrix2D((320, 240), 12, 0.9), [0, 0, 1]])
        for s in range(4):
            hits = db.query(str(image_dir / f"scene{s}_b.jpg"), top=4, verify=True, verify_top=4)
            best = hits[0]
            assert best.path.endswith(f"scene{s}_a.jpg")
            v = best.verification
            assert v.verified and v.model == "homography" and v.inliers >= 20
            # the matrix maps query (b) pixels to the result (a): the inverse of the warp
            assert corner_error(v.matrix, np.linalg.inv(m), 640, 480) < 1.5
            assert not any(h.verification.verified for h in hits[1:])
        with pytest.raises(ParameterError):
            db.query(a_views[0], verify=True, verify_top=0)


def test_verify_refuses_a_database_without_descriptors(vocab, image_dir, tmp_path):
    with Database.create(tmp_path / "db", vocab, IndexConfig(keypoints="full")) as db:
        img = str(next(image_dir.glob("*.jpg")))
        db.add([img])
        stored = db.keypoints(db.rows()[0]["id"])
        assert stored["desc"].dtype == np.uint8 and len(stored["desc"]) == len(stored["xy"])
        read = db.stored.keypoints_of  # as a database of format 1 stores them
        db.stored.keypoints_of = lambda row, keys=None: {k: v for k, v in read(row, keys).items()
                                                         if k != "desc"}
        with pytest.raises(Error, match="without stored descriptors; rebuild it to verify"):
            db.query(img, verify=True)


def test_query_expansion_keeps_the_verified_first(ukb56d):
    """Average query expansion re-scores with the verified results' words: the verified prefix
    is the one verification gives, the other tried candidates follow by their expanded scores
    weighted by their consensus, then the untried ones by expanded score, and a query without a
    verified result is the unexpanded one."""
    with Database.open(ukb56d["db"]) as db:
        for img in ukb56d["images"][:8:3]:
            plain = db.query(str(img), top=12, expand=0, patience=0)
            expanded = db.query(str(img), top=12, expand=5, patience=0)
            n = sum(h.verification is not None and h.verification.verified for h in plain)
            assert n >= 2
            assert [h.id for h in expanded[:n]] == [h.id for h in plain[:n]]
            tried = [h for h in expanded[n:] if h.verification is not None]
            keys = [spatial_score(h.score, h.verification.consensus) for h in tried]
            assert keys == sorted(keys, reverse=True)
            rest = [h.score for h in expanded[n + len(tried):]]
            assert all(h.verification is None for h in expanded[n + len(tried):])
            assert rest == sorted(rest, reverse=True) and len(expanded) == 12
        dis = sorted(ukb56d["distractors"].rglob("*.jpg"))[0]
        assert [h.id for h in db.query(str(dis), expand=5)] == [h.id for h in db.query(str(dis), expand=0)]


class _Lifting:
    """A database whose expanded query (its second ``query_words``) scores ``lift`` above all."""

    def __init__(self, db: Database, lift: int) -> None:
        self.db, self.lift, self.calls = db, lift, 0
        self.vocabulary, self.config = db.vocabulary, db.config

    def __getattr__(self, name: str):
        return getattr(self.db, name)

    def query_words(self, words, config=None, **changes):
        hits = self.db.query_words(words, config, **changes)
        self.calls += 1
        if self.calls == 2:
            lifted = next(h for h in hits if h.id == self.lift)
            hits = [replace(lifted, score=2 * hits[0].score)] + [h for h in hits if h.id != self.lift]
        return hits


class _Counting:
    """A database that counts the candidates it verifies and the bag-of-words queries it answers,
    and turns the verification of ``ambiguous`` into one with evidence but no model."""

    def __init__(self, db: Database, ambiguous: int | None = None) -> None:
        self.db, self.ambiguous, self.verified, self.queries = db, ambiguous, [], 0
        self.vocabulary, self.config = db.vocabulary, db.config

    def __getattr__(self, name: str):
        return getattr(self.db, name)

    def verify(self, features, words, ids, config=None):
        self.verified.append(list(ids))
        out = self.db.verify(features, words, ids, config)
        if self.ambiguous in out:
            out[self.ambiguous] = replace(out[self.ambiguous], verified=False, inliers=40, support=None)
        return out

    def query_words(self, words, config=None, **changes):
        self.queries += 1
        return self.db.query_words(words, config, **changes)


def test_verification_stops_once_candidates_in_a_row_show_no_evidence(ukb56d):
    """A photo's mates lead its shortlist: verification tries twice ``patience`` candidates, and
    the last ``patience`` of them show no evidence, so it stops there, with the answer that
    verifying all ``verify_top`` gives (the verified first, in the same order), and skips
    query expansion, which could only re-rank what is settled; ``patience=0`` verifies all and
    expands."""
    from vocabtree.search import search

    with Database.open(ukb56d["db"]) as db:
        for img in ukb56d["images"][:8:4]:
            quick, full = _Counting(db), _Counting(db)
            settled = search(quick, str(img), QueryConfig(top=4))
            every = search(full, str(img), QueryConfig(top=4, patience=0))
            assert sum(map(len, quick.verified)) == 8 and quick.queries == 1
            assert len(full.verified[0]) == 20 and full.queries == 2  # then what expansion lifts
            assert [h.id for h in settled] == [h.id for h in every]
            assert all(h.verification is not None and h.verification.verified for h in settled)
            assert {Path(h.path).name[:-5] for h in settled} == {Path(img).name[:-5]}  # its group of 4


def test_a_candidate_with_evidence_but_no_model_keeps_query_expansion(ukb56d):
    """A tried candidate with the evidence of a true mate that failed its model leaves the answer
    open: verification still stops when candidates in a row show nothing, but the query is
    expanded (what brings landmarks+d's Sacre-Coeur photos in)."""
    from vocabtree.search import search

    with Database.open(ukb56d["db"]) as db:
        img = str(ukb56d["images"][0])
        tried = [h.id for h in search(db, img, QueryConfig(top=8))]
        proxy = _Counting(db, ambiguous=tried[5])
        search(proxy, img, QueryConfig(top=8))
        assert proxy.queries == 2 and len(proxy.verified[0]) == 8


def test_a_candidate_expansion_lifts_into_the_shortlist_is_verified(ukb56d):
    """A group mate the query's own shortlist missed, lifted by the expanded query into the best
    ``verify_top``, is verified then and ranks among the verified (it ranked below every tried
    candidate, however little they matched: landmarks+d's Sacre-Coeur photos), also when the
    query itself had not returned it."""
    from vocabtree.search import search

    with Database.open(ukb56d["db"]) as db:
        img = ukb56d["images"][0]
        q = QueryConfig(verify_top=2, embed_top=0, top=len(db))
        first = search(db, str(img), q)
        ids = [h.id for h in first]
        group = {h.id for h in first if Path(h.path).name in {f"ukbench0000{i}.jpg" for i in range(4)}}
        untried = sorted((i for i in group if first[ids.index(i)].verification is None), key=ids.index)
        assert len(untried) == 2 and ids.index(untried[1]) >= 3  # beyond the shortlist of 2, and the top 3
        lifted = untried[1]
        hits = search(_Lifting(db, lifted), str(img), q)
        verified = [h for h in hits if h.verification is not None and h.verification.verified]
        assert lifted in {h.id for h in verified} and {h.id for h in verified} <= group
        assert hits[: len(verified)] == verified
        # the query itself returns its best 3 only, the lifted one not among them: verified all the same
        few = search(_Lifting(db, lifted), str(img), replace(q, top=3))
        assert [h.id for h in few] == [h.id for h in hits[:3]] and lifted in {h.id for h in few}


def test_compaction_streams_through_scratch_files_and_leaves_none(vocab, image_dir, tmp_path):
    """One image a commit: past MAX_SEGMENTS segments the index is merged (streamed into files
    mapped in the data folder); the answers stay, and no scratch file is left."""
    from vocabtree.index import MAX_SEGMENTS

    paths = sorted(image_dir.glob("*.jpg"))
    for k in range(3):  # more images than segments kept unmerged
        paths.append(tmp_path / f"extra{k}.jpg")
        cv2.imwrite(str(paths[-1]), textured(30 + k))
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(paths, batch_size=1)
        assert len(db.inverted.segments) < MAX_SEGMENTS < len(paths)
        before = [(h.id, round(h.score, 5)) for h in db.query(paths[2], top=4, verify=False)]
        db.remove([5])
        assert 5 not in db.paths([5])
    assert not [p for p in (tmp_path / "db" / "data").iterdir() if p.name.startswith(".merge-")]
    with Database.open(tmp_path / "db") as db:
        again = [(h.id, round(h.score, 5)) for h in db.query(paths[2], top=4, verify=False)]
        assert [i for i, _ in again] == [i for i, _ in before if i != 5][: len(again)]


def test_rows_read_by_id_follow_every_commit_even_another_connections(tmp_path):
    """The catalogue keeps the rows it read by id for its current generation: a row another
    connection deletes, moves or adds in a commit is read anew, never answered from before."""
    from vocabtree.storage import ImageRow
    from vocabtree.storage.catalog import Catalog

    path = tmp_path / "catalog.sqlite"
    writer = Catalog.create(path)
    reader = Catalog.open(path, writable=False)

    def row(i, keypoints="kp-0.npz"):
        return ImageRow(i, f"img{i}.jpg", 640, 480, 10, f"{i:064x}", "now", keypoints, 10 * i)

    gen = {"number": 1, "segments": [], "state": None}
    writer.commit(gen, insert=[row(0), row(1), row(2)])
    assert [r.id for r in reader.rows([2, 0, 0, 7])] == [0, 2]  # sorted, once each, unknown left out
    assert reader.rows([1])[0].keypoints == "kp-0.npz"
    writer.commit({**gen, "number": 2}, delete=[0], moved=[(1, "kp-1.npz", 0)], insert=[row(7)])
    assert [(r.id, r.keypoints) for r in reader.rows([0, 1, 2, 7])] == [
        (1, "kp-1.npz"), (2, "kp-0.npz"), (7, "kp-0.npz")]
    writer.close()
    reader.close()


def test_a_read_of_more_rows_than_the_catalogue_keeps_is_answered_and_not_kept(tmp_path, monkeypatch):
    from vocabtree.storage import ImageRow, catalog

    monkeypatch.setattr(catalog, "ROW_CACHE", 10)
    cat = catalog.Catalog.create(tmp_path / "catalog.sqlite")
    cat.commit({"number": 1, "segments": [], "state": None},
               insert=[ImageRow(i, f"{i}.jpg", 8, 8, 1, f"{i:064x}", "now", "kp", i) for i in range(40)])
    assert [r.id for r in cat.rows([3, 1])] == [1, 3]
    assert [r.id for r in cat.rows(range(40))] == list(range(40))  # answered whole
    assert len(cat._known_rows()) == 2  # and not kept
    assert [r.id for r in cat.rows([39, 3, 100])] == [3, 39]
    cat.close()


def test_a_catalogue_only_lacks_what_an_older_version_never_wrote():
    """An older catalogue opened read-only has no metadata or origins table: empty answers; any
    other SQLite failure (a locked or damaged database) is raised, never an empty answer."""
    import sqlite3

    from vocabtree.storage.catalog import _older

    assert _older({}, sqlite3.OperationalError("no such table: metadata")) == {}
    with pytest.raises(sqlite3.OperationalError, match="locked"):
        _older({}, sqlite3.OperationalError("database is locked"))


@pytest.mark.slow  # two add processes
def test_concurrent_creation_one_creates_the_other_waits(vocab, image_dir, tmp_path):
    db = tmp_path / "new.vtdb"
    cmd = [*CLI, "add", str(db), *images(image_dir), "--vocab", str(vocab), "--wait", "120"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    added = sorted(int(o.split("added ")[1].split()[0]) for o, _ in outs)
    assert added == [0, 8]  # one indexed them, the other found them indexed
    assert debris(tmp_path) == [] and len(vt.Database.open(db)) == 8


def test_concurrent_creation_without_wait_is_a_second_writer(vocab, image_dir, tmp_path):
    """Threads racing to create: one creates, the other is refused as a second writer (or, if it
    came second, opens the finished database); no debris in any outcome."""
    db = tmp_path / "race.vtdb"
    barrier = threading.Barrier(2)
    outcomes = []

    def create():
        barrier.wait()
        try:
            outcomes.append(vt.Database.open_or_create(db, vocab, wait=0))
        except vt.Busy as e:
            outcomes.append(e)

    threads = [threading.Thread(target=create) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    opened = [o for o in outcomes if isinstance(o, vt.Database)]
    assert len(opened) >= 1 and all(isinstance(o, vt.Database | vt.Busy) for o in outcomes)
    assert all("another process is writing" in str(o) for o in outcomes if isinstance(o, vt.Busy))
    for o in opened:
        o.close()
    assert debris(tmp_path) == []
    with vt.Database.open(db, writable=True), pytest.raises(vt.Busy, match=r"waited 0.2 s"):
        vt.Database.open(db, writable=True, wait=0.2)


def test_settings_fixed_at_creation_are_refused(vocab, image_dir, tmp_path):
    imgs = images(image_dir)
    run("add", tmp_path / "db", imgs[0], "--vocab", vocab)
    other = tmp_path / "other.vtv"
    vt.Vocabulary.train(imgs, vt.TreeConfig(branching=4, depth=2)).save(other)
    for option, value, have in (("--score", "l2", "l1"), ("--weighting", "tf", "tf-idf"),
                                ("--score-levels", "2", "4"), ("--beam", "1", "3")):
        out = run("add", tmp_path / "db", imgs[1], option, value, ok=False)
        assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
        expected = f"{option} {value} differs from the database's {have}, which is fixed at creation"
        assert expected in out.stderr
    out = run("add", tmp_path / "db", imgs[1], "--vocab", other, ok=False)
    assert out.returncode == 2 and "is not this database's vocabulary" in out.stderr
    same = run("add", tmp_path / "db", imgs[1], "--vocab", vocab, "--score", "l1", "--beam", "3")
    assert same.stderr == "" and "added 1 image " in same.stdout
    assert len(vt.Database.open(tmp_path / "db")) == 2  # the refused adds added nothing


def test_a_changed_file_replaces_its_entry(vocab, image_dir, tmp_path):
    photo = tmp_path / "photo.jpg"
    shutil.copy(images(image_dir)[0], photo)
    run("add", tmp_path / "db", photo, images(image_dir)[2], "--vocab", vocab)
    shutil.copy(images(image_dir)[4], photo)  # same path, new content
    out = run("add", tmp_path / "db", photo)
    assert "1 updated" in out.stdout and "id 0 replaced by 2" in out.stdout
    rows = [json.loads(line) for line in run("list", tmp_path / "db", "--json").stdout.splitlines()]
    assert [(r["id"], r["path"]) for r in rows] == [(1, images(image_dir)[2]), (2, str(photo))]
    hits = json.loads(run("query", tmp_path / "db", photo, "--json").stdout)["results"]
    assert [h["path"] for h in hits].count(str(photo)) == 1 and hits[0]["id"] == 2


def test_short_reprs_closed_database_and_rounded_scores(vocab, image_dir, tmp_path):
    imgs = images(image_dir)
    db = vt.Database.create(tmp_path / "db", vocab)
    db.add(imgs)
    words = db.vocabulary.n_words
    assert repr(db) == f"Database({str(tmp_path / 'db')!r}, images=8, words={words}, feature='sift')"
    hits = db.query(imgs[1], top=2, verify=True, verify_top=2)
    assert all(len(repr(h)) < 200 for h in hits) and "Verification(verified" in repr(hits[0])
    assert repr(vt.extract(imgs[0])).startswith("Features(")
    db.close()
    with pytest.raises(vt.Error, match="closed"):
        db.query(imgs[0])
    with pytest.raises(vt.Error, match="closed"):
        len(db)
    for h in json.loads(run("query", tmp_path / "db", imgs[1], "--json").stdout)["results"]:
        assert len(repr(abs(h["score"])).replace("0.", "").replace(".", "").lstrip("0")) <= 6


def test_list_and_remove_by_path(vocab, image_dir, tmp_path):
    imgs = images(image_dir)
    run("add", tmp_path / "db", *imgs[:3], "--vocab", vocab)
    text = run("list", tmp_path / "db").stdout.splitlines()
    assert text[0].split() == ["id", "features", "added", "path"]  # a header row, then the images
    assert len(text) == 4 and text[2].split()[0] == "1" and text[2].endswith(imgs[1])
    rows = [json.loads(line) for line in run("list", tmp_path / "db", "--json").stdout.splitlines()]
    assert [r["path"] for r in rows] == imgs[:3] and {"id", "n_features", "added_at"} <= set(rows[0])
    out = run("remove", tmp_path / "db", "--path", imgs[1])
    assert "removed 1 image; 2 left" in out.stdout
    out = run("remove", tmp_path / "db", "photo.jpg", ok=False)
    assert out.returncode == 2
    assert "photo.jpg: not an image id; to remove by path: --path photo.jpg" in out.stderr
    out = run("remove", tmp_path / "db", "--path", imgs[1], ok=False)
    assert out.returncode == 1 and "no image with path" in out.stderr


def test_score_levels_beyond_the_tree_depth_are_refused(vocab, image_dir, tmp_path):
    out = run("add", tmp_path / "db", images(image_dir)[0], "--vocab", vocab, "--score-levels", "10",
              ok=False)
    assert "score_levels 10 is more than the vocabulary tree's depth 3" in one_line_error(out)
    assert not (tmp_path / "db").exists()


def test_python_api_takes_keywords_and_refuses_wrong_types(vocab, image_dir, tmp_path):
    path = images(image_dir)[0]
    orb = vt.extract(path, feature="orb", max_features=300)
    assert orb.descriptors.dtype == np.uint8 and orb.descriptors.shape[1] == 32 and len(orb) <= 300
    with vt.Database.create(tmp_path / "db", vocab) as db:
        assert len(db.add(path).ids) == 1  # one path, not its characters
        assert len(db) == 1
        with pytest.raises(vt.ParameterError, match=r"top must be an integer \(got '3'\)"):
            db.query(path, top="3")
        with pytest.raises(vt.ParameterError, match="images must be a path"):
            db.add(42)
        # hand-quantised words are the stored ones (the same beam)
        feats = vt.extract(path, db.vocabulary.feature)
        assert np.array_equal(db.vocabulary.quantize(feats.descriptors), db.keypoints(0)["words"])
    detector = vt.LoopDetector(vt.Vocabulary.load(vocab))
    assert repr(detector).startswith("LoopDetector(0 frames, sift, default, sequence 20")


def test_ids_beyond_int64_are_not_found_not_a_crash(vocab, image_dir, tmp_path):
    run("add", tmp_path / "db", *images(image_dir)[:2], "--vocab", vocab)
    out = run("remove", tmp_path / "db", "99999999999999999999999", ok=False)
    assert "no image with id 99999999999999999999999" in one_line_error(out, 1)
    out = run("remove", tmp_path / "db", "²", ok=False)  # a digit to str.isdigit, not to int()
    assert "not an image id" in one_line_error(out, 2)
    rows = run("list", tmp_path / "db", "--offset", str(INT64_MAX), "--json").stdout
    assert rows == ""
    with vt.Database.open(tmp_path / "db") as db:
        with pytest.raises(vt.NotFound):
            db.entry(2**64)
        assert db.paths([2**63, -(2**70)]) == {}


def test_an_add_that_indexes_nothing_leaves_no_new_database(vocab, image_dir, tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8 not really")
    for extra in ([], ["--shards", "2"]):
        db = tmp_path / f"db{len(extra)}"
        out = run("add", db, bad, "--vocab", vocab, *extra, ok=False)
        assert out.returncode == 1 and "not created, since nothing was indexed" in out.stdout
        assert not db.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    run("add", tmp_path / "kept", images(image_dir)[0], "--vocab", vocab)
    out = run("add", tmp_path / "kept", bad, ok=False)  # an existing database stays, even unchanged
    assert out.returncode == 1 and (tmp_path / "kept").is_dir()


def test_info_counts_the_shared_vocabulary_of_shards_once(vocab, image_dir, tmp_path):
    run("add", tmp_path / "db", *images(image_dir)[:4], "--vocab", vocab, "--shards", "3")
    info = json.loads(run("info", tmp_path / "db").stdout)
    files = [p for p in (tmp_path / "db").rglob("*") if p.is_file()]
    unique = {(p.stat().st_dev, p.stat().st_ino): p.stat().st_size for p in files}
    assert info["bytes_on_disk"] == sum(unique.values())
    assert info["bytes_on_disk"] < sum(p.stat().st_size for p in files)  # hard links counted once


def test_empty_databases_say_so(vocab, image_dir, tmp_path):
    with vt.Database.create(tmp_path / "db", vocab):
        pass
    out = run("list", tmp_path / "db", ok=False)
    assert out.returncode == 1 and "the database holds no images" in out.stderr
    out = run("export-vocab", vocab, "-o", tmp_path / "v.txt", "--database", tmp_path / "db", ok=False)
    assert "holds no images, so every word weight (idf) would be 0" in one_line_error(out, 1)
    assert not (tmp_path / "v.txt").exists()


def test_a_query_that_a_delete_overtook_is_answered_from_the_new_generation(vocab, image_dir, tmp_path):
    """Another process removes an image after a query has shortlisted it and before its stored
    features are read: the query is answered again after a refresh, without it."""
    paths = sorted(str(p) for p in image_dir.glob("*.jpg"))
    run("add", tmp_path / "db", *paths, "--vocab", vocab)
    with vt.open_database(tmp_path / "db") as reader:
        gone = reader.query(paths[0], verify=True)[0].id  # the image itself
        shortlisted = reader.catalogue.paths

        def then_removed(ids):
            found = shortlisted(ids)
            if gone in found:
                with vt.open_database(tmp_path / "db", writable=True) as writer:
                    writer.remove([gone])
            return found

        reader.catalogue.paths = then_removed  # the race, at its worst moment
        hits = reader.query(paths[0], verify=True)
        assert hits and gone not in [h.id for h in hits] and len(reader) == len(paths) - 1
