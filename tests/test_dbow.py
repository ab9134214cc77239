"""DBoW2/DBoW3/ORB-SLAM vocabularies: the three file formats written by hand here, read back with
DBoW's word ids, BoW vectors and scores (against a transcription of DBoW's C++ in reference.py),
exported and re-imported unchanged; QuickLZ against itself and damaged input."""

from __future__ import annotations

import gzip
import struct

import numpy as np
import pytest
from conftest import one_line_error, run
from reference import dbow_bow, dbow_word

import vocabtree as vt
from vocabtree import Vocabulary
from vocabtree.errors import FormatError
from vocabtree.vocab import dbow, dbow_files, quicklz

RNG = np.random.default_rng(7)


def dbow_tree(k: int, L: int, d: int, binary: bool, rng: np.random.Generator, shuffle: bool = False):
    """A tree made as DBoW's HKmeansStep numbers it (children, then each child's subtree), some
    branches cut short, some siblings equal (ties), some words stopped (weight 0)."""
    ids, parents = [], []

    def step(pid: int, level: int) -> None:
        first = len(ids) + 1
        kids = list(range(first, first + k))
        ids.extend(kids)
        parents.extend([pid] * k)
        if level < L:
            for c in kids:
                if rng.random() < 0.75:
                    step(c, level + 1)

    step(0, 1)
    ids, parents = np.array(ids), np.array(parents)
    n = len(ids)
    desc = (rng.integers(0, 256, (n, d)).astype(np.uint8) if binary
            else rng.integers(0, 256, (n, d)).astype(np.float32) + rng.random((n, d), np.float32))
    desc[1] = desc[0]  # two equal siblings of the root: the first must win
    leaf = ~np.isin(ids, parents)
    weight = np.where(leaf, rng.uniform(0.1, 5.0, n), 0.0)
    weight[np.flatnonzero(leaf)[:3]] = 0.0  # stopped words
    order = rng.permutation(n) if shuffle else np.arange(n)  # YAML/binary: any order of records
    nodes = dbow_files.Nodes(k, L, 0, 0, ids[order], parents[order], weight[order], desc[order], ids[leaf])
    return nodes


def as_dbow(nodes: dbow_files.Nodes) -> dict:
    """The tree as DBoW's C++ holds it after loading: ordered children lists in file order."""
    children: dict[int, list[int]] = {}
    for i, p in zip(nodes.ids.tolist(), nodes.parents.tolist(), strict=True):
        children.setdefault(p, []).append(i)
    return {"children": children, "descriptor": dict(zip(nodes.ids.tolist(), nodes.descriptors, strict=True)),
            "weight": dict(zip(nodes.ids.tolist(), nodes.weights.tolist(), strict=True)),
            "word_id": {int(node): w for w, node in enumerate(nodes.words.tolist())},
            "word_node": nodes.words.tolist()}


def write_yaml(nodes: dbow_files.Nodes, path, dbow3_strings: bool) -> None:
    """YAML as OpenCV's FileStorage writes DBoW's ``save``."""
    def descriptor(row):
        values = " ".join(str(int(v)) if row.dtype == np.uint8 else repr(float(v)) for v in row)
        if dbow3_strings:
            return f"dbw3 {0 if row.dtype == np.uint8 else 5} {len(row)} {values} "
        return values
    lines = ["%YAML:1.0", "---", "vocabulary:", f"   k: {nodes.k}", f"   L: {nodes.L}",
             f"   scoringType: {nodes.scoring}", f"   weightingType: {nodes.weighting}", "   nodes:"]
    for i, p, w, row in zip(nodes.ids, nodes.parents, nodes.weights, nodes.descriptors, strict=True):
        lines.append(f'      - {{ nodeId:{i}, parentId:{p}, weight:{float(w)!r},\n'
                     f'          descriptor:"{descriptor(row)}" }}')
    lines.append("   words:")
    lines += [f"      - {{ wordId:{w}, nodeId:{n} }}" for w, n in enumerate(nodes.words)]
    text = "\n".join(lines) + "\n"
    if str(path).endswith(".gz"):
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)


