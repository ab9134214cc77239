"""Careless use, second round: out-of-range options, swapped arguments, empty databases, foreign
files that almost fit, damaged but decodable images. Each behaviour is pinned once, by name."""

from __future__ import annotations

import gzip
import json
import os
import shutil
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from conftest import run, textured

import vocabtree as vt
from vocabtree.config import INT64_MAX, SEED_MAX, QueryConfig, TreeConfig, check
from vocabtree.database import Hit, reranked
from vocabtree.features.decode import decode
from vocabtree.verify import Verification


def images(image_dir):
    return sorted(str(p) for p in image_dir.glob("*.jpg"))


def one_line_error(out, status=2) -> str:
    """The error line of a refused command (one line, the right status, no traceback)."""
    lines = out.stderr.strip().splitlines()
    assert out.returncode == status, out.stderr
    assert len(lines) == 1 and lines[0].startswith("vocabtree: error: "), out.stderr
    return lines[0]


# ---------------------------------------------------------------------------- options and their rules

@pytest.mark.parametrize("argv, says", [
    (["train", "x", "-o", "z.vtv", "--seed", "-1"], "seed must be in 0..4294967295 (got -1)"),
    (["update-vocab", "db", "--seed", "-1"], "seed must be in"),
    (["demo", "--seed", "-1"], "seed must be in"),
    (["loops", "frames", "--seed", "-1"], "seed must be in"),
    (["evaluate", "ukbench", "root", "--seed", "-1"], "seed must be in"),
    (["train", "x", "-o", "z.vtv", "--depth", "13"], "depth must be in 1..12 (got 13)"),
    (["query", "db", "q.jpg", "--min-score", "nan"], "min_score must be a finite number"),
    (["query", "db", "q.jpg", "--top", "abc"], "not an integer: 'abc'"),
    (["query", "db", "q.jpg", "--affine-views", "1000"], "affine_views must be in 0..32 (got 1000)"),
    (["query", "db", "q.jpg", "--embed-weight", "inf"], "embed_weight must be a finite number"),
    (["list", "db", "--offset", "-1"], "offset must be >= 0 (got -1)"),
    (["list", "db", "--limit", "99999999999999999999999"], "limit must be in 1..9223372036854775807"),
    (["list", "db", "--limit", "0"], "limit must be >= 1 (got 0)"),
    (["add", "db", "x.jpg", "--score-levels", "0"], "score_levels must be in 1..12 (got 0)"),
    (["add", "db", "x.jpg", "--shards", "0"], "shards must be in 1..1024 (got 0)"),
    (["serve", "db", "--port", "70000"], "port must be in 0..65535 (got 70000)"),
    (["loops", "frames", "--min-inliers", "2"], "min_inliers must be in 4..1000000 (got 2)"),
])
def test_an_out_of_range_option_is_a_one_line_usage_error(argv, says):
    line = one_line_error(run(*argv, ok=False))
    assert says in line and "Traceback" not in line


def test_config_rules_are_the_ones_the_cli_applies():
    """One rule per setting: the config class refuses what the parser refuses, with the same words;
    types are checked too (a string for a number, a NumPy integer accepted)."""
    for cls, name, bad in ((TreeConfig, "seed", -1), (TreeConfig, "seed", SEED_MAX + 1),
                           (QueryConfig, "affine_views", 33), (QueryConfig, "min_score", float("nan")),
                           (QueryConfig, "top", "3"), (QueryConfig, "verify", "yes")):
        with pytest.raises(vt.ParameterError) as e:
            cls(**{name: bad})
        with pytest.raises(vt.ParameterError) as again:
            check(cls, name, bad)
        assert str(e.value) == str(again.value) and name in str(e.value)
    assert QueryConfig(top=np.int64(3), min_score=np.float32(0.5)).top == 3
    assert TreeConfig(seed=SEED_MAX).seed == SEED_MAX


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


# ---------------------------------------------------------------------------- ids out of every range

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


# ---------------------------------------------------------------------------- arguments and files

def test_swapped_query_arguments_name_the_image(vocab, image_dir, tmp_path):
    img = images(image_dir)[0]
    run("add", tmp_path / "db", img, "--vocab", vocab)
    for command in (["query", img, tmp_path / "db"],
                    ["show", img, tmp_path / "db", "-o", tmp_path / "x.png"]):
        line = one_line_error(run(*command, ok=False), 1)
        assert f"{img} is an image, not a database" in line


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


def test_skipped_inputs_are_one_wording_and_status_one(vocab, image_dir, tmp_path):
    bad = tmp_path / "cut.jpg"
    bad.write_bytes(cv2.imencode(".jpg", textured(1))[1].tobytes()[:3000])
    good = images(image_dir)
    out = run("train", *good, bad, "-o", tmp_path / "v.vtv", "--depth", "2", ok=False)
    assert out.returncode == 1 and f"vocabtree: warning: skipped: {bad}: " in out.stderr
    assert "(1 skipped)" in out.stdout and (tmp_path / "v.vtv").is_file()
    out = run("add", tmp_path / "db", good[0], bad, "--vocab", vocab, ok=False)
    assert out.returncode == 1 and f"vocabtree: warning: skipped: {bad}: " in out.stderr


def test_plots_without_matplotlib_are_refused_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    for argv in (["evaluate", "homography", tmp_path / "missing", "--plot", tmp_path / "x.png"],
                 ["loops", tmp_path / "missing", "--plot", tmp_path / "x.png"]):
        line = one_line_error(run(*argv, ok=False), 1)
        assert "--plot needs matplotlib" in line  # not the missing data: nothing was read


