"""COLMAP's vocabulary-tree retrieval (pycolmap) as a peer.

pycolmap's ``VisualIndex.query`` returns no results through the Python binding, so this goes the way
COLMAP's own matcher does: COLMAP SIFT into a ``pycolmap.Database``, a ``VisualIndex`` trained on the
database images' descriptors and written to disk, then ``VocabTreePairGenerator``, whose pairs come
ranked by score for each query image.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

NAME = "pycolmap"


def rank(database: list[str], queries: list[str], words: int = 10000, seed: int = 0) -> dict:
    import pycolmap

    pycolmap.logging.minloglevel = 2  # warnings and errors only
    images = list(dict.fromkeys(database + queries))
    with tempfile.TemporaryDirectory(prefix="vt-pycolmap-") as tmp:
        img_dir = Path(tmp) / "images"
        img_dir.mkdir()
        names = []
        for i, p in enumerate(images):
            name = f"{i:06d}{Path(p).suffix.lower()}"
            os.symlink(os.path.abspath(p), img_dir / name)
            names.append(name)
        db_path = Path(tmp) / "colmap.db"
        opts = pycolmap.FeatureExtractionOptions()
        opts.sift.max_num_features = 1000
        t = time.perf_counter()
        pycolmap.extract_features(db_path, img_dir, image_names=names,
                                  camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                  extraction_options=opts, device=pycolmap.Device.cpu)
        feat_ms = (time.perf_counter() - t) / len(images) * 1e3
        db = pycolmap.Database.open(db_path)
        id_of = {im.name: im.image_id for im in db.read_all_images()}
        path_of_id = {id_of[n]: p for n, p in zip(names, images, strict=True)}
        db_index = {p: i for i, p in enumerate(database)}
        # the same uint8 -> float conversion COLMAP applies when it indexes the database itself
        descs = [np.asarray(db.read_descriptors(id_of[names[images.index(p)]]).to_float().data)
                 for p in database]
        t = time.perf_counter()
        index = pycolmap.VisualIndex.create(128, 64)  # COLMAP's SIFT index: 64-bit Hamming embedding
        build = pycolmap.VisualIndex.BuildOptions()
        build.num_visual_words = words
        build.num_iterations = 25  # COLMAP's default of 100 x 3 rounds took minutes for 1e5 descriptors
        build.num_rounds = 1
        index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT,
                                                            np.concatenate(descs).astype(np.float32)))
        tree = Path(tmp) / "tree.bin"
        index.write(tree)
        train_s = time.perf_counter() - t
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = tree
        pairing.num_images = len(images)
        qids = [id_of[names[images.index(q)]] for q in queries]
        # one generator per query: a generator over several queries drops the pairs it already
        # emitted (a, b) when it reaches b, which would cut later queries' rankings short
        ranked: dict[int, list[int]] = {}
        t = time.perf_counter()
        for q in qids:
            pairs = pycolmap.VocabTreePairGenerator(pairing, db, [q]).all_pairs()
            others = [b if a == q else a for a, b in pairs]
            ranked[q] = [db_index[path_of_id[o]] for o in others if path_of_id[o] in db_index]
        query_ms = (time.perf_counter() - t) / len(queries) * 1e3
        db.close()
    rankings = []
    for q, qpath in zip(qids, queries, strict=True):
        r = list(dict.fromkeys(([db_index[qpath]] if qpath in db_index else []) + ranked[q]))
        rankings.append(r)
    return {"rankings": rankings, "top1": [None] * len(queries), "train_s": train_s, "add_ms": None,
            "query_ms": query_ms, "feat_ms": feat_ms,
            "settings": {"feature": "colmap-sift", "words": words,
                         "note": "query_ms includes re-indexing the database for every query"}}
