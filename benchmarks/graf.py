"""graf (Mikolajczyk et al. 2005): img1 queries a database of img1-img6 and the 37 distractors,
verified as ``vocabtree query`` does by default, and again with ``--affine-views 4``. Prints the mean
corner error of each verified homography against the ground truth ``H1toNp`` (pixels, original
resolution), whether any distractor verified, and the versions measured with.

    python benchmarks/graf.py [--data ../shared/data] [--seed 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import vocabtree as vt
from vocabtree.eval import corner_error
from vocabtree.features import list_images
from vocabtree.features.views import extract_views
from vocabtree.versions import versions

HERE = Path(__file__).resolve().parent


def errors(db: vt.Database, graf: Path, views: int) -> dict:
    """Corner error of each graf image for img1's query (None: not verified), and the distractors
    that verified."""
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
        elif "graf" not in h.path and v is not None and v.verified:
            out["false_verifications"].append(h.path)
    out["corner_error_px"] = dict(sorted(out["corner_error_px"].items()))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=HERE.parents[1] / "shared" / "data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    graf = args.data / "graf"
    images = [str(graf / f"img{i}.ppm") for i in range(1, 7)] + list_images([args.data / "distractors"])
    with tempfile.TemporaryDirectory() as tmp:
        voc = vt.Vocabulary.train(images, vt.TreeConfig(seed=args.seed))
        with vt.Database.create(Path(tmp) / "db", voc) as db:
            db.add(images)
            out = {"database_images": len(db), "words": voc.n_words, "seed": args.seed,
                   "verified": errors(db, graf, 0), "affine_views_4": errors(db, graf, 4),
                   "versions": versions()}
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