def write_orbslam(nodes: dbow_files.Nodes, path) -> None:
    """ORB-SLAM2's saveToTextFile: ids are line numbers, so nodes in id order."""
    leaf = set(nodes.words.tolist())
    lines = [f"{nodes.k} {nodes.L}  {nodes.scoring} {nodes.weighting}"]
    for i in np.argsort(nodes.ids):
        row = " ".join(str(int(v)) for v in nodes.descriptors[i])
        lines.append(f"{nodes.parents[i]} {int(nodes.ids[i] in leaf)} {row}  {nodes.weights[i]:.6g}")
    path.write_text("\n".join(lines) + "\n")


def write_dbow3(nodes: dbow_files.Nodes, path, compressed: bool) -> None:
    """DBoW3's toStream, field by field."""
    d = nodes.descriptors
    body = [struct.pack("<4i", nodes.k, nodes.L, nodes.scoring, nodes.weighting)]
    for i, p, w, row in zip(nodes.ids, nodes.parents, nodes.weights, d, strict=True):
        body.append(struct.pack("<IId3i", i, p, w, d.shape[1], 1, 0 if d.dtype == np.uint8 else 5))
        body.append(row.tobytes())
    body.append(struct.pack("<I", len(nodes.words)))
    body += [struct.pack("<II", w, n) for w, n in enumerate(nodes.words)]
    payload = b"".join(body)
    if compressed:
        chunks = [quicklz.compress(payload[i:i + 10000]) for i in range(0, len(payload), 10000)]
        payload = struct.pack("<I", len(chunks)) + b"".join(chunks)
    path.write_bytes(struct.pack("<Q?I", 88877711233, compressed, len(nodes.ids) + 1) + payload)


def queries(nodes: dbow_files.Nodes, n: int, rng) -> np.ndarray:
    d = nodes.descriptors
    near = d[rng.integers(0, len(d), n)].astype(np.int64 if d.dtype == np.uint8 else np.float32)
    if d.dtype == np.uint8:
        flips = rng.integers(0, 256, near.shape) * (rng.random(near.shape) < 0.1)
        return (near ^ flips).astype(np.uint8)
    return (near + rng.normal(0, 8, near.shape)).astype(np.float32)


FORMATS = ["orbslam.txt", "dbow2.yml", "dbow3.yml.gz", "plain.dbow3", "packed.dbow3"]


def write(nodes, path):
    name = path.name
    if name.endswith(".txt"):
        write_orbslam(nodes, path)
    elif ".yml" in name:
        write_yaml(nodes, path, dbow3_strings=name.startswith("dbow3"))
    else:
        write_dbow3(nodes, path, compressed=name.startswith("packed"))


#: (binary, format) pairs that exist: ORB-SLAM's text holds binary descriptors, and DBoW2's YAML
#: strings are bytes (floats come with DBoW3's strings).
KINDS_AND_FORMATS = [pytest.param(b, f, id=f"{'orb' if b else 'sift'}-{f}") for b in (True, False)
                     for f in FORMATS if b or f not in ("orbslam.txt", "dbow2.yml")]


@pytest.mark.parametrize("binary, fmt", KINDS_AND_FORMATS)
def test_imported_trees_quantise_transform_and_score_as_dbow(tmp_path, fmt, binary):
    rng = np.random.default_rng(1)
    nodes = dbow_tree(4, 3, 32 if binary else 128, binary, rng, shuffle=not fmt.endswith(".txt"))
    if fmt.endswith(".txt"):
        nodes.weights = np.array([float(f"{w:.6g}") for w in nodes.weights])
    path = tmp_path / fmt
    write(nodes, path)
    voc = Vocabulary.load(path)
    assert voc.feature.kind == ("orb" if binary else "sift") and voc.n_words == len(nodes.words)
    ref = as_dbow(nodes)
    x = queries(nodes, 400, rng)
    assert voc.quantize(x, beam=1).tolist() == [dbow_word(ref, row) for row in x]
    for weighting in range(4):
        for scoring in range(6):
            voc.meta["dbow"].update(weighting=weighting, scoring=scoring)
            a, b = voc.transform(x[:200]), voc.transform(x[200:])
            ra, rb = dbow_bow(ref, x[:200], weighting, scoring), dbow_bow(ref, x[200:], weighting, scoring)
            assert list(a) == list(ra)
            assert np.allclose(list(a.values()), list(ra.values()), rtol=0, atol=1e-12)
            assert voc.score(a, b) == pytest.approx(_score(ra, rb, scoring), abs=1e-12)


