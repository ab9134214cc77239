"""Load time of a full-size ORB-SLAM vocabulary, and of the vocabtree file it converts to.

    python benchmarks/vocab_load.py [--k 10] [--L 6] [--dir /tmp] [--json]

ORBvoc.txt cannot be shipped, so a synthetic file of the same shape is written first (once; it is
kept in ``--dir``): k = 10, L = 6, a complete tree of 1,111,110 nodes and 10^6 words, random ORB
descriptors (32 byte values a line) and idf weights, the layout of ``ORBvoc.txt`` (about 145 MB
of text). Reported (median of 3 runs, each in a fresh process so no page is cached by Python):
``Vocabulary.load`` of the text file, of the ``.vtv`` it converts to, and of the ``.dbow3`` export,
plus the first quantisation of 1,000 descriptors after opening the ``.vtv``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np

from vocabtree.versions import versions

TIMED = """
import sys, time
t0 = time.perf_counter()
from vocabtree import Vocabulary
import numpy as np
t1 = time.perf_counter()
v = Vocabulary.load(sys.argv[1])
t2 = time.perf_counter()
x = np.random.default_rng(0).integers(0, 256, (1000, 32)).astype(np.uint8)
v.quantize(x)
t3 = time.perf_counter()
print(t2 - t1, t3 - t2, v.n_words)
"""


def synthetic_orbvoc(path: Path, k: int, L: int, seed: int = 0) -> None:
    """A complete k-ary tree of depth L in ORB-SLAM's text layout (ids in DBoW's creation order)."""
    rng = np.random.default_rng(seed)
    lines = [f"{k} {L}  0 0\n"]
    parents = _dbow_parents(k, L)
    leaf = np.ones(len(parents), dtype=bool)
    leaf[parents[parents > 0] - 1] = False
    desc = rng.integers(0, 256, (len(parents), 32))
    weight = np.where(leaf, rng.uniform(0.5, 12.0, len(parents)), 0.0)
    for p, f, row, w in zip(parents.tolist(), leaf.tolist(), desc.tolist(), weight.tolist(), strict=True):
        lines.append(f"{p} {int(f)} {' '.join(map(str, row))}  {w:.6g}\n")
    path.write_text("".join(lines))


def _dbow_parents(k: int, L: int) -> np.ndarray:
    """Parent of nodes 1..n, numbered as DBoW's HKmeansStep creates them (the k children of a
    node, then the subtree of each child in turn)."""
    parents: list[int] = []

    def step(pid: int, level: int) -> None:
        first = len(parents) + 1
        parents.extend([pid] * k)
        if level < L:
            for c in range(first, first + k):
                step(c, level + 1)

    sys.setrecursionlimit(10_000)
    step(0, 1)
    return np.array(parents, dtype=np.int64)


def timed(path: Path, runs: int) -> dict:
    out = [subprocess.run([sys.executable, "-c", TIMED, str(path)], capture_output=True, text=True,
                          check=True).stdout.split() for _ in range(runs)]
    return {"load_s": statistics.median(float(o[0]) for o in out),
            "first_quantize_s": statistics.median(float(o[1]) for o in out), "words": int(out[0][2])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--L", type=int, default=6)
    ap.add_argument("--dir", default="/tmp", help="where the synthetic files are kept")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    d = Path(a.dir)
    stem = d / f"orbvoc-k{a.k}-L{a.L}"
    txt, vtv, bin3 = (stem.with_suffix(s) for s in (".txt", ".vtv", ".dbow3"))
    if not txt.exists():
        synthetic_orbvoc(txt, a.k, a.L)
    cli = [sys.executable, "-m", "vocabtree.cli", "--no-progress", "-q"]
    subprocess.run([*cli, "import-vocab", str(txt), "-o", str(vtv)], check=True)
    subprocess.run([*cli, "export-vocab", str(vtv), "-o", str(bin3)], check=True)
    result = {"text_bytes": txt.stat().st_size, "text": timed(txt, a.runs), "vtv": timed(vtv, a.runs),
              "dbow3_bytes": bin3.stat().st_size, "dbow3": timed(bin3, a.runs), "versions": versions()}
    if a.json:
        print(json.dumps(result, indent=2))
        return
    print(f"synthetic ORBvoc.txt: {result['text_bytes'] / 1e6:.0f} MB, {result['text']['words']} words")
    for name in ("text", "vtv", "dbow3"):
        r = result[name]
        print(f"  {name:6s} load {r['load_s']:.3f} s, "
              f"first quantize of 1000 ORB {r['first_quantize_s']:.3f} s")


if __name__ == "__main__":
    main()
