"""Scale benchmark of the inverted file (a benchmark, not a test).

Builds a synthetic index through the real index code (word ids drawn Zipf(s=1) over V words, W
per image), writes it in the database's on-disk format, reopens it memory-mapped, and times
queries (exact scoring, top 10, no feature extraction) against a plain ``scipy.sparse``
product over the same postings::

    python benchmarks/scale.py --images 100000 --words-per-image 1000 --vocabulary 1000000 \
        --queries 200 --json

With ``--shards K --dask ADDRESS`` (``local:N`` or ``tcp://host:port``) it builds K such shards
instead, each on a Dask worker inside an actor (the same index code, every shard its own images
and seed, one word distribution), makes the idf global, and times queries through Dask: the
query's words go to every shard, each votes and returns its top 10, the lists are merged here::

    python benchmarks/scale.py --shards 4 --dask local:2 --images 100000 --json
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vocabtree import runtime
from vocabtree.index import InvertedFile, Segment, bag_of_words, top_k
from vocabtree.index.postings import CHUNK
from vocabtree.index.scores import SCORES
from vocabtree.storage import container
from vocabtree.storage.store import ARRAY_MAGIC, scratch_arrays
from vocabtree.versions import versions

MEASURED = Path(__file__).with_name("word_frequencies.json")


class Words:
    """The word distribution of the synthetic images: ``zipf`` (P(rank k) proportional to 1/k) or
    ``measured`` (the rank-share curve of real vocabularies, benchmarks/word_frequencies.json);
    ranks are mapped to word ids by a seeded permutation."""

    def __init__(self, kind: str, n_words: int, seed: int) -> None:
        rank = np.arange(1, n_words + 1, dtype=np.float64)
        if kind == "zipf":
            cdf = np.cumsum(1.0 / rank)
        else:
            c = json.loads(MEASURED.read_text())["curve"]
            cdf = np.interp(rank / n_words, c["rank_fraction"], c["cumulative_share"])
        self.cdf = cdf / cdf[-1]
        self.perm = np.random.default_rng(seed).permutation(n_words).astype(np.int32)
        self.kind = kind

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` word ids."""
        return self.perm[np.searchsorted(self.cdf, rng.random(n), side="right").clip(0, len(self.cdf) - 1)]


