"""The command line's arguments and messages: where options go, what is refused before any work
and in one line, and what each message says."""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from conftest import CLI, ROUTE_FRAMES, debris, one_line_error, run, textured

import vocabtree as vt
from vocabtree.cli.main import BROKEN_PIPE
from vocabtree.config import SEED_MAX, QueryConfig, TreeConfig, check, updated
from vocabtree.database import Hit, reranked
from vocabtree.verify import Verification


def images(image_dir):
    return sorted(str(p) for p in image_dir.glob("*.jpg"))


def digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_outputs_inside_a_database_are_refused_and_it_stays_whole(vocab, image_dir, tmp_path):
    db = tmp_path / "db"
    run("add", db, *images(image_dir)[:2], "--vocab", vocab)
    before = digest(db)
    for args in (["train", image_dir, "-o", db / "vocabulary.vtv"],
                 ["export-vocab", vocab, "-o", db / "words.txt"],
                 ["import-vocab", vocab, "-o", db / "thumbnails" / "v.vtv"]):
        out = run(*args, ok=False)
        assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
        assert f"inside the database {db}; write it elsewhere" in out.stderr
    assert digest(db) == before
    run("info", db)


def test_inputs_may_follow_options_and_errors_name_the_command(vocab, image_dir, tmp_path):
    imgs = images(image_dir)
    db = tmp_path / "db"
    out = run("add", db, "--vocab", vocab, imgs[0], "--batch-size", "1", imgs[1])
    assert "added 2" in out.stdout + out.stderr
    run("remove", db, "--wait", "1", "1")
    assert [r.split()[0] for r in run("list", db).stdout.splitlines()[-1:]] == ["0"]
    for args, command, wrong in ((["add", db, "--bogus", imgs[2]], "add", "--bogus"),
                                 (["query", db, imgs[0], "--bogus"], "query", "--bogus"),
                                 (["remove", db, "--nope"], "remove", "--nope")):
        out = run(*args, ok=False)
        assert out.returncode == 2 and out.stderr.strip() == (
            f"vocabtree: error: {command}: unrecognized arguments: {wrong} "
            f"(see 'vocabtree {command} --help')"), out.stderr


def test_quiet_runs_that_fail_still_say_why(vocab, image_dir, tmp_path):
    (tmp_path / "mixed").mkdir()
    for k in range(5):
        (tmp_path / "mixed" / f"bad{k}.jpg").write_text("junk")
    out = run("add", tmp_path / "db", tmp_path / "mixed", "--vocab", vocab, "-q", ok=False)
    assert out.returncode == 1 and out.stdout == ""
    assert out.stderr.count("vocabtree: warning: skipped: ") == 5 and "bad0.jpg: not an image" in out.stderr
    run("add", tmp_path / "db", images(image_dir)[0], "--vocab", vocab)
    out = run("query", tmp_path / "db", images(image_dir)[5], "--min-score", "100", "-q", ok=False)
    assert out.returncode == 1 and "no match" in out.stderr
    out = run("add", tmp_path / "db", images(image_dir)[1], "-q")  # a quiet success says nothing
    assert out.stdout == out.stderr == ""


def test_loops_refuses_a_feature_or_seed_its_vocabulary_overrides(vocab, route):
    for extra, says in ((["--feature", "orb"],
                         f"--feature orb, but {vocab} is a vocabulary of sift features"),
                        (["--seed", "3"], "--seed seeds the vocabulary trained without --vocab")):
        out = run("loops", route, "--vocab", vocab, *extra, ok=False)
        assert out.returncode == 2 and out.stderr.count("\n") == 1 and says in out.stderr, out.stderr


def test_loops_counts_every_position_and_names_an_empty_folder(route, tmp_path):
    (tmp_path / "empty").mkdir()
    out = run("loops", tmp_path / "empty", ok=False)
    assert out.returncode == 1
    assert out.stderr.strip() == f"vocabtree: error: {tmp_path / 'empty'}: no image files found"
    frames = tmp_path / "four"
    frames.mkdir()
    for k in range(3):
        (frames / f"{k}.jpg").write_bytes((route / f"a_{k:02d}.jpg").read_bytes())
    (frames / "3.jpg").write_text("junk")
    out = run("loops", frames, "--feature", "orb")
    assert "4 frames (1 skipped)" in out.stdout and "frame 3 skipped" in out.stderr


