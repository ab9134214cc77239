"""The command line's arguments and messages: where options go, what is refused before any work
and in one line, and what each message says."""

from __future__ import annotations

import hashlib

from conftest import run


def images(image_dir):
    return sorted(str(p) for p in image_dir.glob("*.jpg"))


def digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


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