def build(args, rng, words: Words, root: Path) -> tuple[InvertedFile, float]:
    """The index of ``args.images`` synthetic images, built as a database grows: a segment of at
    most :data:`CHUNK` images at a time, each written to ``root`` and mapped back (its memory
    freed); then all are merged into one by the streamed merge, its arrays files in ``root``
    (memory bounded by the merge's chunks, not by the index)."""
    t0 = time.perf_counter()
    inv = InvertedFile(args.vocabulary)
    batch = min(CHUNK, max(1, args.images // 10))
    for start in range(0, args.images, batch):
        n = min(batch, args.images - start)
        draws = words.draw(rng, n * args.words_per_image).reshape(n, -1)
        inv.add([bag_of_words(row) for row in draws])
        del draws
        inv.segments[-1] = mapped(inv.segments[-1], root / f"part-{start}.vta", args.vocabulary)
        print(f"  built {start + n}/{args.images} images", file=sys.stderr)
    parts = sorted(root.glob("part-*.vta"))
    with scratch_arrays(root) as allocate:
        inv.maybe_compact(force=True, allocate=allocate)
        inv.segments = [mapped(inv.segments[0], root / "seg-0.vta", args.vocabulary)]
    for p in parts:
        p.unlink()
    inv.refresh()
    return inv, time.perf_counter() - t0


def skip_draws(args, rng) -> None:
    """Advance ``rng`` past the draws :func:`build` makes (batch by batch, as it draws them)."""
    batch = min(CHUNK, max(1, args.images // 10))
    for start in range(0, args.images, batch):
        rng.random(min(batch, args.images - start) * args.words_per_image)


def mapped(seg: Segment, path: Path, n_words: int) -> Segment:
    """``seg`` written to ``path`` and read back memory-mapped."""
    container.write(path, ARRAY_MAGIC, seg.arrays(), {})
    return Segment.from_arrays(container.read(path, ARRAY_MAGIC)[1], n_words)


def save_state(inv: InvertedFile, root: Path) -> Path:
    state = root / "state.vta"
    container.write(state, ARRAY_MAGIC, inv.state_arrays(), {})
    return state


def reopen(n_words: int, segs: list[Path], state: Path) -> InvertedFile:
    segments = [Segment.from_arrays(container.read(p, ARRAY_MAGIC)[1], n_words) for p in segs]
    a = container.read(state, ARRAY_MAGIC)[1]
    return InvertedFile(n_words, "tf-idf", segments, a["n_features"], a["alive"], a["df"],
                        norms=(a["norm1"], a["norm2"]))


def scipy_matrix(inv: InvertedFile, n_words: int):
    """The same postings and weights as a plain ``scipy.sparse`` (V x N) CSR matrix, filled chunk
    of ids by chunk of ids (rows from the document frequencies)."""
    import scipy.sparse as sp

    seg = inv.segments[0]
    indptr = np.r_[0, np.cumsum(inv.df, dtype=np.int64)]
    indices = np.empty(indptr[-1], np.int32)
    data = np.empty(indptr[-1], np.float32)
    fill = indptr[:-1].copy()
    scale = inv.scale("dot")
    for c in range(seg.n_chunks(n_words)):
        first, last = seg.base + c * CHUNK, seg.base + (c + 1) * CHUNK
        parts = [seg.block_postings(first, last, n_words), seg.dense_postings(first, last)]
        if seg.wide is not None:
            parts.append(seg.wide.block_postings(first, last, n_words))
        w, ids, counts = (np.concatenate([p[i] for p in parts]) for i in range(3))
        order = np.lexsort((ids, w))
        w, ids, counts = w[order], ids[order], counts[order]
        uniq, at, n = np.unique(w, return_index=True, return_counts=True)
        pos = fill[w] + (np.arange(len(w)) - np.repeat(at, n))
        indices[pos] = ids
        data[pos] = counts.astype(np.float32) * inv.g[w] * scale[ids]
        fill[uniq] += n
    return sp.csr_matrix((data, indices, indptr), shape=(n_words, inv.n_slots))


def peak_rss_gb() -> float:
    """The process's peak resident memory so far (GB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2)


def postings_of(inv: InvertedFile, words: np.ndarray) -> float:
    """Postings of ``words`` in the index (every image is alive here: its document frequency)."""
    return float(inv.df[words].sum())


def time_queries(fns: dict, queries) -> dict[str, list[float]]:
    """Seconds of each query by each function; each query runs through all of them in turn, so a
    busy spell of the (shared) machine weighs on every method alike."""
    for fn in fns.values():
        fn(queries[0])  # warm-up (JIT, page cache)
    ts: dict[str, list[float]] = {name: [] for name in fns}
    for q in queries:
        for name, fn in fns.items():
            t = time.perf_counter()
            fn(q)
            ts[name].append(time.perf_counter() - t)
    return ts


class SyntheticShard:
    """A Dask actor holding one synthetic shard, built, written and reopened on its worker."""

    def __init__(self, args: argparse.Namespace, shard: int, root: str) -> None:
        import os

        import psutil

        words = Words(args.words, args.vocabulary, args.seed)  # one distribution for all shards
        path = Path(root) / f"shard-{shard}"
        path.mkdir(parents=True, exist_ok=True)
        inv, self.build_s = build(args, np.random.default_rng([args.seed, shard + 1]), words, path)
        segs, state = [path / "seg-0.vta"], save_state(inv, path)
        self.disk = sum(f.stat().st_size for f in [*segs, state])
        self.n_postings = inv.n_postings
        del inv
        self.inv = reopen(args.vocabulary, segs, state)
        self.n_words = args.vocabulary
        self.pid, self.process = os.getpid(), psutil.Process()

    def describe(self) -> dict:
        return {"images": self.inv.n_images, "postings": self.n_postings, "disk_bytes": self.disk,
                "build_s": self.build_s, "pid": self.pid, "rss_bytes": self.process.memory_info().rss}

    def frequencies(self) -> tuple[int, np.ndarray]:
        return self.inv.n_images, self.inv.df.astype(np.int64)

    def set_idf(self, idf: np.ndarray) -> None:
        inv = self.inv
        self.inv = InvertedFile(self.n_words, inv.weighting, inv.segments, inv.n_features, inv.alive,
                                inv.df, idf=idf)

    def ping(self) -> int:
        return 0

    def top(self, words: np.ndarray, counts: np.ndarray, k: int) -> tuple:
        """Top ``k`` (local ids, scores), seconds spent, postings read."""
        t = time.perf_counter()
        scores = self.inv.scores(words, counts)
        best = top_k(scores, k)
        dt = time.perf_counter() - t
        return best, scores[best], dt, postings_of(self.inv, words)


def sharded(args: argparse.Namespace) -> dict:
    """Build ``args.shards`` shards on the cluster and time queries through it."""
    from vocabtree.distributed import connect
    from vocabtree.index import weights

    words = Words(args.words, args.vocabulary, args.seed)
    qrng = np.random.default_rng([args.seed, 0])
    queries = [bag_of_words(words.draw(qrng, args.words_per_image)) for _ in range(args.queries)]
    k_shards = args.shards
    with tempfile.TemporaryDirectory() as tmp, connect(args.dask) as client:
        n_workers = len(client.scheduler_info()["workers"])
        t = time.perf_counter()
        futures = [client.submit(SyntheticShard, args, k, tmp, actor=True, pure=False)
                   for k in range(k_shards)]
        actors = [f.result() for f in futures]
        built_s = time.perf_counter() - t
        freq = [f.result() for f in [a.frequencies() for a in actors]]
        idf = weights.idf(np.sum([df for _, df in freq], axis=0), sum(n for n, _ in freq))
        for f in [a.set_idf(idf) for a in actors]:
            f.result()
        shards = [f.result() for f in [a.describe() for a in actors]]

        def query(q):
            parts = [f.result() for f in [a.top(q[0], q[1], 10) for a in actors]]
            hits = sorted(((-float(sc), int(i) * k_shards + k) for k, (ids, scs, _, _) in enumerate(parts)
                           for i, sc in zip(ids, scs, strict=True)))[:10]
            return hits, parts

        query(queries[0])  # warm-up (JIT on every worker, page cache)
        latency, slowest, busy, read = [], [], [], []
        for q in queries:
            t = time.perf_counter()
            _, parts = query(q)
            latency.append(time.perf_counter() - t)
            slowest.append(max(p[2] for p in parts))
            # the shards of one worker run one after another: the critical path is the busiest worker
            by_worker: dict[int, float] = {}
            for shard, p in zip(shards, parts, strict=True):
                by_worker[shard["pid"]] = by_worker.get(shard["pid"], 0.0) + p[2]
            busy.append(max(by_worker.values()))
            read.append(sum(p[3] for p in parts) / k_shards)
        pings = []
        for _ in range(args.queries):
            t = time.perf_counter()
            for f in [a.ping() for a in actors]:
                f.result()
            pings.append(time.perf_counter() - t)
        rss = {s["pid"]: s["rss_bytes"] for s in shards}

    ms = statistics.median
    return {
        "shards": k_shards, "workers": n_workers, "images_per_shard": args.images,
        "words_per_image": args.words_per_image, "vocabulary": args.vocabulary, "queries": args.queries,
        "query_ms_median": round(ms(latency) * 1e3, 3),
        "query_ms_p95": round(float(np.quantile(latency, 0.95)) * 1e3, 3),
        "shard_vote_ms_median": round(ms(slowest) * 1e3, 3),
        "busiest_worker_ms_median": round(ms(busy) * 1e3, 3),
        "dask_overhead_ms_median": round(ms(np.array(latency) - np.array(busy)) * 1e3, 3),
        "dask_round_trip_ms_median": round(ms(pings) * 1e3, 3),
        "postings_read_per_shard_median": ms(read),
        "postings_per_s_per_shard": round(ms(read) / ms(slowest)),
        "disk_mb_per_shard": round(statistics.mean(s["disk_bytes"] for s in shards) / 1e6, 1),
        "rss_mb_per_worker": round(statistics.mean(rss.values()) / 1e6, 1),
        "bytes_per_posting": round(sum(s["disk_bytes"] for s in shards)
                                   / sum(s["postings"] for s in shards), 3),
        "index_images_per_s_per_worker": round(
            args.images / statistics.mean(s["build_s"] for s in shards), 1),
        "build_all_shards_s": round(built_s, 1),
    }


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=100_000)
    p.add_argument("--words-per-image", type=int, default=1000)
    p.add_argument("--vocabulary", type=int, default=1_000_000)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--stop-words", type=int, default=None,
                   help="most frequent words ignored for query_ms_median_stoplist (default V/100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shards", type=int, default=0, help="build this many shards on a Dask cluster")
    p.add_argument("--dask", default="local:2", help="the cluster for --shards: local:N or tcp://host:port")
    p.add_argument("--words", choices=["zipf", "measured"], default="zipf",
                   help="word distribution: Zipf(1), or the rank-share curve of real vocabularies "
                        "(benchmarks/word_frequencies.json)")
    p.add_argument("--workdir", default=None, help="where the index files go (default: the temp folder)")
    p.add_argument("--index-dir", default=None,
                   help="keep the built index here, and time the one found there (same settings) instead of "
                        "building again")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.shards:
        out = sharded(args)
        out["versions"] = versions()  # what the figures were measured with
        print(json.dumps(out) if args.json else json.dumps(out, indent=2))
        return
    out = single(args)
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


def single(args: argparse.Namespace) -> dict:
    """One shard built, written, freed and reopened; its queries against scipy.sparse in the same run."""
    stop = args.stop_words if args.stop_words is not None else args.vocabulary // 100
    rng = np.random.default_rng(args.seed)
    words = Words(args.words, args.vocabulary, args.seed)
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        root = Path(args.index_dir or tmp)
        root.mkdir(parents=True, exist_ok=True)
        settings = {k: getattr(args, k) for k in ("images", "words_per_image", "vocabulary", "seed", "words")}
        built = root / "built.json"
        if built.is_file() and json.loads(built.read_text())["settings"] == settings:
            skip_draws(args, rng)  # the draws the build made: then the same queries
            n_post, build_s, build_rss = (json.loads(built.read_text())[k]
                                          for k in ("postings", "build_s", "rss"))
        else:
            inv, build_s = build(args, rng, words, root)
            n_post = inv.n_postings
            save_state(inv, root)
            del inv
            build_rss = peak_rss_gb()  # building and writing, before anything is reopened
            built.write_text(json.dumps({"settings": settings, "postings": n_post, "build_s": build_s,
                                         "rss": build_rss}))
        segs, state = [root / "seg-0.vta"], root / "state.vta"
        disk = sum(f.stat().st_size for f in [*segs, state])
        seg_bytes = segs[0].stat().st_size
        t = time.perf_counter()
        inv = reopen(args.vocabulary, segs, state)
        open_s = time.perf_counter() - t
        queries = [bag_of_words(words.draw(rng, args.words_per_image)) for _ in range(args.queries)]
        touched = statistics.median(postings_of(inv, q[0]) for q in queries[:20])
        top1 = np.sort(inv.df)[::-1][: max(1, args.vocabulary // 100)].sum() / inv.df.sum()
        mat = scipy_matrix(inv, args.vocabulary)
        import scipy.sparse as sp

        def scipy_query(q):
            w, c = q
            qv = sp.csr_matrix((SCORES["dot"].query_weights(c, inv.g[w], True), w, [0, len(w)]),
                               shape=(1, args.vocabulary))
            scores = (qv @ mat).toarray()[0]
            best = np.argpartition(-scores, 9)[:10]  # a plain scipy user's top 10
            return best[np.argsort(-scores[best], kind="stable")]

        fns = {"exact": lambda q: top_k(inv.scores(*q), 10),  # the default score, L1
               "exact_dot": lambda q: top_k(inv.scores(*q, score="dot"), 10),  # scipy's product
               "stoplist": lambda q: top_k(inv.scores(*q, stop_words=stop), 10), "scipy": scipy_query}
        ts = time_queries(fns, queries)
        agree = statistics.mean(set(fns["exact_dot"](q).tolist()) == set(scipy_query(q).tolist())
                                for q in queries[:20])
    ms = {name: statistics.median(v) * 1e3 for name, v in ts.items()}
    p95 = {name: float(np.quantile(v, 0.95)) * 1e3 for name, v in ts.items()}
    return {
        "images": args.images, "words_per_image": args.words_per_image, "words": args.words,
        "vocabulary": args.vocabulary, "queries": args.queries,
        "postings": n_post, "postings_share_top_1%_words": round(float(top1), 4),
        "postings_touched_median": touched,
        "query_ms_median": round(ms["exact"], 3), "query_ms_p95": round(p95["exact"], 3),
        "query_ms_median_stoplist": round(ms["stoplist"], 3), "stop_words": stop,
        "scipy_sparse_ms_median": round(ms["scipy"], 3), "scipy_sparse_ms_p95": round(p95["scipy"], 3),
        "query_over_scipy": round(ms["exact"] / ms["scipy"], 3),
        "query_dot_ms_median": round(ms["exact_dot"], 3),
        "dot_over_scipy": round(ms["exact_dot"] / ms["scipy"], 3),
        "dot_same_top10_as_scipy": agree,
        "stoplist_over_exact": round(ms["stoplist"] / ms["exact"], 3),
        "bytes_per_posting": round(seg_bytes / max(n_post, 1), 3),
        "disk_gb": round(disk / 1e9, 3), "open_s": round(open_s, 4), "build_s": round(build_s, 2),
        "build_peak_rss_gb": build_rss, "peak_rss_gb_with_scipy": peak_rss_gb(),
        "versions": versions(),
    }


if __name__ == "__main__":
    main()