def test_an_imported_tree_scores_with_its_leaf_weights_and_their_least_above_them(tmp_path):
    """A DBoW file weighs words only: as idf, each inner node takes the least weight of its
    children (it is at least as common as the most common of them), a stopped word (0) included."""
    nodes = dbow_tree(4, 3, 32, True, np.random.default_rng(2))
    write(nodes, tmp_path / "v.dbow3")
    voc = Vocabulary.load(tmp_path / "v.dbow3")
    idf = voc.idf
    leaves = voc.word_of >= 0
    np.testing.assert_allclose(idf[leaves], voc.node_weight[leaves], rtol=1e-6)
    for node in np.flatnonzero(~leaves)[1:]:  # written out, node by node
        def least(t):
            kids = np.flatnonzero(voc.parent == t)
            return voc.node_weight[t] if not len(kids) else min(least(c) for c in kids)
        assert idf[node] == pytest.approx(least(node), rel=1e-6)
    assert idf[0] == 0


def _score(a, b, scoring):
    """DBoW's six scores, written out from ScoringObject.cpp."""
    import math
    common = [w for w in a if w in b]
    if scoring == 0:
        return -sum(abs(a[w] - b[w]) - abs(a[w]) - abs(b[w]) for w in common) / 2
    if scoring == 1:
        s = sum(a[w] * b[w] for w in common)
        return 1.0 if s >= 1 else 1 - math.sqrt(1 - s)
    if scoring == 2:
        return 2 * sum(a[w] * b[w] / (a[w] + b[w]) for w in common if a[w] + b[w])
    if scoring == 3:
        eps = math.log(np.finfo(float).eps)
        return sum(v * math.log(v / b[w]) if w in b else v * (math.log(v) - eps) for w, v in a.items() if v)
    if scoring == 4:
        return sum(math.sqrt(a[w] * b[w]) for w in common)
    return sum(a[w] * b[w] for w in common)


@pytest.mark.parametrize("binary", [True, False], ids=["orb", "sift"])
def test_export_and_import_again_is_the_same_tree(tmp_path, binary):
    rng = np.random.default_rng(2)
    nodes = dbow_tree(3, 4, 32 if binary else 128, binary, rng)
    write_dbow3(nodes, tmp_path / "in.dbow3", compressed=True)
    run("import-vocab", str(tmp_path / "in.dbow3"), "-o", str(tmp_path / "v.vtv"))
    voc = Vocabulary.load(tmp_path / "v.vtv")
    outs = ["out.dbow3", "out.txt"] if binary else ["out.dbow3"]
    for out in outs:
        run("export-vocab", str(tmp_path / "v.vtv"), "-o", str(tmp_path / out))
        again = Vocabulary.load(tmp_path / out)
        assert again.digest == voc.digest, out
    run("export-vocab", str(tmp_path / "v.vtv"), "-o", str(tmp_path / "raw.dbow3"), "--no-compress")
    assert Vocabulary.load(tmp_path / "raw.dbow3").digest == voc.digest
    assert (tmp_path / "raw.dbow3").read_bytes()[8] == 0 and (tmp_path / "out.dbow3").read_bytes()[8] == 1


