"""Postings segments: the chunked 3-byte layout holds exactly the postings it was given."""

from __future__ import annotations

import numpy as np
import pytest
import reference

from vocabtree.index import InvertedFile, Segment, bag_of_words
from vocabtree.index.postings import CHUNK, DENSE_SHARE, NARROW_MAX


def _flat(seg: Segment, n_words: int) -> tuple[np.ndarray, ...]:
    """A segment's postings sorted by (word, image)."""
    words, images, counts = seg.postings(n_words)
    order = np.lexsort((images, words))
    return words[order], images[order], counts[order]


def _postings(rng, n_words, n, hi, wide_every=0):
    words = rng.integers(0, n_words, n).astype(np.int32)
    images = rng.integers(0, hi, n)
    key = np.unique(words.astype(np.int64) * hi + images)  # one posting per (word, image)
    words, images = (key // hi).astype(np.int32), key % hi
    counts = rng.integers(1, 9, len(key)).astype(np.uint32)
    if wide_every:
        extra = NARROW_MAX + rng.integers(0, 5000, len(counts[::wide_every]))
        counts[::wide_every] += extra.astype(np.uint32)
    return words, images, counts


def test_layout_round_trips_across_chunks_and_wide_counts():
    rng = np.random.default_rng(0)
    n_words = 30
    words, images, counts = _postings(rng, n_words, 4000, 3 * CHUNK + 17, wide_every=97)
    seg = Segment.from_postings(words, images, counts, n_words)
    assert seg.ids.dtype == np.uint16 and seg.counts.dtype == np.uint8
    assert seg.wide is not None and seg.wide.counts.dtype == np.uint32
    assert seg.n_chunks(n_words) == (images.max() - images.min()) // CHUNK + 1 >= 3
    assert seg.n_postings == len(words)
    for got, want in zip(_flat(seg, n_words), (words, images, counts), strict=True):
        np.testing.assert_array_equal(got, want)
    back = Segment.from_arrays(seg.arrays(), n_words)
    for got, want in zip(_flat(back, n_words), (words, images, counts), strict=True):
        np.testing.assert_array_equal(got, want)


def test_frequent_terms_are_stored_dense():
    rng = np.random.default_rng(5)
    n_words, n_img = 40, 3000
    words, images, counts = _postings(rng, n_words, 9000, n_img, wide_every=211)
    # word 7 in every image, word 8 in one image of DENSE_SHARE - 1 (not quite dense)
    extra = [(7, np.arange(n_img)), (8, np.arange(0, n_img, DENSE_SHARE + 1))]
    keep = ~np.isin(words, [7, 8])
    words, images, counts = words[keep], images[keep], counts[keep]
    for w, ims in extra:
        words = np.concatenate([words, np.full(len(ims), w, np.int32)])
        images = np.concatenate([images, ims])
        counts = np.concatenate([counts, rng.integers(1, 9, len(ims)).astype(np.uint32)])
    order = np.lexsort((images, words))
    words, images, counts = words[order], images[order], counts[order]
    seg = Segment.from_postings(words, images, counts, n_words)
    assert 7 in seg.dense_words and 8 not in seg.dense_words
    assert seg.n_postings == len(words)
    for got, want in zip(_flat(Segment.from_arrays(seg.arrays(), n_words), n_words),
                         (words, images, counts), strict=True):
        np.testing.assert_array_equal(got, want)
    rows, hit = seg.dense_rows(np.array([3, 7, 8, 39], np.int32))
    assert [int(seg.dense_words[r]) for r in rows] == [7] and hit.tolist() == [1]


def test_earlier_layout_is_converted_on_reading():
    rng = np.random.default_rng(1)
    n_words = 25
    words, images, counts = _postings(rng, n_words, 500, 200)
    order = np.lexsort((images, words))
    legacy = {"offsets": np.concatenate([[0], np.cumsum(np.bincount(words, minlength=n_words))]),
              "ids": images[order].astype(np.int32), "counts": counts[order].astype(np.uint16)}
    seg = Segment.from_arrays(legacy, n_words)
    for got, want in zip(_flat(seg, n_words), (words[order], images[order], counts[order]),
                         strict=True):
        np.testing.assert_array_equal(got, want)


def test_merge_keeps_live_postings_and_scores():
    rng = np.random.default_rng(2)
    n_words = 50
    bows = []
    for i in range(60):
        w = rng.integers(0, n_words, 40)
        if i % 7 == 0:
            w = np.concatenate([w, np.full(NARROW_MAX + 3 * i, 5)])  # a count the narrow block cannot hold
        bows.append(bag_of_words(w))
    inv = InvertedFile(n_words)
    for a in range(0, 60, 15):
        inv.add(bows[a:a + 15])
    inv.remove(np.array([3, 14, 15, 40]), [bows[i] for i in (3, 14, 15, 40)])
    inv.refresh()
    before = [inv.scores(*bows[q]) for q in (0, 7, 21)]
    assert inv.maybe_compact(force=True) == 0 and len(inv.segments) == 1
    inv.refresh()
    seg = inv.segments[0]
    assert seg.wide is not None
    alive = [i for i in range(60) if i not in (3, 14, 15, 40)]
    assert seg.n_postings == sum(len(bows[i][0]) for i in alive)
    for q, want in zip((0, 7, 21), before, strict=True):
        np.testing.assert_allclose(inv.scores(*bows[q]), want, rtol=1e-6)


def test_an_index_grown_one_image_at_a_time_merges_in_tiers():
    """A loop detector's index: one image a segment. The tiered merge keeps at most
    MAX_SEGMENTS + 1 segments, merges each posting about log2(n) times (a merge of everything
    every few images was n / MAX_SEGMENTS times), and scores as one merged segment does."""
    from vocabtree.index import MAX_SEGMENTS

    rng = np.random.default_rng(4)
    n_words, n = 300, 400
    bows = [bag_of_words(rng.integers(0, n_words, 60)) for _ in range(n)]
    inv, merged = InvertedFile(n_words), 0
    for b in bows:
        inv.add([b])
        k = inv.maybe_compact()
        if k is not None:
            merged += inv.segments[k].n_postings
        assert len(inv.segments) <= MAX_SEGMENTS
    inv.remove(np.array([7, 100]), [bows[7], bows[100]])
    inv.refresh()
    total = sum(s.n_postings for s in inv.segments)
    assert merged <= total * (np.log2(n) + 1)
    sizes = [s.n_postings for s in inv.segments]
    assert all(sizes[i] >= sum(sizes[i + 1:]) for i in range(len(sizes) - MAX_SEGMENTS))
    tiered = [inv.scores(*bows[q]) for q in (0, 50, 399)]
    inv.maybe_compact(force=True)
    inv.refresh()
    for a, q in zip(tiered, (0, 50, 399), strict=True):
        np.testing.assert_allclose(a, inv.scores(*bows[q]), rtol=1e-6)


def test_bytes_per_posting_is_about_three():
    rng = np.random.default_rng(3)
    n_words = 1000
    words, images, counts = _postings(rng, n_words, 200_000, 20_000)
    seg = Segment.from_postings(words, images, counts, n_words)
    size = sum(a.nbytes for a in seg.arrays().values())
    assert size / len(words) < 3.1


@pytest.mark.parametrize("removed", [True, False])
@pytest.mark.parametrize("chunks", [1, 2, 5])
def test_the_streamed_merge_is_the_merge_array_for_array(monkeypatch, chunks, removed):
    """Segments of odd sizes over many (here 16-id) chunks, removed images (or none: then each
    segment is counted off its layout and its dense rows copied whole), counts above 255 and
    words frequent enough to be dense: the bounded-memory merge writes what the whole-index
    merge writes."""
    from vocabtree.index import merge, postings

    monkeypatch.setattr(postings, "CHUNK", 16)
    monkeypatch.setattr(merge, "CHUNK", 16)
    rng = np.random.default_rng(5)
    n_words = 40
    bows = []
    for i in range(150):
        w = np.concatenate([rng.integers(0, n_words, 12), [7, 7]])  # word 7 in every image: dense
        if i % 11 == 0:
            w = np.concatenate([w, np.full(NARROW_MAX + i, 3)])
        bows.append(bag_of_words(w))
    bows[0] = (np.zeros(0, np.int32), np.zeros(0, np.uint16))  # an image without features first
    segments, start = [], 0
    for size in (5, 23, 1, 40, 33, 48):
        segments.append(Segment.build(bows[start:start + size], start, n_words))
        start += size
    alive = np.ones(start, bool)
    if removed:
        alive[[1, 2, 30, 31, 32, 77, start - 1]] = False
    want = reference.merge(segments, alive, n_words).arrays()
    made: dict[str, np.ndarray] = {}

    def allocate(name, dtype, shape):
        made[name] = np.zeros(shape, dtype)
        return made[name]

    got = merge.merge_streamed(segments, alive, n_words, allocate, chunks=chunks).arrays()
    assert sorted(got) == sorted(want) and {"dense", "wide_ids"} <= set(got)
    for name in want:
        assert got[name].dtype == want[name].dtype, name
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert set(made) <= set(got) | {"wide_offsets", "wide_ids", "wide_counts"}
