"""Vocabulary benchmark: train a tree on synthetic SIFT-like descriptors, time quantisation.

    python benchmarks/quantize.py [--descriptors 1000000] [--branching 10] [--depth 6] [--json]
        [--images DIR ...]

With ``--images``, a second tree is trained on the real SIFT descriptors of those images and
1,000 real descriptors (from the first image) are quantised through it. Each figure is given for
greedy descent (``Vocabulary.quantize``'s default) and for the beam a database uses by default.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from vocabtree import Vocabulary, extract_many, runtime
from vocabtree.config import IndexConfig, default
from vocabtree.features import list_images
from vocabtree.versions import versions

DEFAULT_BEAM = default(IndexConfig, "beam")


def sift_like(n: int, seed: int) -> np.ndarray:
    """Integer-valued 128-d descriptors in 0..255 around 2,000 random prototypes."""
    rng = np.random.default_rng(seed)
    protos = rng.gamma(1.0, 20.0, (2000, 128)).astype(np.float32)
    x = protos[rng.integers(0, 2000, n)] + rng.normal(0, 8, (n, 128)).astype(np.float32)
    return np.rint(x.clip(0, 255)).astype(np.float32)


def time_quantize(voc: Vocabulary, q: np.ndarray, beam: int = 1, repeats: int = 100) -> float:
    """Median milliseconds to quantise the rows of ``q`` (``beam=1``: greedy descent)."""
    voc.quantize(q, beam)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        voc.quantize(q, beam)
        ts.append(time.perf_counter() - t)
    return round(statistics.median(ts) * 1e3, 3)


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--descriptors", type=int, default=1_000_000)
    p.add_argument("--branching", type=int, default=10)
    p.add_argument("--depth", type=int, default=6)
    p.add_argument("--json", action="store_true")
    p.add_argument("--images", nargs="*", default=[], help="also time real SIFT descriptors")
    args = p.parse_args()
    x = sift_like(args.descriptors, 0)
    Vocabulary.train([x[:20000]], branching=args.branching, depth=2)  # compile the kernels first
    t = time.perf_counter()
    voc = Vocabulary.train([x], branching=args.branching, depth=args.depth, sample=len(x), seed=0)
    train_s = time.perf_counter() - t
    out = {"descriptors": len(x), "branching": voc.branching, "depth": voc.depth,
           "words": voc.n_words, "train_s": round(train_s, 2),
           "quantize_1000_ms_median": time_quantize(voc, sift_like(1000, 1)),
           f"quantize_1000_ms_median_beam{DEFAULT_BEAM}":
               time_quantize(voc, sift_like(1000, 1), DEFAULT_BEAM)}
    if args.images:
        descs = [r.features.descriptors for _, r in extract_many(list_images(args.images))
                 if not isinstance(r, Exception)]
        real = Vocabulary.train(descs, branching=args.branching, depth=args.depth, seed=0)
        out.update({"real_descriptors": int(sum(map(len, descs))), "real_words": real.n_words,
                    "real_quantize_1000_ms_median": time_quantize(real, descs[0][:1000]),
                    f"real_quantize_1000_ms_median_beam{DEFAULT_BEAM}":
                        time_quantize(real, descs[0][:1000], DEFAULT_BEAM)})
    out["versions"] = versions()  # what the figures were measured with
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