def test_version_names_what_figures_depend_on():
    out = run("--version").stdout
    assert out.startswith(f"vocabtree {vt.__version__} (Python ")
    for name, module in (("NumPy", np), ("OpenCV", cv2)):
        assert f"{name} {module.__version__}" in out
    assert "numba " in out


def test_tables_have_a_header_and_say_why_a_lower_score_ranks_higher(ukb56d):
    out = run("query", ukb56d["db"], ukb56d["images"][5], "--top", "6").stdout.splitlines()
    assert out[1].split() == ["rank", "score", "id", "path", "verification"]
    v = Verification(True, 40, "homography", np.eye(3), 1.0, 60, np.zeros((40, 2), np.int64))
    r = Verification(False, 9, "homography", np.eye(3), 3.0, 30, np.zeros((9, 2), np.int64))
    hits = [Hit(1, "a", 0.9, v), Hit(2, "b", 0.3, v), Hit(3, "c", 0.2, r), Hit(4, "d", 0.5, None)]
    assert reranked(hits) == [None, "inliers", "consensus", None]


# ---------------------------------------------------------------------------- images

def _chunk(kind: bytes, data: bytes, crc: int | None = None) -> bytes:
    crc = zlib.crc32(kind + data) if crc is None else crc
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def test_a_damaged_ancillary_png_chunk_is_dropped_as_libpng_does():
    img = textured(4)
    png = cv2.imencode(".png", img)[1].tobytes()
    want = decode(png)
    for kind, data in ((b"iCCP", b"icc\x00\x00" + zlib.compress(b"\x01" * 64)), (b"tEXt", b"a\x00b")):
        broken = png[:33] + _chunk(kind, data, crc=0xDEADBEEF) + png[33:]
        assert np.array_equal(decode(broken, "profile.png"), want)
    idat = png.index(b"IDAT") - 4  # a damaged critical chunk is still refused
    (length,) = struct.unpack(">I", png[idat: idat + 4])
    end = idat + 12 + length
    bad = png[:end - 4] + b"\x00\x00\x00\x00" + png[end:]
    with pytest.raises(vt.ImageError, match="profile.png"):
        decode(bad, "profile.png")


def test_demo_photos_are_read_without_libpng_chatter(tmp_path, capfd):
    from vocabtree.demo import make_views

    db_paths, queries = make_views(tmp_path, 0)
    assert len(queries) == 2 * len(db_paths)
    assert cv2.imread(db_paths[0]).ndim == 3  # colour kept
    assert "libpng" not in capfd.readouterr().err


def test_the_first_compilation_is_announced_once():
    import numba

    from vocabtree.progress import notify_compiling

    said = []
    with notify_compiling(said.append):
        numba.njit(lambda x: x + 1)(1)  # a new function: numba compiles it
        numba.njit(lambda x: x * 2)(1)
    numba.njit(lambda x: x - 1)(1)  # after the block: not listened to
    assert len(said) == 1 and "compiling" in said[0]


# ---------------------------------------------------------------------------- vocabularies

def test_import_refuses_a_feature_whose_descriptors_differ_and_reads_gzip_text(tmp_path):
    from test_dbow import dbow_tree, write_orbslam

    nodes = dbow_tree(4, 2, 32, True, np.random.default_rng(0))
    write_orbslam(nodes, tmp_path / "ORBvoc.txt")
    for kind in ("brisk", "akaze"):
        out = run("import-vocab", tmp_path / "ORBvoc.txt", "-o", tmp_path / "v.vtv", "--feature", kind,
                  ok=False)
        assert "this vocabulary's are 32" in one_line_error(out, 1)
    assert not (tmp_path / "v.vtv").exists()
    (tmp_path / "ORBvoc.txt.gz").write_bytes(gzip.compress((tmp_path / "ORBvoc.txt").read_bytes()))
    run("import-vocab", tmp_path / "ORBvoc.txt.gz", "-o", tmp_path / "gz.vtv")
    run("import-vocab", tmp_path / "ORBvoc.txt", "-o", tmp_path / "plain.vtv")
    assert vt.Vocabulary.load(tmp_path / "gz.vtv").digest == vt.Vocabulary.load(tmp_path / "plain.vtv").digest
    (tmp_path / "cut.txt.gz").write_bytes((tmp_path / "ORBvoc.txt.gz").read_bytes()[:200])
    out = run("import-vocab", tmp_path / "cut.txt.gz", "-o", tmp_path / "c.vtv", ok=False)
    line = one_line_error(out, 1)
    assert "cut.txt.gz" in line and "\\x" not in line and len(line) < 300


@pytest.mark.slow  # two pytest runs
def test_missing_data_fails_under_ci_and_is_counted_loudly_otherwise(tmp_path):
    """The data fixture: skipped (and counted in the summary) locally, a failure in CI."""
    test = "tests/test_cli.py::test_ukb56_protocol_ns_score"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # the inner runs are not xdist workers, and keep their temporary folders inside this test's
    env = {k: v for k, v in os.environ.items()
           if k not in ("CI", "VOCABTREE_REQUIRE_DATA") and not k.startswith("PYTEST_XDIST")}
    env["VOCABTREE_DATA"] = str(tmp_path / "nowhere")
    inner = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-n0", "-q", test]
    local = subprocess.run([*inner, "--basetemp", str(tmp_path / "local")],
                           cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert local.returncode == 0 and "1 test skipped: the evaluation data is not at" in local.stdout
    ci = subprocess.run([*inner, "--basetemp", str(tmp_path / "ci")],
                        cwd=root, env={**env, "CI": "true"}, capture_output=True, text=True, timeout=300)
    assert ci.returncode == 1 and "evaluation data not found" in ci.stdout, ci.stdout
    shutil.rmtree(tmp_path, ignore_errors=True)
