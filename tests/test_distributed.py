"""Sharded databases and Dask: a sharded query is the one-database query; a distributed
add is the local add; queries through actors; a real ``dask scheduler`` with two workers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import run

import vocabtree as vt


def results(db, images, *flags) -> list[list[dict]]:
    return [json.loads(line)["results"]
            for line in run("query", db, *images, "--json", *flags).stdout.splitlines()]


def same_rankings(a: list[list[dict]], b: list[list[dict]], verify: bool) -> None:
    """Identical rankings by path (ids differ between layouts), scores within 1e-5 relative."""
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert [r["path"] for r in ra] == [r["path"] for r in rb]
        np.testing.assert_allclose([r["score"] for r in ra], [r["score"] for r in rb], rtol=1e-5)
        if verify:
            assert [(r["inliers"], r["verified"]) for r in ra] == [(r["inliers"], r["verified"]) for r in rb]


@pytest.fixture(scope="module")
def sharded(ukb56d, tmp_path_factory):
    """ukb56+d in 3 shards, built through the CLI with the same vocabulary."""
    db = tmp_path_factory.mktemp("sharded") / "db3"
    run("add", db, ukb56d["ukb"], ukb56d["distractors"], "--vocab", ukb56d["vocab"], "--shards", "3")
    return db


def test_sharded_queries_are_the_one_database_queries(ukb56d, sharded):
    images = ukb56d["images"]
    flag = "--no-verify"
    same_rankings(results(sharded, images, flag), results(ukb56d["db"], images, flag), verify=False)
    few = images[::7]
    same_rankings(results(sharded, few, "--verify"), results(ukb56d["db"], few, "--verify"), verify=True)
    with vt.ShardedDatabase.open(sharded) as db, vt.Database.open(ukb56d["db"]) as one:
        assert len(db) == len(one) == 93 and [len(s) for s in db.shards] == [31, 31, 31]
        np.testing.assert_array_equal(db.idf(), one.idf())
        ids = sorted(r["id"] for r in db.rows())
        assert ids == list(range(93))  # i * 3 + shard over 31 images a shard
        assert {r["path"] for r in db.rows()} == {r["path"] for r in one.rows()}


def test_sharded_database_behaves_as_a_database(sharded, tmp_path, image_dir):
    db = tmp_path / "db3"
    shutil.copytree(sharded, db)
    info = json.loads(run("info", db).stdout)
    assert info["shards"] == 3 and info["images"] == 93 and len(info["per_shard"]) == 3
    listing = run("list", db, "--json").stdout.splitlines()
    assert len(listing) == 93
    out = run("add", db, image_dir / "scene0_a.jpg", "--shards", "2", ok=False)
    assert out.returncode == 2 and "--shards 2" in out.stderr and "3" in out.stderr
    added = run("add", db, image_dir / "scene0_a.jpg", image_dir / "scene0_b.jpg")
    assert "added 2 images" in added.stdout
    with vt.ShardedDatabase.open(db) as s:
        new = s.ids_of([str(image_dir / "scene0_a.jpg")])[str(image_dir / "scene0_a.jpg")]
        assert [len(x) for x in s.shards] == [32, 32, 31] and len(new) == 1
    hits = results(db, [image_dir / "scene0_a.jpg"])[0]
    assert hits[0]["id"] == new[0] and hits[0]["score"] == pytest.approx(1.0, abs=1e-5)
    run("remove", db, str(new[0]))
    assert json.loads(run("info", db).stdout)["images"] == 94
    out = run("show", db, image_dir / "scene0_b.jpg", "-o", tmp_path / "s.png", "--top", "2")
    assert (tmp_path / "s.png").is_file(), out.stderr
    with vt.ShardedDatabase.open(db) as s:
        assert s.query(str(image_dir / "scene0_b.jpg"), top=1)[0].path.endswith("scene0_b.jpg")
        with pytest.raises(vt.ReadOnly):
            s.remove([0])


def test_dask_add_writes_the_local_database(ukb56d, tmp_path, scheduler):
    """``add --dask local:2``: workers extract and quantise; the index is the local one."""
    images = [*ukb56d["images"][:12]]
    local, dist = tmp_path / "local", tmp_path / "dist"
    run("add", local, *images, "--vocab", ukb56d["vocab"], "--batch-size", "5")
    out = run("add", dist, *images, "--vocab", ukb56d["vocab"], "--batch-size", "5", "--dask", "local:2")
    assert "added 12 images" in out.stdout
    with vt.Database.open(local) as a, vt.Database.open(dist) as b:
        for key in ("offsets", "ids", "counts"):
            np.testing.assert_array_equal(np.concatenate([getattr(s, key) for s in a.inverted.segments]),
                                          np.concatenate([getattr(s, key) for s in b.inverted.segments]))
        np.testing.assert_array_equal(a.inverted.norm1, b.inverted.norm1)
        assert [{k: v for k, v in r.items() if k != "added_at"} for r in a.rows()] == \
               [{k: v for k, v in r.items() if k != "added_at"} for r in b.rows()]
        for i in range(12):
            ka, kb = a.keypoints(i), b.keypoints(i)
            assert ka.keys() == kb.keys() and "code" in ka
            for k in ka:
                np.testing.assert_array_equal(ka[k], kb[k])
    again = run("add", dist, *images, "--dask", scheduler)  # hashed on the workers, nothing decoded
    assert "added 0 images" in again.stdout and "12 already indexed" in again.stdout


def test_a_real_scheduler_trains_adds_and_queries_as_locally(ukb56d, tmp_path, scheduler):
    images = ukb56d["images"][:8]
    run("train", *images, "-o", tmp_path / "local.vtv", "--depth", "2")
    run("train", *images, "-o", tmp_path / "dask.vtv", "--depth", "2", "--dask", scheduler)
    digests = {vt.Vocabulary.load(tmp_path / f"{v}.vtv").digest for v in ("local", "dask")}
    assert len(digests) == 1
    run("add", tmp_path / "one", *images, "--vocab", tmp_path / "local.vtv")
    run("add", tmp_path / "two", *images, "--vocab", tmp_path / "dask.vtv", "--shards", "2",
        "--dask", scheduler)
    expected = results(tmp_path / "one", images, "--verify")
    same_rankings(results(tmp_path / "two", images, "--verify", "--dask", scheduler), expected, verify=True)
    same_rankings(results(tmp_path / "two", images), results(tmp_path / "one", images), verify=False)
    # nothing of ours is left running (the cluster's own processes aside; other processes of the
    # machine, such as a benchmark, are not this test's)
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout.splitlines()
    assert [line for line in ps if "vocabtree.cli" in line and str(tmp_path) in line] == []


def test_dask_addresses_are_checked_before_any_work(tmp_path):
    """Before the database is opened or a process started: one line each, exit status 2."""
    cap = 4 * (os.cpu_count() or 1)
    for address, says in (("nowhere", "tcp://host:port"), ("localhost:8786", "tcp://host:port"),
                          ("local:zero", "local:N with N >= 1"), ("local:0", "local:N with N >= 1"),
                          (f"local:{cap + 1}", f"at most {cap} local workers")):
        for command in ("query", "add"):
            out = run(command, tmp_path / "none", "a.jpg", "--dask", address, ok=False)
            assert out.returncode == 2 and out.stderr.count("\n") == 1 and says in out.stderr, out.stderr
            assert f"{command}: argument --dask:" in out.stderr


def test_one_local_worker_adds_and_answers_as_this_process(vocab, image_dir, tmp_path):
    """The quick tier's cluster: one local worker extracts and quantises the synthetic images,
    then holds the shards that answer; the same database and the same answers as locally. Its
    workers keep the fast allocator (Dask's nanny default MALLOC_TRIM_THRESHOLD_ slowed extraction
    in them by 30 %)."""
    from vocabtree.distributed import connect, dask_extract
    from vocabtree.distributed.cluster import SLOW_MALLOC_SETTING

    paths = sorted(str(p) for p in image_dir.glob("*.jpg"))
    run("add", tmp_path / "local", *paths, "--vocab", vocab, "--shards", "2", "--whole")
    with connect("local:1") as client:
        seen = client.run(lambda: __import__("os").environ.get(SLOW_MALLOC_SETTING, ""))
        assert list(seen.values()) == [""]
        with vt.ShardedDatabase.create(tmp_path / "dask", vocab, 2, whole=True) as db:
            db.add(paths, extract=dask_extract(client, db.vocabulary, db.config.beam))
        with vt.open_database(tmp_path / "dask", dask=client) as remote, \
                vt.open_database(tmp_path / "local") as here:
            for path in paths[:3]:
                for whole in ("off", "only"):  # the whole-image descriptors, described on the worker
                    a, b = remote.query(path, top=4, whole=whole), here.query(path, top=4, whole=whole)
                    assert [(h.path, round(h.score, 5)) for h in a] == \
                        [(h.path, round(h.score, 5)) for h in b]


def test_evaluate_in_shards_on_dask_gives_the_plain_figures(ukb56d, tmp_path, scheduler):
    """``evaluate --shards 3 --dask``: the sample and the images extracted on the workers,
    the queries answered by shard actors; the same tree, hence the same figures."""
    root = tmp_path / "ukb"
    root.mkdir()
    for src in ukb56d["images"][:16]:
        (root / src.name).symlink_to(src)
    args = ("evaluate", "ukbench", root, "--depth", "3", "--json")
    plain = json.loads(run(*args).stdout)
    spread = json.loads(run(*args, "--shards", "3", "--dask", scheduler).stdout)
    assert spread["settings"]["words"] == plain["settings"]["words"]
    for key in ("ns_score", "map", "recall@1"):
        assert spread[key] == pytest.approx(plain[key], abs=1e-6), key
    assert [q["top"] for q in spread["per_query"]] == [q["top"] for q in plain["per_query"]]


@pytest.mark.slow
def test_a_script_without_the_main_guard_is_told_why_its_local_cluster_failed(tmp_path):
    """Dask's local workers import the script again: without ``if __name__ == "__main__":`` the
    cluster cannot start, and the script gets one vocabtree error saying so (its second run is
    stopped before it starts a cluster of its own)."""
    script = tmp_path / "noguard.py"
    script.write_text("from vocabtree.distributed import connect\n"
                      "with connect('local:1') as c:\n"
                      "    print('workers', len(c.scheduler_info()['workers']))\n")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=180,
                         cwd=tmp_path)
    assert out.returncode == 1 and "workers" not in out.stdout
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("vocabtree.errors.Error: --dask local:1: Dask's worker processes failed to start")
    assert "if __name__ == '__main__':" in last and out.stderr.count("Traceback") == 1, out.stderr
    guarded = tmp_path / "guard.py"
    guarded.write_text("from vocabtree.distributed import connect\n"
                       "if __name__ == '__main__':\n"
                       "    with connect('local:1') as c:\n"
                       "        print('workers', len(c.scheduler_info()['workers']))\n")
    out = subprocess.run([sys.executable, str(guarded)], capture_output=True, text=True, timeout=180,
                         cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == "workers 1", out.stderr


class _Done:
    """A finished Dask future: its value, or the error it raises."""

    def __init__(self, value=None, error: Exception | None = None) -> None:
        self.value, self.error = value, error

    def result(self, timeout=None):
        if self.error is not None:
            raise self.error
        return self.value


class _NoScheduler:
    """A Dask client whose scheduler is gone: every submission comes back cancelled."""

    def submit(self, *args, **kwargs) -> _Done:
        from distributed.client import FutureCancelledError

        return _Done(error=FutureCancelledError("ShardActor-1", "scheduler-connection-lost"))


def test_a_shard_reopened_while_the_scheduler_is_gone_is_unavailable_not_an_internal_error():
    """The service answers 503 for ``Unavailable`` and 500 for anything else: a shard whose
    reopening the lost scheduler cancelled (a real scheduler restart did this) is unavailable,
    named, and a cancelled actor call counts as a lost worker."""
    from distributed.client import FutureCancelledError

    from vocabtree.distributed.replicas import Replicas, lost

    actor = object()
    shard = Replicas(_NoScheduler(), "db/shard-001", actors=[actor])
    with pytest.raises(vt.errors.Unavailable, match="db/shard-001: shard unavailable .*scheduler was lost"):
        shard.failed(actor)
    assert shard.actors == []
    assert lost(actor, FutureCancelledError("x", "scheduler-connection-lost"))
    assert not lost(actor, ValueError("the shard's own error"))


class _LostActor:
    """An actor that describes its shard, then finds its worker gone at every call."""

    def described(self) -> _Done:
        return _Done((None, None, None))

    def call(self, *args, **kwargs) -> _Done:
        return _Done(error=RuntimeError("Worker holding Actor was lost"))


class _NoWorkers(_NoScheduler):
    def scheduler_info(self) -> dict:
        return {"workers": {}}


def test_a_read_whose_retry_finds_its_worker_lost_too_is_unavailable():
    """A read is retried once on another replica; when that one's worker is lost as well, the
    caller gets ``Unavailable`` (503), not the worker's error (500)."""
    from vocabtree.distributed.actors import ActorShard
    from vocabtree.distributed.replicas import Replicas

    shard = ActorShard(Replicas(_NoWorkers(), "db/shard-002", count=2, actors=[_LostActor(), _LostActor()]))
    with pytest.raises(vt.errors.Unavailable, match="db/shard-002: shard unavailable"):
        len(shard)
