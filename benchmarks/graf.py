"""graf (Mikolajczyk et al. 2005): img1 queries a database of img1-img6 and the 37 distractors,
verified as ``vocabtree query`` does by default, and again with ``--affine-views 4``. Prints the mean
corner error of each verified homography against the ground truth ``H1toNp`` (pixels, original
resolution), whether any distractor verified, and the versions measured with.

    python benchmarks/graf.py [--data ../shared/data] [--seed 0] [--residuals] [--json]

``--residuals`` adds, per verified image, what its inliers say about the model and about the
ground truth: the median transfer residual (candidate pixels) of the inliers under each, the
3×3 regions of img1 (with at least 8 inliers) where the ground truth's mean residual vector is
largest, beside the model's own there, and the corner error's spread over 100 bootstrap resamples
of the inliers (each refitted by symmetric transfer error from the model): how far the inliers
pin the corners down.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import vocabtree as vt
from vocabtree import runtime
from vocabtree.eval import corner_error
from vocabtree.features import list_images
from vocabtree.features.views import extract_views
from vocabtree.verify.geometry import homogeneous
from vocabtree.verify.models import symmetric_fit
from vocabtree.versions import versions

HERE = Path(__file__).resolve().parent


def errors(db: vt.Database, graf: Path, views: int, diagnose: bool = False) -> dict:
    """Corner error of each graf image for img1's query (None: not verified), and the distractors
    that verified (``diagnose``: and :func:`residuals` of each verified one)."""
    query = graf / "img1.ppm"
    feats = extract_views(str(query), db.vocabulary.feature, views)
    hits = db.query(feats, top=len(db), affine_views=views)
    out: dict = {"corner_error_px": {}, "false_verifications": []}
    for h in hits:
        name = Path(h.path).name
        v = h.verification
        ok = v is not None and v.verified and v.model == "homography"
        if "graf" in h.path and name != "img1.ppm":
            truth = np.loadtxt(graf / f"H1to{name[3]}p")
            err = corner_error(v.matrix, truth, feats.width, feats.height) if ok else None
            out["corner_error_px"][name] = None if err is None else round(err, 2)
            if ok and diagnose:
                q = v.query_points(feats.xy).astype(np.float64)
                r = db.keypoints(h.id)["xy"][v.pairs[:, 1]].astype(np.float64)
                out.setdefault("residuals", {})[name] = residuals(v.matrix, truth, q, r, feats.width,
                                                                  feats.height)
        elif "graf" not in h.path and v is not None and v.verified:
            out["false_verifications"].append(h.path)
    out["corner_error_px"] = dict(sorted(out["corner_error_px"].items()))
    return out


def _mapped(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    u, v, w = homogeneous(np.asarray(m, float), p)
    return np.stack((u / w, v / w), axis=1)


def residuals(model: np.ndarray, truth: np.ndarray, q: np.ndarray, r: np.ndarray, width: int,
              height: int) -> dict:
    """What the inliers ``q -> r`` (img1 and candidate pixels) say of the model and of the truth."""
    own, gt = _mapped(model, q) - r, _mapped(truth, q) - r
    col = np.minimum((q[:, 0] * 3 / width).astype(int), 2)
    row = np.minimum((q[:, 1] * 3 / height).astype(int), 2)
    regions = []
    for y, vertical in enumerate(("top", "middle", "bottom")):
        for x, horizontal in enumerate(("left", "centre", "right")):
            k = (col == x) & (row == y)
            if k.sum() >= 8:
                regions.append({"region": f"{vertical} {horizontal}",
                                "inliers": int(k.sum()),
                                "truth_mean_px": round(float(np.linalg.norm(gt[k].mean(axis=0))), 2),
                                "model_mean_px": round(float(np.linalg.norm(own[k].mean(axis=0))), 2)})
    regions.sort(key=lambda g: -g["truth_mean_px"])
    rng = np.random.default_rng(0)
    boot = [corner_error(symmetric_fit(model, q[k], r[k]), truth, width, height)
            for k in (rng.integers(0, len(q), len(q)) for _ in range(100))]
    return {"inliers": len(q), "model_median_px": round(float(np.median(np.linalg.norm(own, axis=1))), 2),
            "truth_median_px": round(float(np.median(np.linalg.norm(gt, axis=1))), 2),
            "regions": regions[:3],
            "bootstrap_corner_error_px": [round(float(x), 2) for x in np.percentile(boot, [10, 50, 90])]}


def main() -> None:
    runtime.configure()  # as the CLI does: OpenMP's idle threads asleep, FFmpeg quiet
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=HERE.parents[1] / "shared" / "data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--residuals", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    graf = args.data / "graf"
    images = [str(graf / f"img{i}.ppm") for i in range(1, 7)] + list_images([args.data / "distractors"])
    with tempfile.TemporaryDirectory() as tmp:
        voc = vt.Vocabulary.train(images, vt.TreeConfig(seed=args.seed))
        with vt.Database.create(Path(tmp) / "db", voc) as db:
            db.add(images)
            out = {"database_images": len(db), "words": voc.n_words, "seed": args.seed,
                   "verified": errors(db, graf, 0, args.residuals),
                   "affine_views_4": errors(db, graf, 4, args.residuals),
                   "versions": versions()}
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
