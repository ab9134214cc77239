"""A direct index for the loop detector, simulated: does a frame need every old frame's full score?

    python benchmarks/shortlist.py [--data ../shared/data] [--long 10000]
                                   [--setting SHARE:K:M ...] [--json]

Each frame's full bag-of-words score is kept only for a shortlist: the ``K`` old frames that score
best on the rare terms (those in fewer than ``1/SHARE`` of the frames: the frequent ones are left
out of the vote, as a stop list leaves them) and ``M`` frames spread evenly over the old ones.
Every other frame is estimated as its rare-term score plus the spread frames' mean of the
frequent terms' part, which is what stage 1's z-scores need of it (docs/loops.md). The detector's
other stages are untouched. The simulation computes the exact score too (to take the frequent
part of the shortlisted frames from it), so it measures the loops found, not the time saved.

Runs on the corridor's 222 frames with SIFT and ORB (correct loops as ``benchmarks/loops.py``
counts them) and on ``--long`` ORB frames (the corridor lap after lap, as ``loops.py
--per-frame-only`` makes them; a loop is correct when both frames show the same corridor frame or
a ground-truth pair), each setting against the exact detector's loops.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from loops import TRAIN_FRAMES, lap, score

from vocabtree import Vocabulary, runtime
from vocabtree.config import LOOKAHEAD, FeatureConfig
from vocabtree.features import Features, decode, extract_gray, frames, list_images
from vocabtree.loops import LoopDetector, sample_idf
from vocabtree.loops.pipeline import extracted
from vocabtree.versions import versions

SETTINGS = ("8:20:32", "8:64:64", "16:64:64", "64:64:64", "64:20:20")


def shortlisted(det: LoopDetector, share: float, k: int, m: int) -> None:
    """Make ``det`` score each frame as the module docstring says."""
    exact_scores = det.db.scores

    def scores(words: np.ndarray, max_id: int | None = None, **_: object) -> np.ndarray:
        exact = exact_scores(words, max_id=max_id)
        n = int(max_id) + 1 if max_id is not None else len(exact)
        if n <= k + m:
            return exact
        images, df = det.db.frequencies()
        rare = exact_scores(words, max_id=max_id, stop_words=int((df * share >= images).sum()))
        frequent = exact[:n] - rare[:n]
        short = np.argpartition(-rare[:n], k)[:k]
        spread = np.linspace(0, n - 1, m).astype(np.int64)
        out = exact.copy()
        out[:n] = rare[:n] + frequent[spread].mean()
        out[short], out[spread] = exact[short], exact[spread]
        return out

    det.db.scores = scores  # type: ignore[method-assign]


def trained(feats: list[Features], kind: str) -> tuple[Vocabulary, np.ndarray]:
    """The tree and ``sample_idf`` of a sequence's first frames (each setting's detector's)."""
    train = feats[:TRAIN_FRAMES]
    voc = Vocabulary.train([f.descriptors for f in train], feature=FeatureConfig(kind=kind),
                           show_progress=False)
    return voc, sample_idf(voc, train)


def loops_of(feats: list[Features], weights: tuple[Vocabulary, np.ndarray],
             setting: str | None) -> list[tuple[int, int]]:
    """The loops a detector over ``weights`` (:func:`trained`) finds over ``feats``."""
    voc, idf = weights
    det = LoopDetector(voc, idf=idf)
    if setting is not None:
        share, k, m = setting.split(":")
        shortlisted(det, float(share), int(k), int(m))
    return [(r.loop.frame, r.loop.match) for r in map(det.process, feats) if r.loop]


def lap_judge(n_ref: int, gt: dict[int, set[int]]) -> Callable[[int, int], bool]:
    """Whether a loop between two frames of the lapped sequence is right."""
    n = 2 * n_ref

    def right(frame: int, match: int) -> bool:
        a, b = frame % n, match % n
        if a == b:
            return True
        if a >= n_ref > b:
            return b in gt.get(a - n_ref, set())
        if b >= n_ref > a:
            return a in gt.get(b - n_ref, set())
        return False

    return right


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--long", type=int, default=10_000, help="ORB frames of the lapped sequence (0: none)")
    p.add_argument("--setting", nargs="+", default=list(SETTINGS), metavar="SHARE:K:M")
    p.add_argument("--long-setting", nargs="+", default=["16:64:64", "64:64:64"], metavar="SHARE:K:M")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    runtime.configure()
    c = a.data / "corridor"
    refs, queries = list_images([c / "ref"]), list_images([c / "query"])
    gt = {int(k): set(v) for k, v in json.loads((c / "ground_truth.json").read_text()).items()}
    out: dict = {"versions": versions(), "corridor": [], "long": []}
    for kind in ("sift", "orb"):
        feats = _corridor(refs + queries, kind)
        weights = trained(feats, kind)
        for setting in [None, *a.setting]:
            row = {"feature": kind, "setting": setting or "exact",
                   **score(loops_of(feats, weights, setting), len(refs), len(queries), gt)}
            out["corridor"].append(row)
            print(json.dumps(row), flush=True)
    if a.long:
        feats = _lapped(refs + queries, a.long)
        right, weights = lap_judge(len(refs), gt), trained(feats, "orb")
        exact: set[tuple[int, int]] = set()
        for setting in [None, *a.long_setting]:
            found = loops_of(feats, weights, setting)
            exact = exact or set(found)
            row = {"frames": a.long, "setting": setting or "exact", "loops": len(found),
                   "correct": sum(right(f, m) for f, m in found),
                   "shared_with_exact": len(exact & set(found))}
            out["long"].append(row)
            print(json.dumps(row), flush=True)
    if a.json:
        print(json.dumps(out, indent=2))


def _corridor(paths: list[str], kind: str) -> list[Features]:
    """The corridor's frames as ``vocabtree loops`` extracts them."""
    with tempfile.TemporaryDirectory() as tmp:
        lst = Path(tmp) / "sequence.txt"
        lst.write_text("\n".join(paths) + "\n")
        return [f for _, f, _ in extracted(frames(f"@{lst}", 1), FeatureConfig(kind=kind))
                if isinstance(f, Features)]


def _lapped(paths: list[str], n_frames: int) -> list[Features]:
    """``n_frames`` ORB frames, the sequence lap after lap (``loops.lap``)."""
    cfg = FeatureConfig(kind="orb")
    grays = [decode(Path(p).read_bytes(), p) for p in paths]
    feats: list[Features] = []
    for i in range(n_frames):
        k, j = divmod(i, len(grays))
        start = feats[i - LOOKAHEAD].threshold if i >= LOOKAHEAD else None
        feats.append(extract_gray(lap(grays[j], k), cfg, start=start))
    return feats


if __name__ == "__main__":
    main()
