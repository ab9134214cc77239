"""Scale benchmark of the inverted file (a benchmark, not a test).

Builds a synthetic index through the real index code (word ids drawn Zipf(s=1) over V words, W
per image), writes it in the database's on-disk format, reopens it memory-mapped, and times
queries (exact scoring, top 10, no feature extraction) against a plain ``scipy.sparse``
product over the same postings::

    python benchmarks/scale.py --images 100000 --words-per-image 1000 --vocabulary 1000000 \
        --queries 200 --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vocabtree.index import InvertedFile, Segment, bag_of_words, top_k
from vocabtree.index.scores import SCORES
from vocabtree.storage import container
from vocabtree.storage.store import ARRAY_MAGIC


def zipf_words(rng: np.random.Generator, cdf: np.ndarray, perm: np.ndarray, n: int) -> np.ndarray:
    """``n`` word ids with P(rank k) proportional to 1/k, ranks mapped to ids by ``perm``."""
    return perm[np.searchsorted(cdf, rng.random(n), side="right").clip(0, len(cdf) - 1)]


def build(args, rng, cdf, perm) -> tuple[InvertedFile, float]:
    t0 = time.perf_counter()
    inv = InvertedFile(args.vocabulary)
    batch = max(1, args.images // 10)
    for start in range(0, args.images, batch):
        n = min(batch, args.images - start)
        draws = zipf_words(rng, cdf, perm, n * args.words_per_image).reshape(n, -1)
        inv.add([bag_of_words(row) for row in draws])
        print(f"  built {start + n}/{args.images} images", file=sys.stderr)
    inv.maybe_compact(force=True)
    inv.refresh()
    return inv, time.perf_counter() - t0


def save(inv: InvertedFile, root: Path) -> tuple[list[Path], Path]:
    segs = []
    for i, s in enumerate(inv.segments):
        p = root / f"seg-{i}.vta"
        container.write(p, ARRAY_MAGIC, s.arrays(), {})
        segs.append(p)
    state = root / "state.vta"
    container.write(state, ARRAY_MAGIC, inv.state_arrays(), {})
    return segs, state


def reopen(n_words: int, segs: list[Path], state: Path) -> InvertedFile:
    segments = [Segment.from_arrays(container.read(p, ARRAY_MAGIC)[1], n_words) for p in segs]
    a = container.read(state, ARRAY_MAGIC)[1]
    return InvertedFile(n_words, "tf-idf", segments, a["n_features"], a["alive"], a["df"],
                        norms=(a["norm1"], a["norm2"]))


def time_queries(fns: dict, queries) -> dict[str, float]:
    """Median milliseconds per query of each function; each query runs through all of them in
    turn, so a busy spell of the (shared) machine weighs on every method alike."""
    for fn in fns.values():
        fn(queries[0])  # warm-up (JIT, page cache)
    ts: dict[str, list[float]] = {name: [] for name in fns}
    for q in queries:
        for name, fn in fns.items():
            t = time.perf_counter()
            fn(q)
            ts[name].append(time.perf_counter() - t)
    return {name: statistics.median(v) * 1e3 for name, v in ts.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=100_000)
    p.add_argument("--words-per-image", type=int, default=1000)
    p.add_argument("--vocabulary", type=int, default=1_000_000)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--stop-words", type=int, default=None,
                   help="most frequent words ignored for query_ms_median_stoplist (default V/100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    stop = args.stop_words if args.stop_words is not None else args.vocabulary // 100
    rng = np.random.default_rng(args.seed)
    ranks = 1.0 / np.arange(1, args.vocabulary + 1)
    cdf = np.cumsum(ranks) / ranks.sum()
    perm = rng.permutation(args.vocabulary).astype(np.int32)

    inv, build_s = build(args, rng, cdf, perm)
    n_post = inv.n_postings
    with tempfile.TemporaryDirectory() as tmp:
        segs, state = save(inv, Path(tmp))
        seg_bytes = sum(s.stat().st_size for s in segs)
        del inv
        t = time.perf_counter()
        inv = reopen(args.vocabulary, segs, state)
        open_s = time.perf_counter() - t

        queries = [bag_of_words(zipf_words(rng, cdf, perm, args.words_per_image))
                   for _ in range(args.queries)]
        touched = statistics.median(
            float(sum((e - b).sum() for s in inv.segments for blk in s.blocks()
                      for b, e, _, _ in [blk.ranges(q[0], args.vocabulary)]))
            for q in queries[:20]
        )

        # the same postings and weights as a plain scipy.sparse (V x N) CSR matrix
        import scipy.sparse as sp

        flat = [b.expand(args.vocabulary) for s in inv.segments for b in s.blocks()]
        words, ids, counts = (np.concatenate([f[i] for f in flat]) for i in range(3))
        del flat
        data = counts.astype(np.float32) * inv.g[words] * inv.scale("dot")[ids]
        mat = sp.csr_matrix((data, (words, ids)), shape=(args.vocabulary, inv.n_slots))
        del words, ids, counts, data

        def scipy_query(q):
            w, c = q
            qv = sp.csr_matrix((SCORES["dot"].query_weights(c, inv.g[w], True),
                                w, [0, len(w)]), shape=(1, args.vocabulary))
            return top_k((qv @ mat).toarray()[0], 10)

        ms = time_queries({
            "exact": lambda q: top_k(inv.scores(*q), 10),
            "stoplist": lambda q: top_k(inv.scores(*q, stop_words=stop), 10),
            "scipy": scipy_query,
        }, queries)
        exact, stopped, scipy_ms = ms["exact"], ms["stoplist"], ms["scipy"]

    out = {
        "images": args.images, "words_per_image": args.words_per_image,
        "vocabulary": args.vocabulary, "queries": args.queries,
        "postings": n_post, "postings_touched_median": touched,
        "query_ms_median": round(exact, 3),
        "query_ms_median_stoplist": round(stopped, 3), "stop_words": stop,
        "scipy_sparse_ms_median": round(scipy_ms, 3),
        "bytes_per_posting": round(seg_bytes / max(n_post, 1), 3),
        "open_s": round(open_s, 4), "build_s": round(build_s, 2),
    }
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
