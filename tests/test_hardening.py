"""What a new user hit (bad input, races, careless use), each pinned by a test named for the behaviour."""

from __future__ import annotations

import json
import shutil
import signal
import struct
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import ROUTE_FRAMES, run, textured

import vocabtree as vt
from vocabtree.cli.main import BROKEN_PIPE

CLI = [sys.executable, "-m", "vocabtree.cli"]


def images(image_dir):
    return sorted(str(p) for p in image_dir.glob("*.jpg"))


def debris(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".part")]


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
            outcomes.append(vt.Database.open_or_create(db, vocab))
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


def test_loop_frames_are_positions_in_the_input(route, tmp_path):
    paths = sorted(str(p) for p in route.glob("*.jpg"))
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 not a jpeg")
    listing = [paths[0], str(broken), *paths[1:]]
    (tmp_path / "seq.txt").write_text("\n".join(listing) + "\n")
    out = run("loops", f"@{tmp_path / 'seq.txt'}", "--feature", "orb", "--exclude-recent", "40",
              "--sequence", "10", "--train-frames", str(ROUTE_FRAMES), "--json")
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    loops, summary = rows[:-1], rows[-1]["summary"]
    assert summary["skipped"] == 1 and summary["frames"] == 2 * ROUTE_FRAMES + 1  # every position read
    assert "vocabtree: warning: frame 1 skipped:" in out.stderr
    assert loops and all(listing[r["frame"]] == r["path"] and listing[r["match"]] == r["match_path"]
                         for r in loops)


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


@pytest.fixture(scope="module")
def graf_vocab(shared_data, tmp_path_factory):
    """A small vocabulary of the graf sequence, and the sequence."""
    seq = shared_data / "graf"
    path = tmp_path_factory.mktemp("graf") / "graf.vtv"
    vt.Vocabulary.train(sorted(str(p) for p in seq.glob("img*.ppm")), vt.TreeConfig(depth=3)).save(path)
    return path, seq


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


def test_evaluate_extracts_as_its_feature_options_say(graf_vocab, tmp_path):
    _, seq = graf_vocab
    out = json.loads(run("evaluate", "homography", seq, "--first-octave", "0", "--depth", "2", "--json",
                         "--workdir", tmp_path / "evaluation").stdout)
    assert out["settings"]["first_octave"] == 0
    assert vt.Vocabulary.load(tmp_path / "evaluation" / "vocabulary.vtv").feature.first_octave == 0
    bad = run("evaluate", "homography", seq, "--feature", "orb", "--first-octave", "0", ok=False)
    assert bad.returncode != 0 and len(bad.stderr.strip().splitlines()) == 1
    assert "first_octave applies to SIFT kinds only" in bad.stderr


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


def test_compact_centres_shrink_the_vocabulary_and_every_database(image_dir, tmp_path):
    sizes = {}
    for centres in ("exact", "float16", "uint8"):
        voc = tmp_path / f"{centres}.vtv"
        run("train", image_dir, "-o", voc, "--max-features", "300", "--centres", centres)
        info = json.loads(run("info", voc).stdout)
        assert info["centres"] == {"exact": "float32"}.get(centres, centres)
        with vt.Database.create(tmp_path / f"{centres}.vtdb", voc) as db:
            sizes[centres] = db.info()["bytes_on_disk"]
    assert sizes["float16"] < 0.55 * sizes["exact"] and sizes["uint8"] < 0.3 * sizes["exact"]
    out = run("train", image_dir, "-o", tmp_path / "x.vtv", "--feature", "orb", "--centres", "uint8",
              ok=False)
    assert out.returncode == 2 and "centres 'uint8' need float descriptors (got orb)" in out.stderr


