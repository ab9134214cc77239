"""The command line's arguments and messages: where options go, what is refused before any work
and in one line, and what each message says."""

from __future__ import annotations

import hashlib

from conftest import run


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
