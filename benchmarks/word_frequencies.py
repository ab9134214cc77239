"""How skewed real vocabularies are: the document frequencies of the visual words of the databases
this project builds (a benchmark, not a test).

For each collection a default vocabulary (SIFT, 10 x 6 tree, seed 0) is trained on its images (or,
for ``held-out``, on ukb56+d's alone: a vocabulary meeting photos it was not trained on, as in a
large database) and the images are added; then for every word the number of images it occurs in
(its postings) is counted. Reported per collection: images, words used, distinct words per image,
and the share of all postings held by the top 0.1 / 1 / 10 % of the vocabulary's words — beside
the same figures of the Zipf(1) draws that ``benchmarks/scale.py`` uses. The rank-share curve of
the held-out collection (postings share against the rank as a fraction of the vocabulary,
log-spaced) is written to ``benchmarks/word_frequencies.json``, which ``scale.py --words
measured`` draws words from::

    python benchmarks/word_frequencies.py [--data ../shared/data] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from vocabtree import Database, FeatureConfig, TreeConfig, Vocabulary, list_images, runtime
from vocabtree.versions import versions

OUT = Path(__file__).with_name("word_frequencies.json")
#: Rank fractions of the curve written for scale.py (log-spaced, 1e-6 .. 1).
POINTS = 121


def collections(data: Path) -> dict[str, tuple[list[str], list[str]]]:
    """Name -> (training images, database images)."""
    ukb, dis = list_images([data / "ukbench56" / "images"]), list_images([data / "distractors"])
    land = list_images([data / "landmarks" / "images"])
    corridor = list_images([data / "corridor" / "ref"])
    others = list_images([data / "graf"]) + list_images([data / "opencv_pairs"])
    mix = land + ukb + dis + others
    return {"ukb56+d": (ukb + dis, ukb + dis), "landmarks+d": (land + ukb + dis, land + ukb + dis),
            "corridor": (corridor, corridor), "mix": (mix, mix),
            "held-out": (ukb + dis, land + corridor + others)}


def document_frequencies(train: list[str], images: list[str],
                         work: Path) -> tuple[np.ndarray, int, list[int]]:
    """df of every word (leaves), the vocabulary's size, and the distinct words of each image."""
    voc = Vocabulary.train(train, TreeConfig(seed=0), feature=FeatureConfig(), show_progress=False)
    with Database.create(work, voc) as db:
        db.add(images, show_progress=False)
        ids = [r["id"] for r in db.rows()]
        distinct = [np.unique(w) for w in db.words(ids)]
    df = np.bincount(np.concatenate(distinct), minlength=voc.n_words) if distinct else np.zeros(voc.n_words)
    return df, voc.n_words, [len(d) for d in distinct]


def shares(df: np.ndarray, n_words: int) -> dict[str, float]:
    """Share of all postings in the most frequent 0.1 / 1 / 10 % of ``n_words`` words."""
    top = np.sort(df)[::-1].astype(np.float64)
    total = top.sum()
    return {f"top_{p}%": round(float(top[: max(1, int(n_words * p / 100))].sum() / total), 4)
            for p in (0.1, 1, 10)}


def zipf_reference(n_words: int, draws: int, images: int, seed: int = 0) -> np.ndarray:
    """df of ``images`` images of ``draws`` Zipf(1) draws over ``n_words`` (scale.py's words)."""
    rng = np.random.default_rng(seed)
    ranks = 1.0 / np.arange(1, n_words + 1)
    cdf = np.cumsum(ranks) / ranks.sum()
    df = np.zeros(n_words, np.int64)
    for _ in range(images):
        df[np.unique(np.searchsorted(cdf, rng.random(draws), side="right").clip(0, n_words - 1))] += 1
    return df


def curve(dfs: list[tuple[np.ndarray, int]]) -> dict:
    """Postings share against rank fraction (the mean of the collections given)."""
    at = np.unique(np.r_[0.0, np.logspace(-6, 0, POINTS)])
    cums = []
    for df, n_words in dfs:
        top = np.sort(df)[::-1].astype(np.float64)
        cum = np.r_[0.0, np.cumsum(top)] / top.sum()  # cum[k]: share of the k most frequent
        cums.append(np.interp(at * n_words, np.arange(len(cum)), cum))
    share = np.maximum.accumulate(np.mean(cums, axis=0))
    return {"rank_fraction": at.round(9).tolist(), "cumulative_share": share.round(6).tolist()}


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows: dict[str, dict] = {}
    dfs: dict[str, tuple[np.ndarray, int]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (train, images) in collections(args.data).items():
            df, n_words, distinct = document_frequencies(train, images, Path(tmp) / name)
            dfs[name] = (df, n_words)
            rows[name] = {"images": len(distinct), "words": n_words, "words_used": int((df > 0).sum()),
                          "distinct_words_per_image": round(float(np.mean(distinct)), 1),
                          "postings": int(df.sum()), **shares(df, n_words)}
            print(f"{name}: {rows[name]}", file=sys.stderr)
    zipf = zipf_reference(1_000_000, 1000, 2000)
    rows["zipf(1), V=1M, 1000 draws"] = {"images": 2000, "words": 1_000_000,
                                         "distinct_words_per_image": round(float(zipf.sum() / 2000), 1),
                                         **shares(zipf, 1_000_000)}
    out = {"collections": rows, "curve": curve([dfs["held-out"]]), "versions": versions()}
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out) if args.json else json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
