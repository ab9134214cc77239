"""numba kernels against their NumPy references, on random data."""

from __future__ import annotations

import numpy as np
import pytest
import reference

from vocabtree import Vocabulary, kernels
from vocabtree.index.postings import CHUNK
from vocabtree.kernels.distance import _hamming64
from vocabtree.vocab import kmeans, kmeans_segments


@pytest.mark.parametrize("binary", [False, True])
def test_kmeans_segments_match_reference(binary):
    rng = np.random.default_rng(1)
    if binary:
        x = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    else:
        x = rng.normal(size=(400, 24)).astype(np.float32)
    lo = np.array([0, 150, 300, 395])
    hi = np.array([150, 300, 395, 400])  # the last segment has fewer rows than k
    c, kc, labels = kmeans_segments(x, lo, hi, 8, rng=np.random.default_rng(5), max_iter=15)
    u = np.random.default_rng(5).random((4, 8))
    for s in range(4):
        rc, rl = reference.kmeans_one(x[lo[s] : hi[s]], 8, 15, 1e-4, u[s])
        assert kc[s] == len(rc)
        np.testing.assert_array_equal(labels[lo[s] : hi[s]], rl)
        np.testing.assert_allclose(c[s, : kc[s]], rc, rtol=1e-5, atol=1e-5)
    assert kc[3] == 5


def test_kmeans_duplicates_and_empty_clusters():
    x = np.repeat(np.eye(3, dtype=np.float32), 50, axis=0)  # 3 distinct points, 150 rows
    c, labels = kmeans(x, 10, seed=0)
    assert len(c) == 3  # no duplicate centres for fewer distinct points than k
    assert len(np.unique(c, axis=0)) == 3
    np.testing.assert_array_equal(np.bincount(labels), [50, 50, 50])
    # k-means++ never leaves a cluster empty on data with enough distinct points
    rng = np.random.default_rng(0)
    y = rng.normal(size=(300, 8)).astype(np.float32)
    c, labels = kmeans(y, 16, seed=3)
    assert len(c) == 16 and np.bincount(labels, minlength=16).min() > 0


def test_kmeans_leaves_input_untouched():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 16)).astype(np.float32)
    before = x.copy()
    kmeans(x, 10, seed=0)
    np.testing.assert_array_equal(x, before)


def _random_tree(width: int, seed: int):
    """3,000 random descriptors (width 0: float) and a 4x3 tree trained on them."""
    rng = np.random.default_rng(seed)
    if width:
        x = rng.integers(0, 256, (3000, width), dtype=np.uint8)
    else:
        x = rng.random((3000, 16), dtype=np.float32)
    kind = {0: "sift", 32: "orb", 61: "akaze"}[width]
    voc = Vocabulary.train([x], feature=kind, branching=4, depth=3, seed=0)
    return x, voc


@pytest.mark.parametrize("width", [0, 32, 61])  # float; 8-byte words (ORB); bytes (AKAZE)
def test_descend_matches_reference(width):
    x, voc = _random_tree(width, 2)
    q = x[:200]
    got = voc.quantize(q, beam=1)
    want = reference.descend(q, voc.centres, voc.first_child, voc.n_children, voc.word_of)
    np.testing.assert_array_equal(got, want)
    assert got.min() >= 0 and got.max() < voc.n_words


def test_build_csr_matches_reference():
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 50, 1000).astype(np.int64)
    ids = np.sort(rng.integers(0, 30, 1000)).astype(np.uint16)
    counts = rng.integers(1, 9, 1000).astype(np.uint8)
    got = kernels.build_csr(keys, ids, counts, 50)
    want = reference.build_csr(keys, ids, counts, 50)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
        assert g.dtype == w.dtype