def test_a_vocabtree_tree_exports_with_a_database_idf(tmp_path):
    rng = np.random.default_rng(3)
    x = rng.integers(0, 256, (3000, 32)).astype(np.uint8)
    voc = Vocabulary.train([x], feature="orb", branching=4, depth=3, show_progress=False)
    voc.save(tmp_path / "v.vtv")
    r = run("export-vocab", str(tmp_path / "v.vtv"), "-o", str(tmp_path / "o.txt"), ok=False)
    assert r.returncode != 0 and "no word weights" in r.stderr and "Traceback" not in r.stderr
    from vocabtree import Database
    from vocabtree.features import Features
    with Database.create(tmp_path / "db", tmp_path / "v.vtv") as db:
        feats = [Features(xy=np.zeros((300, 2), np.float32), size=np.ones(300, np.float32),
                          angle=np.zeros(300, np.float32), descriptors=x[i * 300:(i + 1) * 300], width=64,
                          height=64) for i in range(10)]
        db.add_features(feats, [f"im{i}" for i in range(10)])
        idf = db.idf()
    run("export-vocab", str(tmp_path / "v.vtv"), "-o", str(tmp_path / "o.txt"),
        "--database", str(tmp_path / "db"))
    back = Vocabulary.load(tmp_path / "o.txt")
    assert back.quantize(x).tolist() == voc.quantize(x).tolist()
    leaves = np.flatnonzero(voc.word_of >= 0)
    assert np.allclose(back.node_weight[back.word_of >= 0][np.argsort(back.word_of[back.word_of >= 0])],
                       idf[leaves][np.argsort(voc.word_of[leaves])].astype(np.float64))


def test_damaged_and_foreign_files_are_one_line_errors(tmp_path):
    nodes = dbow_tree(3, 2, 32, True, np.random.default_rng(4))
    write_dbow3(nodes, tmp_path / "v.dbow3", compressed=True)
    data = (tmp_path / "v.dbow3").read_bytes()
    write_yaml(nodes, tmp_path / "v.yml", dbow3_strings=False)
    yml = (tmp_path / "v.yml").read_bytes()
    cases = {"cut.dbow3": data[:40], "cut.yml": yml[:len(yml) // 2],
             "cut.yml.gz": gzip.compress(yml[:len(yml) // 2]), "torn.yml.gz": gzip.compress(yml)[:200],
             "junk.txt": b"10 6 0 0\n1 2 3\n",
             "badhead.txt": b"10 6 9 0\n0 1 5 0\n", "orphan.txt": b"3 2 0 0\n5 1 " + b"1 " * 32 + b" 0.5\n",
             "empty.yml": b"%YAML:1.0\n---\nfoo: 1\n"}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(FormatError) as e:
            Vocabulary.load(tmp_path / name)
        assert str(tmp_path / name) in str(e.value) and "\n" not in str(e.value), name
        r = run("import-vocab", str(tmp_path / name), "-o", str(tmp_path / "o.vtv"), ok=False)
        assert r.returncode == 1 and r.stderr.count("\n") == 1 and name in r.stderr
    assert not (tmp_path / "o.vtv").exists()


def test_quicklz_round_trips_and_refuses_damage():
    rng = np.random.default_rng(5)
    samples = [b"x", b"ab" * 5, bytes(rng.integers(0, 256, 9999, dtype=np.uint8)),  # incompressible
               bytes(rng.integers(0, 3, 10000, dtype=np.uint8)), b"\0" * 10000,
               (b"the tree of words " * 700)[:10000], bytes(range(256)) * 39]
    for data in samples:
        chunk = quicklz.compress(data)
        assert quicklz.decompress(chunk) == data
        assert quicklz.chunk_sizes(chunk[:9])[1:] == (len(chunk), len(data))
    assert len(quicklz.compress(b"\0" * 10000)) < 200
    chunk = bytearray(quicklz.compress(samples[3]))
    chunk[20] ^= 0xFF
    chunk[40:60] = b"\xff" * 20
    with pytest.raises(FormatError):
        quicklz.decompress(bytes(chunk[:len(chunk) // 2]))
    assert dbow.feature_kind(np.zeros((1, 61), np.uint8)) == "akaze"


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
