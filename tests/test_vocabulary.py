"""Vocabulary training, determinism, depth rule, files."""

from __future__ import annotations

import gc
import json
import weakref

import numpy as np
import pytest
from conftest import run

import vocabtree as vt
from vocabtree import Error, FormatError, ParameterError, Vocabulary
from vocabtree.config import TreeConfig, default
from vocabtree.vocab.train import Reservoir


def blobs(seed=0, n=4000, d=32):
    rng = np.random.default_rng(seed)
    centres = rng.random((40, d)).astype(np.float32) * 100
    return (centres[rng.integers(0, 40, n)] + rng.normal(0, 2, (n, d))).astype(np.float32)


def test_same_seed_same_tree_bit_for_bit(tmp_path):
    x = blobs()
    a = Vocabulary.train([x[:2000], x[2000:]], branching=5, depth=3, seed=4, sample=3000)
    b = Vocabulary.train([x[:2000], x[2000:]], branching=5, depth=3, seed=4, sample=3000)
    c = Vocabulary.train([x[:2000], x[2000:]], branching=5, depth=3, seed=5, sample=3000)
    for name, arr in a.arrays().items():
        np.testing.assert_array_equal(arr, b.arrays()[name])
    assert not np.array_equal(a.centres, c.centres)
    a.save(tmp_path / "a.vtv")
    b.save(tmp_path / "b.vtv")
    assert (tmp_path / "a.vtv").read_bytes() == (tmp_path / "b.vtv").read_bytes()


def test_training_leaves_callers_descriptors_untouched():
    x = blobs()
    before = x.copy()
    Vocabulary.train([x], branching=4, depth=2, seed=0)
    np.testing.assert_array_equal(x, before)


def test_quantize_and_roundtrip(tmp_path):
    x = blobs()
    voc = Vocabulary.train([x], branching=6, depth=2, seed=0)
    assert voc.n_words <= 36 and voc.depth == 2
    words = voc.quantize(x[:500])
    assert words.dtype == np.int32 and words.min() >= 0 and words.max() < voc.n_words
    voc.save(tmp_path / "v.vtv")
    again = Vocabulary.load(tmp_path / "v.vtv")
    np.testing.assert_array_equal(again.quantize(x[:500]), words)
    assert again.feature == voc.feature and again.meta == voc.meta


def test_flat_kmeans_is_depth_one():
    voc = Vocabulary.train([blobs()], branching=20, depth=1, seed=0)
    assert voc.depth == 1 and voc.n_words == 20 and set(voc.level[1:]) == {1}


def test_binary_vocabulary_uses_hamming():
    rng = np.random.default_rng(0)
    proto = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    flips = (rng.random((3000, 32 * 8)) < 0.05).astype(np.uint8)
    x = proto[rng.integers(0, 30, 3000)] ^ np.packbits(flips, axis=1)
    voc = Vocabulary.train([x], feature="orb", branching=8, depth=2, seed=0)
    assert voc.binary and voc.centres.dtype == np.uint8
    # noisy copies of one prototype mostly land in the prototype's word
    pw = voc.quantize(proto)
    xs = x[:600]
    owner = np.argmin(np.unpackbits(xs[:, None] ^ proto[None], axis=2).sum(axis=2), axis=1)
    assert np.mean(voc.quantize(xs) == pw[owner]) > 0.9
    with pytest.raises(ParameterError):
        voc.quantize(x.astype(np.float32))


def test_default_depth_stops_at_single_descriptors():
    x = blobs(n=300)
    voc = Vocabulary.train([x], branching=4, seed=0)
    assert voc.depth == default(TreeConfig, "depth")
    assert voc.n_words <= len(np.unique(x, axis=0))  # no leaf without a training descriptor
    assert int(voc.level.max()) <= default(TreeConfig, "depth")


def test_terms_of_shallow_leaves_never_reach_the_root():
    # leaves at many levels: terms over more levels than a leaf has ancestors stay valid nodes
    voc = Vocabulary.train([blobs(n=300)], branching=4, depth=6, seed=0)
    words = np.arange(voc.n_words)
    for levels in range(1, 8):
        t = voc.terms(words, levels)
        assert t.min() >= 1 and t.max() < voc.n_nodes
        lowest = max(1, voc.depth - levels + 1)
        leaves = np.nonzero(voc.word_of >= 0)[0]
        inner = t[len(leaves):]
        assert np.all(voc.level[inner] >= lowest) and np.all(voc.word_of[inner] == -1)