def test_refused_values_name_their_option(tmp_path):
    for args, says in ((["serve", tmp_path, "--max-upload-mb", "0"], "serve: argument --max-upload-mb: "),
                       (["loops", tmp_path, "--velocities", "0"],
                        "loops: argument --velocities: each speed ratio must be a positive number (got 0)"),
                       (["loops", tmp_path, "--velocities", "1,x"],
                        "loops: argument --velocities: not a comma"),
                       (["loops", tmp_path, "--exclude-recent", "5x"],
                        "loops: argument --exclude-recent: not a number of frames (40) or seconds (4s)")):
        out = run(*args, ok=False)
        assert out.returncode == 2 and out.stderr.count("\n") == 1 and says in out.stderr, out.stderr


def test_a_truncated_orbslam_vocabulary_is_named_with_a_hint(tmp_path):
    lines = ["2 2 0 0"] + [f"{p} {leaf} " + " ".join(["7"] * 32) + f" {w}"
                           for p, leaf, w in ((0, 0, 0), (0, 0, 0), (1, 1, 0.5), (1, 1, 0.5))]
    (tmp_path / "cut.txt").write_text("\n".join(lines) + "\n")  # node 2's children are cut off
    out = run("import-vocab", tmp_path / "cut.txt", "-o", tmp_path / "v.vtv", ok=False)
    assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
    assert f"{tmp_path / 'cut.txt'}: " in out.stderr and "a truncated or damaged file?" in out.stderr


def test_notes_and_warnings_take_their_own_line_beside_a_progress_bar(capsys):
    """The compile note and log lines clear the bars, print, and draw the bars again below."""
    import logging

    from vocabtree.cli.main import _BarSafe, _note
    from vocabtree.progress import progress

    handler = _BarSafe()
    handler.setFormatter(logging.Formatter("vocabtree: %(levelname)s: %(message)s"))
    log = logging.getLogger("vocabtree.test.bars")
    log.addHandler(handler)
    try:
        for k in progress(range(3), total=3, desc="adding", enabled=True):
            if k == 1:
                _note("compiling")
                log.warning("a warning")
    finally:
        log.removeHandler(handler)
    lines = capsys.readouterr().err.replace("\r", "\n").splitlines()
    assert "vocabtree: note: compiling" in lines and "vocabtree: WARNING: a warning" in lines


def test_the_option_reference_in_the_docs_is_the_parsers():
    """docs/cli.md holds what ``python -m vocabtree.cli.reference`` generates: every option of
    every command, with its help and default (regenerate with ``--write docs/cli.md``)."""
    from pathlib import Path

    from vocabtree.cli.reference import reference, written

    doc = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    assert written(doc) == doc
    text = reference()
    for command, flag in (("loops", "--embed-weight W"), ("loops", "--seed S"), ("serve", "--dask ADDRESS"),
                          ("pairs", "--expand N"), ("add", "--wait SECONDS")):
        section = text.split(f"### `vocabtree {command}`")[1].split("### ")[0]
        assert f"| `{flag}` |" in section, (command, flag)


def test_summaries_name_ids_and_count_in_the_singular(vocab, image_dir, tmp_path):
    """Two new files of one content in one add: the second is a duplicate of the id the first got
    (not "(image (this batch: ...))"); one image is "1 image"."""
    for name in ("c.jpg", "d.jpg"):
        (tmp_path / name).write_bytes((image_dir / "scene3_a.jpg").read_bytes())
    out = run("add", tmp_path / "db", tmp_path / "c.jpg", tmp_path / "d.jpg", "--vocab", vocab, "-v")
    assert f"already indexed: {tmp_path / 'd.jpg'} (image 0)" in out.stdout, out.stdout
    out = run("train", image_dir / "scene0_a.jpg", "-o", tmp_path / "one.vtv", "--depth", "2")
    assert " descriptors of 1 image, " in out.stdout, out.stdout