def test_identical_bags_score_exactly_one_whatever_the_voting_order():
    """The cause of the flaky test: l2 turns the voted dot product q.d (float32, good to about one
    unit in the last place, 1.2e-7) into 1 - sqrt(1 - q.d), so an image's score against itself was
    0.99965 or 1.0 depending on the order its postings were summed in (one segment, or one per
    image). Distances below float32's resolution are now zero: 1.0 in every order, every run."""
    from vocabtree.index import InvertedFile, idf

    rng = np.random.default_rng(1)
    bows = [(w := np.unique(rng.integers(0, 200, 60)).astype(np.int32), rng.integers(1, 4, len(w)))
            for _ in range(30)]
    dynamic = InvertedFile(200)
    dynamic.add(bows)
    dynamic.refresh()
    fixed = InvertedFile(200, idf=idf(dynamic.df, 30))
    for b in bows:  # one segment per image: another summation order
        fixed.add([b])
        fixed.refresh()
    for score in ("l1", "l2", "chi2", "bhattacharyya"):
        for i in range(30):
            a, d = fixed.scores(*bows[i], score=score), dynamic.scores(*bows[i], score=score)
            assert a[i] == pytest.approx(1.0, abs=1e-5) and d[i] == pytest.approx(1.0, abs=1e-5), score
            np.testing.assert_allclose(a, d, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(dynamic.scores(*bows[i], score=score), d)  # run to run


def test_a_feature_cache_returns_exactly_what_extraction_returns(image_dir, tmp_path, monkeypatch):
    """The suite's time goes to SIFT; its session-wide feature cache must change no result."""
    from vocabtree.features import cache

    gray = vt.features.decode((image_dir / "scene1_a.jpg").read_bytes())
    cfg = vt.FeatureConfig(max_features=300)
    monkeypatch.setattr(cache, "_directory", None)  # restored after the test: the session's cache
    fresh = vt.features.extract_gray(gray, cfg)
    vt.runtime.configure(feature_cache=tmp_path / "c")
    first, second = vt.features.extract_gray(gray, cfg), vt.features.extract_gray(gray, cfg)
    files = list((tmp_path / "c").rglob("*.npz"))
    assert len(files) == 1
    for f in (first, second):
        for k in ("xy", "size", "angle", "descriptors"):
            np.testing.assert_array_equal(getattr(f, k), getattr(fresh, k))
            assert getattr(f, k).dtype == getattr(fresh, k).dtype
        assert (f.width, f.height, f.threshold) == (fresh.width, fresh.height, fresh.threshold)
    # other settings, another ladder start or other pixels are other entries
    keys = {cache.cache_key(gray, cfg, None), cache.cache_key(gray, vt.FeatureConfig(), None),
            cache.cache_key(gray, cfg, 0.01), cache.cache_key(gray[:, ::-1].copy(), cfg, None)}
    assert len(keys) == 4
    files[0].write_bytes(b"damaged")  # a damaged entry is a miss, and is written anew
    again = vt.features.extract_gray(gray, cfg)
    np.testing.assert_array_equal(again.descriptors, fresh.descriptors)
    assert files[0].stat().st_size > 1000


def test_every_figure_names_its_source_and_the_docs_agree():
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    table = readme.split("| what | figure | how |")[1].split("\n\n")[0].splitlines()[2:]
    assert len(table) >= 10
    for row in table:
        cells = [c.strip() for c in row.strip("|").split(" | ")]
        assert len(cells) == 3 and cells[2], f"no source for: {row}"
    assert "~" not in "".join(table)
    suite = {(r["protocol"], r.get("system")): r
             for r in json.loads((root / "docs" / "benchmarks.json").read_text())}
    doc = (root / "docs" / "benchmarks.md").read_text()
    for protocol, key in (("ukb56+d", "ns_score"), ("corridor", "recall@1")):
        for system in ("vocabtree", "opencv-bow", "pycolmap"):
            figure = f"{suite[(protocol, system)][key]:.3f}"
            assert figure in readme and figure in doc, (protocol, system, figure)
    assert f"{suite[('ukb56+d', 'vocabtree')]['feat_ms']:.0f} ms" in readme