def test_nodes_at_climbs_each_word_to_its_level():
    voc = Vocabulary.train([blobs(n=300)], branching=4, depth=6, seed=0)
    node_of = {int(w): n for n, w in enumerate(voc.word_of) if w >= 0}
    words = np.random.default_rng(1).integers(0, voc.n_words, 200)
    for up in range(0, 8):
        target = max(1, voc.depth - up)
        expected = []
        for w in words:
            n = node_of[int(w)]
            while voc.level[n] > target:
                n = voc.parent[n]
            expected.append(n)
        np.testing.assert_array_equal(voc.nodes_at(words, up), expected)
        np.testing.assert_array_equal(voc.nodes_at(words[:0], up), [])


def test_identical_rows_make_one_leaf():
    x = np.ones((100, 8), np.float32)
    voc = Vocabulary.train([x], branching=4, depth=3)
    assert voc.n_words == 1
    assert voc.quantize(x[:3]).tolist() == [0, 0, 0]


def test_reservoir_is_uniform_and_bounded():
    r = Reservoir(1000, np.random.default_rng(0))
    for start in range(0, 20000, 700):
        r.add(np.arange(start, min(start + 700, 20000), dtype=np.float32)[:, None])
    s = r.sample()[:, 0]
    assert len(s) == 1000 and len(np.unique(s)) == 1000
    assert 7000 < s.mean() < 13000  # uniform over 0..19999


def test_the_reservoir_knows_the_item_of_every_row_it_keeps():
    r = Reservoir(500, np.random.default_rng(1))
    for k in range(30):
        r.add(np.full((100, 1), k, np.float32), owner=k)
    assert r.filled == 500 and np.array_equal(r.owners[:500], r.sample()[:, 0].astype(np.int64))
    assert len(np.unique(r.owners)) > 20  # kept from across the stream


def test_a_vocabulary_is_freed_as_soon_as_it_is_dropped_with_its_embedding_and_codes(vocab, image_dir,
                                                                                     tmp_path):
    """No reference cycle keeps a vocabulary, or a database that loaded one, until the next full
    garbage collection: a service's writer loads the vocabulary at every upload, and the cycles
    through its Hamming embedding and match codes held tens of MB each until then."""
    gc.disable()
    try:
        voc = Vocabulary.load(vocab)
        assert voc.embedding is not None and voc.codes is not None
        words = np.arange(voc.n_words)
        assert np.array_equal(voc.codes.nodes(words), voc.nodes_at(words, 4))
        ref = weakref.ref(voc)
        del voc
        assert ref() is None
        with vt.Database.create(tmp_path / "db", vocab) as db:
            db.add(sorted(image_dir.glob("*.jpg"))[:2], show_progress=False)
            db.query(str(next(image_dir.glob("*.jpg"))))
            refs = weakref.ref(db), weakref.ref(db.vocabulary)
        del db
        assert all(r() is None for r in refs)
    finally:
        gc.enable()


def test_a_trained_vocabulary_carries_the_idf_of_its_training_images(tmp_path):
    """Each node weighs ln(N / N_t) over the N training images, N_t of which have a descriptor
    whose path passes through it: the idf a database of exactly those images scores with; kept
    in the file. One image gives no weights."""
    x = blobs(1, 600)
    items = [x[i * 50:(i + 1) * 50] for i in range(12)]
    voc = Vocabulary.train(items, branching=8, depth=3, seed=0)
    assert len(np.unique(voc.level[voc.word_of >= 0])) > 1  # paths of several lengths
    df = np.zeros(voc.n_nodes)
    for item in items:  # written out: every node on every descriptor's path, once an image
        seen = set()
        for w in voc.quantize(item):
            node = int(np.flatnonzero(voc.word_of == w)[0])
            while node > 0:
                seen.add(node)
                node = int(voc.parent[node])
        df[list(seen)] += 1
    np.testing.assert_allclose(voc.node_weight[1:], np.maximum(np.log(12 / np.maximum(df[1:], 1)), 1e-3),
                               rtol=1e-6)
    db = vt.Database.memory(voc)
    db.add_features([vt.features.Features(np.zeros((50, 2), np.float32), np.ones(50, np.float32),
                                          np.zeros(50, np.float32), item, 64, 64) for item in items],
                    [str(k) for k in range(12)])
    assert voc.idf is not None and voc.idf.dtype == np.float32
    np.testing.assert_allclose(voc.idf[1:], db.idf()[1:], rtol=1e-6)
    voc.save(tmp_path / "v.vtv")
    np.testing.assert_array_equal(Vocabulary.load(tmp_path / "v.vtv").idf, voc.idf)
    assert Vocabulary.train([x], branching=8, depth=3).idf is None