def test_show_finds_images_added_by_relative_path(vocab, image_dir, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(image_dir, work / "pics")
    subprocess.run([*CLI, "add", "db.vtdb", "pics", "--vocab", str(vocab)], cwd=work, check=True,
                   capture_output=True)
    query = work / "pics" / "scene1_b.jpg"
    out = run("show", work / "db.vtdb", query, "--top", "2", "-o", tmp_path / "a.png")
    assert out.stderr == "" and f"wrote {tmp_path / 'a.png'}" in out.stdout
    (work / "pics").rename(tmp_path / "moved")
    out = run("show", work / "db.vtdb", tmp_path / "moved" / "scene1_b.jpg", "-o", tmp_path / "b.png",
              "--top", "2", ok=False)
    assert out.returncode == 1 and (tmp_path / "b.png").is_file()  # drawn, with grey boxes
    assert out.stderr.count("vocabtree: warning: drawn as a grey box:") == 2
    out = run("show", work / "db.vtdb", tmp_path / "moved" / "scene1_b.jpg", "-o", tmp_path / "c.png",
              "--top", "2", "--image-root", tmp_path / "moved")
    assert out.stderr == ""


def test_empty_and_meaningless_inputs_say_why(vocab, image_dir, tmp_path):
    (tmp_path / "empty").mkdir()
    out = run("add", tmp_path / "db", tmp_path / "empty", "--vocab", vocab, ok=False)
    assert out.returncode == 1 and "no image files found" in out.stderr and not (tmp_path / "db").exists()
    vt.Database.create(tmp_path / "db", vocab).close()
    out = run("query", tmp_path / "db", images(image_dir)[0], ok=False)
    assert out.returncode == 1 and "the database holds no images" in out.stderr
    run("add", tmp_path / "db", *images(image_dir))
    out = run("query", tmp_path / "db", tmp_path / "empty", ok=False)
    assert out.returncode == 1 and "no image files found" in out.stderr
    out = run("query", tmp_path / "db", images(image_dir)[0], "--stop-words", "1000000", "--json", ok=False)
    assert out.returncode == 1 and json.loads(out.stdout)["results"] == []
    assert "no match (no database image shares a visual word outside the 1000000 most frequent" in out.stderr
    out = run("query", tmp_path / "db", images(image_dir)[0], "--min-score", "0.4", "--json")
    scores = [h["score"] for h in json.loads(out.stdout)["results"]]
    assert scores and min(scores) >= 0.4 and len(scores) < 8


def test_a_closed_pipe_ends_quietly(vocab, image_dir, tmp_path):
    run("add", tmp_path / "db", *images(image_dir), "--vocab", vocab)
    p = subprocess.Popen([*CLI, "info", str(tmp_path / "db")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before the first line
    _, err = p.communicate(timeout=120)
    assert p.returncode == BROKEN_PIPE and err == b""


def test_train_checks_its_output_first_and_leaves_no_part_file(image_dir, tmp_path, monkeypatch):
    (tmp_path / "adir").mkdir()

    def no_work(*args, **kw):
        raise AssertionError("features were extracted before the output was checked")

    with monkeypatch.context() as m:
        m.setattr("vocabtree.vocab.train.extract_many", no_work)
        for target, reason in ((tmp_path / "adir", "is a directory"),
                               (tmp_path / "no" / "v.vtv", "no such directory")):
            out = run("train", image_dir, "-o", target, ok=False)
            assert out.returncode == 1 and f"cannot write the vocabulary ({reason}" in out.stderr
    p = subprocess.Popen([*CLI, "train", str(image_dir), "-o", str(tmp_path / "v.vtv"), "--progress"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stderr.read(1)  # its first progress bar: training is under way (Python has long started)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=120)
    assert p.returncode in (0, 130) and debris(tmp_path) == []


def test_files_of_the_wrong_kind_are_named(vocab, image_dir, tmp_path):
    img = images(image_dir)[0]
    run("add", tmp_path / "db", img, "--vocab", vocab)
    cases = ((["add", vocab, img], f"{vocab} is a vocabulary, not a database"),
             (["add", tmp_path / "new", img, "--vocab", tmp_path / "db"],
              f"{tmp_path / 'db'} is a database, not a vocabulary"),
             (["info", img], f"{img}: not a vocabtree file"),
             (["query", img, img], f"{img} is an image, not a database (the database comes first: "
                                   "vocabtree COMMAND DB IMAGES)"))
    for args, message in cases:
        out = run(*args, ok=False)
        assert out.returncode == 1 and out.stderr.strip() == f"vocabtree: error: {message}", out.stderr


def _png_with_bad_profile():
    png = cv2.imencode(".png", textured(3))[1].tobytes()

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return png[:33] + chunk(b"iCCP", b"bad\x00\x00" + zlib.compress(b"\x00" * 100)) + png[33:]


@pytest.mark.slow  # a process per command
def test_no_other_library_writes_to_stderr(vocab, image_dir, tmp_path):
    (tmp_path / "profile.png").write_bytes(_png_with_bad_profile())
    (tmp_path / "cut.jpg").write_bytes((image_dir / "scene0_a.jpg").read_bytes()[:3000])
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
    (tmp_path / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100)
    runs = [run("train", tmp_path, image_dir, "-o", tmp_path / "v.vtv", "--depth", "2", ok=False,
                process=True),
            run("add", tmp_path / "db", tmp_path, "--vocab", vocab, ok=False, process=True),
            run("query", tmp_path / "db", tmp_path, ok=False, process=True),
            run("loops", tmp_path / "broken.mp4", ok=False, process=True)]
    lines = [line for r in runs for line in r.stderr.splitlines()]
    assert lines and all(line.startswith("vocabtree: ") for line in lines), lines
    assert any("cut.jpg: truncated" in line for line in lines)
    assert any("broken.mp4: cannot open the video" in line for line in lines)
    assert "profile.png" not in "".join(lines)  # decoded fine, its profile ignored


def test_output_summaries_plurals_and_verbosity(vocab, image_dir, tmp_path):
    imgs = images(image_dir)
    out = run("add", tmp_path / "db", imgs[0], "--vocab", vocab)
    assert "added 1 image " in out.stdout
    out = run("add", tmp_path / "db", *imgs[:3])
    assert out.stdout.count("\n") == 1 and "added 2 images" in out.stdout
    assert "1 already indexed" in out.stdout
    out = run("add", tmp_path / "db", *imgs[:3], "-v")
    assert out.stdout.count("already indexed: ") == 3
    assert run("add", tmp_path / "db", *imgs, "-q").stdout == ""
    (tmp_path / "bad.jpg").write_bytes(b"")
    out = run("add", tmp_path / "db", tmp_path / "bad.jpg", ok=False)
    assert out.stderr.startswith("vocabtree: warning: skipped: ")
    from vocabtree.cli.main import parser

    sub = next(a for a in parser()._actions if a.dest == "command")
    for name, sp in sub.choices.items():
        flags = {f for a in sp._actions for f in a.option_strings}
        assert {"-q", "--quiet", "-v", "--verbose"} <= flags, name
    assert run("info", tmp_path / "db", "-q").stdout.startswith("{")  # results still print


def test_every_argument_is_described(graf_vocab, tmp_path):
    from vocabtree.cli.main import parser

    sub = next(a for a in parser()._actions if a.dest == "command")
    for name, sp in sub.choices.items():
        for a in sp._actions:
            assert a.help, f"{name} {a.dest} has no help"
    helptext = " ".join(run("evaluate", "vpr", "--help").stdout.split())
    assert '"query stem": [matching ref stems, ...]' in helptext
    assert "--min-inliers" in run("show", "--help").stdout
    voc_path, seq = graf_vocab
    out = json.loads(run("evaluate", "homography", seq, "--vocab", voc_path, "--json", "--workdir",
                         tmp_path / "evaluation").stdout)
    assert out["settings"]["words"] == vt.Vocabulary.load(voc_path).n_words
    reused = vt.Vocabulary.load(tmp_path / "evaluation" / "vocabulary.vtv")
    assert reused.digest == vt.Vocabulary.load(voc_path).digest  # not trained again


def test_plots_show_what_they_measure(graf_vocab, route, tmp_path):
    voc_path, seq = graf_vocab
    out = run("evaluate", "homography", seq, "--vocab", voc_path, "--verify", "--plot", tmp_path / "h.png")
    assert f"wrote {tmp_path / 'h.png'}: evaluation plot" in out.stdout
    drawn = cv2.imread(str(tmp_path / "h.png"))
    assert drawn.shape[:2] == (440, 1100)  # two panels: rank and corner error per image
    blue = (drawn[:, :, 0] > 150) & (drawn[:, :, 2] < 100)
    green = (drawn[:, :, 1] > 100) & (drawn[:, :, 0] < 100) & (drawn[:, :, 2] < 100)
    assert blue[:, :550].sum() > 500 and green[:, 550:].sum() > 500  # both panels have bars
    n = ROUTE_FRAMES
    truth = {n + k: [j for j in (k - 1, k, k + 1) if 0 <= j < n] for k in range(n)}
    (tmp_path / "gt.json").write_text(json.dumps(truth))
    args = ["loops", route, "--feature", "orb", "--exclude-recent", "40", "--sequence", "10",
            "--train-frames", str(n), "--gt", tmp_path / "gt.json"]
    rows = [json.loads(line) for line in run(*args, "--json").stdout.splitlines()]
    loops, summary = rows[:-1], rows[-1]["summary"]
    correct = [r for r in loops if r["match"] in truth.get(r["frame"], [])]
    assert loops and summary["precision"] == round(len(correct) / len(loops), 4) >= 0.9
    assert summary["recall"] == round(len({r["frame"] for r in correct}) / n, 4)
    text = run(*args, "--plot", tmp_path / "l.png").stdout
    assert f"precision {summary['precision']}, recall {summary['recall']}" in text
    assert f"wrote {tmp_path / 'l.png'}" in text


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


def test_a_change_to_the_value_a_setting_has_builds_no_new_config():
    """``updated`` returns the config itself when nothing changes (a per-query call builds and
    checks nothing); a real change is applied and checked, and an equal value of another type
    is checked as given."""
    base = QueryConfig()
    assert updated(base, QueryConfig, {"top": base.top, "score": None}) is base
    assert updated(None, QueryConfig, {"stop_words": 0}) is updated(None, QueryConfig, {})
    assert updated(base, QueryConfig, {"top": 3}).top == 3 and base.top != 3
    with pytest.raises(vt.ParameterError, match="top"):
        updated(base, QueryConfig, {"top": "3"})
    with pytest.raises(vt.ParameterError, match="verify"):
        updated(base, QueryConfig, {"verify": 1})
    with pytest.raises(vt.ParameterError, match="unknown QueryConfig setting"):
        updated(base, QueryConfig, {"tpo": 3})


def test_swapped_query_arguments_name_the_image(vocab, image_dir, tmp_path):
    img = images(image_dir)[0]
    run("add", tmp_path / "db", img, "--vocab", vocab)
    for command in (["query", img, tmp_path / "db"],
                    ["show", img, tmp_path / "db", "-o", tmp_path / "x.png"]):
        line = one_line_error(run(*command, ok=False), 1)
        assert f"{img} is an image, not a database" in line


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


def test_the_first_compilation_is_announced_once():
    import numba

    from vocabtree.progress import notify_compiling

    said = []
    with notify_compiling(said.append):
        numba.njit(lambda x: x + 1)(1)  # a new function: numba compiles it
        numba.njit(lambda x: x * 2)(1)
    numba.njit(lambda x: x - 1)(1)  # after the block: not listened to
    assert len(said) == 1 and "compiling" in said[0]


def test_replicas_need_a_cluster_and_a_range(vocab, image_dir, tmp_path):
    """``serve --replicas`` is for shards held on Dask: without ``--dask`` it is refused before
    anything starts, and outside 1..64 at parse time (both exit 2, one line)."""
    run("add", tmp_path / "db", *images(image_dir)[:2], "--vocab", vocab)
    assert "replicas are actors on a Dask cluster (--dask)" in one_line_error(
        run("serve", tmp_path / "db", "--replicas", "2", ok=False))
    assert "--replicas: replicas must be in 1..64 (got 0)" in one_line_error(
        run("serve", tmp_path / "db", "--replicas", "0", "--dask", "local", ok=False))


def test_idf_vocabulary_needs_a_vocabulary_that_carries_word_weights(image_dir, tmp_path):
    one = vt.Vocabulary.train([np.random.default_rng(0).random((500, 128), np.float32) * 100], depth=2,
                              branching=4)
    one.save(tmp_path / "one.vtv")  # trained on one image: no weights
    line = one_line_error(run("add", tmp_path / "db", images(image_dir)[0], "--vocab", tmp_path / "one.vtv",
                              "--idf", "vocabulary", ok=False))
    assert "idf 'vocabulary' needs a vocabulary that carries word weights" in line
    assert not (tmp_path / "db").exists()
    line = one_line_error(run("add", tmp_path / "db", images(image_dir)[0], "--vocab", tmp_path / "one.vtv",
                              "--idf", "frames", ok=False))
    assert "--idf" in line and "vocabulary" in line