def _chunked(rng, n_words, n_img, n, base):
    """Random postings in the chunked layout (several chunks) and their flat form."""
    words = rng.integers(0, n_words, n).astype(np.int32)
    images = np.sort(rng.integers(base, base + n_img, n))
    counts = rng.integers(1, 5, n).astype(np.uint8)
    rel = images - base
    keys = (rel // CHUNK) * n_words + words
    offsets, ids, cnt = kernels.build_csr(keys, (rel % CHUNK).astype(np.uint16), counts,
                                          (int(rel.max()) // CHUNK + 1) * n_words)
    return (offsets, ids, cnt), (words, images, counts)


def test_expand_and_norms_match_reference():
    rng = np.random.default_rng(4)
    n_words, base = 40, 1000
    (offsets, ids, cnt), _ = _chunked(rng, n_words, 3 * CHUNK, 5000, base)
    got = kernels.expand(offsets, ids, cnt, base, n_words, CHUNK)
    for g, w in zip(got, reference.expand(offsets, ids, cnt, base, n_words, CHUNK), strict=True):
        np.testing.assert_array_equal(g, w)
    words, images, counts = got
    factor = rng.random(n_words) + 0.5
    n1, n2 = np.zeros(base + 3 * CHUNK), np.zeros(base + 3 * CHUNK)
    kernels.accumulate_norms(offsets, ids, cnt, base, n_words, CHUNK, factor, True, n1, n2)
    v = factor[words] * counts
    np.testing.assert_allclose(n1, np.bincount(images, v, len(n1)))
    np.testing.assert_allclose(n2, np.bincount(images, v * v, len(n2)))


@pytest.mark.parametrize("kind", [0, 1, 2, 3, 4, 5])
@pytest.mark.parametrize("use_count", [True, False])
def test_dense_kernels_match_reference(kind, use_count):
    rng = np.random.default_rng(10 + kind)
    n_terms, span, first = 12, 5000, 300
    dense = (rng.integers(0, 4, (n_terms, span)) * (rng.random((n_terms, span)) < 0.4)).astype(np.uint8)
    words = np.sort(rng.choice(50, n_terms, replace=False)).astype(np.int32)
    got = kernels.expand_dense(words, dense, first)
    want = reference.expand_dense(words, dense, first)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    flat_w, flat_i, flat_c = got
    factor = rng.random(50) + 0.5
    n1, n2 = np.zeros(first + span), np.zeros(first + span)
    kernels.accumulate_norms_dense(words, dense, first, factor, use_count, n1, n2)
    v = factor[flat_w] * (flat_c if use_count else 1)
    np.testing.assert_allclose(n1, np.bincount(flat_i, v, len(n1)))
    np.testing.assert_allclose(n2, np.bincount(flat_i, v * v, len(n2)))
    rows = np.array([0, 3, 4, 11])
    qw = rng.random(4).astype(np.float32) + 0.01
    gw = rng.random(4).astype(np.float32) + 0.1
    scale = (rng.random(first + span) + 0.1).astype(np.float32) / 10
    # the same terms as postings: one range per term
    sel = [np.nonzero(dense[r])[0] for r in rows]
    ids = np.concatenate(sel).astype(np.int64)
    cnt = np.concatenate([dense[r][s] for r, s in zip(rows, sel, strict=True)])
    ends = np.cumsum([len(s) for s in sel])
    want = reference.vote(first + span, ends - [len(s) for s in sel], ends, np.full(4, first), qw, gw,
                          ids, cnt, scale, use_count, kind)
    for parts in (1, 2, 3):
        acc = np.zeros(first + span, np.float64)
        kernels.vote_dense(acc, rows, qw, gw, dense, first, scale, use_count, kind, parts)
        np.testing.assert_allclose(acc, want, rtol=2e-6, atol=2e-6)
    serial = np.zeros(first + span, np.float64)
    kernels.vote_dense_serial(serial, rows, qw, gw, dense, first, scale, use_count, kind)
    np.testing.assert_allclose(serial, want, rtol=2e-6, atol=2e-6)  # the same sums, one thread


@pytest.mark.parametrize("kind", [0, 1, 2, 3, 4, 5])
@pytest.mark.parametrize("use_count", [True, False])
def test_vote_matches_reference(kind, use_count):
    rng = np.random.default_rng(kind)
    n_words, base = 60, 7
    n_img = 2 * CHUNK + 5000  # three chunks
    (offsets, ids, cnt), _ = _chunked(rng, n_words, n_img, 20000, base)
    qwords = rng.choice(n_words, 25, replace=False)
    keys = (np.arange(3)[:, None] * n_words + qwords).ravel()
    firsts = np.repeat(base + CHUNK * np.arange(3), 25)
    qw = np.tile(rng.random(25).astype(np.float32) + 0.01, 3)
    gw = np.tile(rng.random(25).astype(np.float32) + 0.1, 3)
    scale = (rng.random(base + n_img) + 0.1).astype(np.float32) / 10
    want = reference.vote(base + n_img, offsets[keys], offsets[keys + 1], firsts, qw, gw, ids, cnt,
                          scale, use_count, kind)
    for parts in (1, 2, 3, 4):  # by whole chunks (3 chunks, 1 part), else by stretches of chunks
        acc = np.zeros(base + n_img, np.float64)
        kernels.vote(acc, offsets[keys], offsets[keys + 1], firsts, qw, gw, ids, cnt, scale,
                     use_count, kind, parts, CHUNK, 25)
        np.testing.assert_allclose(acc, want, rtol=2e-6, atol=2e-6)
    serial = np.zeros(base + n_img, np.float64)
    kernels.vote_serial(serial, offsets[keys], offsets[keys + 1], firsts, qw, gw, ids, cnt, scale,
                        use_count, kind)
    np.testing.assert_allclose(serial, want, rtol=2e-6, atol=2e-6)  # the same sums, one thread


@pytest.mark.parametrize("width", [0, 32, 61])  # float; 8-byte words (ORB); bytes (AKAZE)
def test_beam_descent_matches_reference(width):
    x, voc = _random_tree(width, 4)
    q = x[:150]
    greedy = reference.descend(q, voc.centres, voc.first_child, voc.n_children, voc.word_of)
    np.testing.assert_array_equal(voc.quantize(q, beam=1), greedy)  # beam 1 is greedy
    for beam in (2, 3, 5):
        want = reference.descend_beam(q, voc.centres, voc.first_child, voc.n_children, voc.word_of, beam)
        np.testing.assert_array_equal(voc.quantize(q, beam=beam), want)
    # a beam as wide as the tree finds the nearest leaf centre exactly
    leaves = np.nonzero(voc.word_of >= 0)[0]
    exact = voc.word_of[leaves[np.argmin(reference.distances(q, voc.centres[leaves]), axis=1)]]
    np.testing.assert_array_equal(voc.quantize(q, beam=len(leaves)), exact)


def test_hamming64_is_the_bit_count():
    rng = np.random.default_rng(9)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b[0] = 255 - a[0]  # every bit differs, top bits included
    a64, b64 = a.view(np.uint64), b.view(np.uint64)
    for i in range(50):
        want = int(np.unpackbits(a[i] ^ b[i]).sum())
        assert _hamming64(a64, i, b64, i) == want
    assert _hamming64(a64, 0, b64, 0) == 256


def test_distance_by_dtype_matches_reference():
    rng = np.random.default_rng(3)
    f = rng.random((3, 16)).astype(np.float32)
    b = rng.integers(0, 256, (3, 16), dtype=np.uint8)
    assert kernels.dist(f, 0, f, 1) == pytest.approx(reference.distances(f[:1], f[1:2])[0, 0], rel=1e-5)
    assert kernels.dist(b, 0, b, 2) == reference.distances(b[:1], b[2:3])[0, 0]
    assert kernels.dist(b.view(np.uint64), 0, b.view(np.uint64), 2) == kernels.dist(b, 0, b, 2)
    assert kernels.dist2(b, 0, b, 2) == kernels.dist(b, 0, b, 2) ** 2


def test_hamming_votes_and_twins_match_reference():
    rng = np.random.default_rng(14)
    n_nodes = 12
    weight = rng.random(n_nodes)
    by_distance = np.where(np.arange(65) <= 28, np.exp(-(np.arange(65.0) ** 2) / 16.0**2), 0.0)

    def side(n):  # few nodes, so that many pairs share one; bits near each other, so that h <= 28 occurs
        nodes = rng.integers(0, n_nodes, n).astype(np.int32)
        base = rng.integers(0, 2**63, dtype=np.uint64)
        flips = rng.integers(0, 2**63, n, dtype=np.uint64) & rng.integers(0, 2**63, n, dtype=np.uint64) \
            & rng.integers(0, 2**63, n, dtype=np.uint64)
        return nodes, base ^ flips

    qn, qb = side(60)
    order = np.argsort(qn, kind="stable")
    qstart = np.searchsorted(qn[order], np.arange(n_nodes + 1)).astype(np.int64)  # rows: the nodes
    images = [side(n) for n in (0, 1, 40, 75)]  # image features in any order
    offsets = np.concatenate([[0], np.cumsum([len(n) for n, _ in images])]).astype(np.int64)
    got = kernels.hamming_votes(qstart, qb[order], np.concatenate([n for n, _ in images]),
                                np.concatenate([b for _, b in images]), offsets, weight, by_distance)
    want = reference.hamming_votes(qn, qb, images, weight, 28, 16.0)
    assert want[2:].min() > 0  # pairs matched
    np.testing.assert_allclose(got, want, rtol=1e-12)
    twins = kernels.hamming_twins(qn[order], qb[order], by_distance)
    sn, sb = qn[order], qb[order]
    ones = np.ones(n_nodes)
    per_feature = [reference.hamming_votes(sn[i:i + 1], sb[i:i + 1], [(qn, qb)], ones, 28, 16.0)[0]
                   for i in range(len(qn))]
    np.testing.assert_allclose(twins, per_feature, rtol=1e-6)


def test_row_sums_are_numpys_weighted_bincount_bit_for_bit():
    rng = np.random.default_rng(15)
    weight = rng.random(30)
    sizes = np.array([0, 1, 57, 0, 300, 12])
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    rows = rng.integers(0, 30, offsets[-1]).astype(np.int64)
    values = rng.random(offsets[-1]).astype(np.float32)
    got = kernels.row_sums(weight, rows, values, offsets)
    want = reference.row_sums(weight, rows, values, sizes)
    assert got.dtype == np.float64 and np.array_equal(got, want)
    assert got[0] == 0 and got[3] == 0 and got[4] > 0


def test_project_is_the_matrix_product():
    rng = np.random.default_rng(21)
    x = rng.integers(0, 256, (300, 128)).astype(np.float32)
    m = rng.standard_normal((64, 128)).astype(np.float32)
    np.testing.assert_allclose(kernels.project(x, m), x.astype(np.float64) @ m.T.astype(np.float64),
                               rtol=1e-5, atol=1e-2)
    assert kernels.project(x[:0], m).shape == (0, 64)