def test_bad_vocabulary_files(tmp_path):
    p = tmp_path / "v.vtv"
    Vocabulary.train([blobs()], branching=4, depth=2).save(p)
    data = p.read_bytes()
    (tmp_path / "short.vtv").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="short.vtv: file is truncated"):
        Vocabulary.load(tmp_path / "short.vtv")
    (tmp_path / "junk.vtv").write_bytes(b"hello world, not a vocabulary")
    with pytest.raises(FormatError, match="junk.vtv: not a vocabtree file"):
        Vocabulary.load(tmp_path / "junk.vtv")
    with pytest.raises(FormatError, match="missing.vtv: no such vocabulary"):
        Vocabulary.load(tmp_path / "missing.vtv")


def test_training_streams_a_generator_and_refuses_mixed_input():
    x = blobs()

    def batches():
        for a in range(0, len(x), 500):
            yield x[a : a + 500]

    streamed = Vocabulary.train(batches(), branching=4, depth=2, seed=1)
    listed = Vocabulary.train([x[a : a + 500] for a in range(0, len(x), 500)], branching=4, depth=2, seed=1)
    np.testing.assert_array_equal(streamed.centres, listed.centres)
    with pytest.raises(ParameterError, match="not both"):
        Vocabulary.train([x, "image.jpg"], branching=4, depth=2)


def test_training_errors_name_the_file_and_the_feature_to_give(tmp_path):
    with pytest.raises(Error, match=r"no descriptors to train on \(1 skipped; first: .*nope.jpg: file not "):
        Vocabulary.train([tmp_path / "nope.jpg"])
    binary = np.random.default_rng(0).integers(0, 256, (200, 32)).astype(np.uint8)
    with pytest.raises(ParameterError, match='binary descriptors train with feature="orb"'):
        Vocabulary.train(binary, branching=4, depth=2)
    assert Vocabulary.train(binary, branching=4, depth=2, feature="orb").feature.kind == "orb"
    with pytest.raises(ParameterError, match='float descriptors train with feature="sift"'):
        Vocabulary.train(blobs(), branching=4, depth=2, feature="orb")


@pytest.mark.parametrize("centres", ["float16", "uint8"])
def test_compact_centres_descend_as_their_reference(centres, tmp_path):
    """Rounded centres: the kernels (float queries against float16-widened or byte centres) give
    the reference descent's words, before and after a round trip through the file."""
    import reference

    x = np.clip(blobs(n=400) * 40 + 100, 0, 255).astype(np.float32)  # SIFT-like value range
    voc = Vocabulary.train([x], TreeConfig(branching=4, depth=3, centres=centres))
    voc.save(tmp_path / "v.vtv")
    again = Vocabulary.load(tmp_path / "v.vtv")
    assert again.info()["centres"] == centres and again.digest == voc.digest
    want = reference.descend(x, voc.centres.astype(np.float32), voc.first_child, voc.n_children, voc.word_of)
    np.testing.assert_array_equal(voc.quantize(x, beam=1), want)
    np.testing.assert_array_equal(again.quantize(x, beam=1), want)
    exact = (tmp_path / "v.vtv").stat().st_size
    Vocabulary.train([x], TreeConfig(branching=4, depth=3)).save(tmp_path / "e.vtv")
    assert exact < (tmp_path / "e.vtv").stat().st_size
    with pytest.raises(ParameterError, match="need SIFT"):
        Vocabulary.train([x], TreeConfig(depth=2, centres="uint8"), feature="rootsift")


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
