"""The compact keypoint store: match codes, quantised positions, and what still works without
the descriptors (verification, pairs, update-vocab by reading the images again)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from vocabtree import Database, Error, Vocabulary
from vocabtree.config import CODE_LEVELS, IndexConfig, PairsConfig, QueryConfig
from vocabtree.database.stored import XY_STEPS, quantised_xy, restored_xy
from vocabtree.io.pairs import pair_results

PAIRS = PairsConfig(top=1, query=QueryConfig(verify=True))


def reference_codes(voc: Vocabulary, descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """NumPy: the sign of each rotated coordinate against the matching node centre's, 64 a word."""
    c = voc.codes
    centres = voc.centres[voc.nodes_at(words, CODE_LEVELS)].astype(np.float64)
    above = descriptors.astype(np.float64) @ c.rotation.T.astype(np.float64) > centres @ c.rotation.T
    bits = (above.reshape(len(above), -1, 64) * (2 ** np.arange(64, dtype=np.float64))).astype(object)
    return np.array([[int(sum(int(b) for b in row)) for row in img] for img in bits], dtype=np.uint64)


def test_match_codes_are_the_signs_around_the_matching_node_centre(vocab):
    voc = Vocabulary.load(vocab)
    rng = np.random.default_rng(0)
    d = rng.integers(0, 120, (300, 128)).astype(np.float32)
    words = voc.quantize(d)
    codes = voc.codes.codes(d, words)
    assert codes.shape == (300, 2) and codes.dtype == np.uint64
    want = reference_codes(voc, d, words)
    # float32 against float64 products: a coordinate on its threshold may differ, nothing more
    differ = np.unpackbits((codes ^ want).view(np.uint8)).sum()
    assert differ <= 3
    assert voc.codes.codes(d[:0], words[:0]).shape == (0, 2)


def test_positions_survive_the_uint16_store_to_within_half_a_step():
    rng = np.random.default_rng(1)
    xy = np.c_[rng.uniform(-0.5, 4000 - 0.5, 500), rng.uniform(-0.5, 300 - 0.5, 500)].astype(np.float32)
    back = restored_xy(quantised_xy(xy, 4000, 300), 4000, 300)
    assert np.all(np.abs(back - xy) <= np.array([4000, 300]) / XY_STEPS / 2 + 1e-3)


def test_a_compact_store_keeps_40_bytes_a_sift_feature_and_verifies_like_a_full_one(vocab, image_dir,
                                                                                    tmp_path):
    imgs = sorted(str(p) for p in image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "c", vocab) as compact, \
            Database.create(tmp_path / "f", vocab, IndexConfig(keypoints="full")) as full:
        compact.add(imgs)
        full.add(imgs)
        kc, kf = compact.keypoints(0), full.keypoints(0)
        assert "desc" not in kc and kc["code"].dtype == np.uint64 and "desc" in kf
        arrays = compact.core.st.files.read(compact.catalogue.row(0).keypoints)
        assert sum(a.dtype.itemsize * (a.size // len(a)) for a in arrays.values()) == 40
        assert np.abs(kc["xy"] - kf["xy"]).max() < 640 / XY_STEPS
        for k in ("size", "angle", "words", "sig", "twins"):
            assert np.array_equal(kc[k], kf[k]), k
        for p in imgs:  # the two scenes' views find each other, verified, in both stores
            for db in (compact, full):
                hits = db.query(p, top=2, verify=True)
                assert hits[0].path == p and hits[0].verification.verified
                other = p.replace("_a.", "_b.") if "_a." in p else p.replace("_b.", "_a.")
                assert hits[1].path == other and hits[1].verification.verified
        pairs = {(a, b) for a, b, v in pair_results(compact, PAIRS) if v is not None and v.verified}
        assert len(pairs) == 4  # each scene's two views, from the stored codes alone


def test_update_vocab_of_a_compact_store_reads_the_images_again(vocab, image_dir, tmp_path):
    imgs = tmp_path / "imgs"
    shutil.copytree(image_dir, imgs)
    paths = sorted(str(p) for p in imgs.glob("*.jpg"))
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(paths)
        report = db.update_vocabulary(branching=6, depth=3, seed=1, show_progress=False)
        assert report["images"] == len(paths) and db.vocabulary.branching == 6
        assert "code" in db.keypoints(0)
        for p in paths:
            assert db.query(p, top=1, verify=True)[0].path == p
        with open(paths[3], "ab") as f:  # the image changed since it was added
            f.write(b"\0")
        with pytest.raises(Error, match=r"scene1_b\.jpg: changed since it was added"):
            db.update_vocabulary(seed=2, show_progress=False)


def test_a_candidate_verified_again_reuses_its_side_until_its_vocabulary_moves(vocab, image_dir, tmp_path,
                                                                               monkeypatch):
    import vocabtree.database.stored as stored

    paths = sorted(str(p) for p in image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(paths)
        first = db.query(paths[0], top=3, verify=True)
        again = db.query(paths[0], top=3, verify=True)  # from the kept sides: the same outcome
        for a, b in zip(first, again, strict=True):
            assert (a.id, a.verification.inliers) == (b.id, b.verification.inliers)
            assert np.array_equal(a.verification.matrix, b.verification.matrix)
        side = db.stored.sides([1])[0]
        assert db.stored.sides([1])[0] is side  # kept, with the node order verification sorted once
        caches = db.core.caches
        assert caches.side_bytes == sum(s.nbytes for s in caches.sides.values()) <= stored.SIDE_CACHE_BYTES
        monkeypatch.setattr(stored, "SIDE_CACHE_BYTES", side.nbytes + 1)  # room for about one
        db.stored.sides([2, 3])
        assert db.stored.sides([1])[0] is not side  # the least recently used are dropped
        assert caches.side_bytes == sum(s.nbytes for s in caches.sides.values())
        monkeypatch.setattr(stored, "SIDE_CACHE_BYTES", 64 * side.nbytes)
        kept = db.stored.sides([1])[0]
        db.update_vocabulary(branching=6, depth=3, seed=1, show_progress=False)
        moved = db.stored.sides([1])[0]
        assert moved is not kept
        assert np.array_equal(moved.nodes, db.vocabulary.codes.nodes(db.keypoints(1)["words"]))
        assert db.query(paths[1], top=1, verify=True)[0].path == paths[1]


def test_a_query_verified_again_with_the_same_features_is_not_rotated_again(vocab, image_dir, tmp_path,
                                                                            monkeypatch):
    from vocabtree import extract

    paths = sorted(str(p) for p in image_dir.glob("*.jpg"))
    with Database.create(tmp_path / "db", vocab) as db:
        db.add(paths)
        codes = type(db.vocabulary.codes)
        rotations = []
        rotated = codes.rotated
        monkeypatch.setattr(codes, "rotated", lambda self, d: rotations.append(len(d)) or rotated(self, d))
        f = extract(paths[0], db.vocabulary.feature)
        words = db.vocabulary.quantize(f.descriptors, db.config.beam)
        first = db.verify(f, words, [1])
        second = db.verify(f, words, [1, 2])  # as query expansion verifies what it lifts
        assert len(rotations) == 1
        assert first[1].inliers == second[1].inliers and first[1].verified
        db.verify(extract(paths[0], db.vocabulary.feature), words, [1])  # other features: rotated
        assert len(rotations) == 2
