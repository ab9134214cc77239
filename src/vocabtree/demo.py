"""``vocabtree demo``: the whole job on photos that ship with scikit-image (no network needed).

The public-domain / CC0 photographs inside scikit-image's wheel are the database. Each is also
seen again through a random homography (viewpoint: rotation, scale, perspective) and a lighting
change (gain, offset, gamma, noise); those views are the queries, so the right answer is known.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from .config import FeatureConfig, TreeConfig
from .database import Database
from .errors import Error
from .features import decode, read_bytes
from .vocab import Vocabulary

PHOTOS = (
    "astronaut.png", "camera.png", "chelsea.png", "coffee.png", "coins.png", "brick.png",
    "gravel.png", "grass.png", "hubble_deep_field.jpg", "moon.png", "motorcycle_left.png",
    "page.png", "retina.jpg", "rocket.jpg", "text.png",
)
VIEWS_PER_PHOTO = 2


def photo_dir() -> Path:
    """scikit-image's bundled data folder (found without importing scikit-image)."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        raise Error("vocabtree demo needs scikit-image's bundled photos: pip install scikit-image")
    return Path(list(spec.submodule_search_locations)[0]) / "data"


def random_view(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The image through a random homography and a lighting change."""
    h, w = img.shape[:2]
    centre = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    angle = np.deg2rad(rng.uniform(-30, 30))
    s = rng.uniform(0.7, 1.2)
    rot = np.array([[s * np.cos(angle), -s * np.sin(angle), 0], [s * np.sin(angle), s * np.cos(angle), 0],
                    [0, 0, 1]])
    persp = np.eye(3)
    persp[2, :2] = rng.uniform(-4e-4, 4e-4, 2)
    shift = np.array([[1, 0, w / 2 + rng.uniform(-0.05, 0.05) * w],
                      [0, 1, h / 2 + rng.uniform(-0.05, 0.05) * h], [0, 0, 1]])
    hmat = shift @ persp @ rot @ centre
    view = cv2.warpPerspective(img, hmat, (w, h), borderMode=cv2.BORDER_REFLECT)
    f = view.astype(np.float32) / 255.0
    f = np.clip(rng.uniform(0.6, 1.3) * f ** rng.uniform(0.7, 1.4) + rng.uniform(-0.1, 0.1), 0, 1)
    f += rng.normal(0, 0.01, f.shape)
    return (np.clip(f, 0, 1) * 255).astype(np.uint8)


def make_views(work: Path, seed: int) -> tuple[list[str], list[tuple[str, str]]]:
    """Write the photos to ``work/database`` and two random views of each to ``work/queries``;
    returns the database paths and the (query, expected database image) pairs."""
    src = photo_dir()
    photos = [src / p for p in PHOTOS if (src / p).is_file()]
    if len(photos) < 4:
        raise Error(f"{src}: scikit-image's bundled photos not found")
    (work / "database").mkdir(parents=True, exist_ok=True)
    (work / "queries").mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    db_paths, queries = [], []
    for p in photos:
        img = decode(read_bytes(p), p, colour=True)  # the package's decoder: libpng stays quiet
        dst = work / "database" / (p.stem + ".png")
        cv2.imwrite(str(dst), img)
        db_paths.append(str(dst))
        for v in range(VIEWS_PER_PHOTO):
            q = work / "queries" / f"{p.stem}_view{v}.jpg"
            cv2.imwrite(str(q), random_view(img, rng), [cv2.IMWRITE_JPEG_QUALITY, 90])
            queries.append((str(q), str(dst)))
    return db_paths, queries


def run_demo(
    feature: str = "sift", seed: int = 0, as_json: bool = False, keep: str | None = None,
    show_progress: bool | None = None,
) -> int:
    """Build, query and score the demo database; print a ranked table; returns an exit status."""
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="vocabtree-demo-"))
    if keep and (work / "demo.vtdb").exists():
        shutil.rmtree(work / "demo.vtdb")
    try:
        db_paths, queries = make_views(work, seed)
        t0 = time.perf_counter()
        voc = Vocabulary.train(db_paths, TreeConfig(seed=seed), feature=FeatureConfig(kind=feature),
                               show_progress=show_progress)
        train_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        with Database.create(work / "demo.vtdb", voc) as db:
            db.add(db_paths, show_progress=show_progress)
            add_ms = (time.perf_counter() - t0) / len(db_paths) * 1e3
            rows: list[dict] = []
            times: list[float] = []
            for q, truth in queries:
                t = time.perf_counter()
                hits = db.query(q, top=len(db_paths))
                times.append(time.perf_counter() - t)
                rank = next((i + 1 for i, h in enumerate(hits) if h.path == truth), None)
                rows.append({"query": Path(q).name, "truth": Path(truth).name,
                             "top1": Path(hits[0].path).name if hits else None,
                             "score": hits[0].score if hits else 0.0, "rank": rank})
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    summary = {
        "database_images": len(db_paths), "queries": len(rows), "feature": feature,
        "words": voc.n_words, "depth": voc.depth,
        "top1_accuracy": round(float(np.mean([r["rank"] == 1 for r in rows])), 4),
        "mean_rank": round(float(np.mean([r["rank"] or len(db_paths) for r in rows])), 3),
        "train_s": round(train_s, 2), "add_ms_per_image": round(add_ms, 1),
        "query_ms_median": round(float(np.median(times)) * 1e3, 1),
    }
    if as_json:
        print(json.dumps({**summary, "results": rows}))
    else:
        _print_table(rows, summary, voc, work if keep else None)
    return 0


def _print_table(rows: list[dict], summary: dict, voc: Vocabulary, kept: Path | None) -> None:
    print(f"vocabtree demo: {summary['database_images']} photos from scikit-image, {len(rows)} queries "
          f"(each a random viewpoint + lighting change of one photo)\n")
    print(f"{'query':32s} {'expected':24s} {'top result':24s} {'score':>6s} {'rank':>4s}")
    for r in rows:
        mark = "ok" if r["rank"] == 1 else "MISS"
        print(f"{r['query']:32s} {r['truth']:24s} {r['top1'] or '-':24s} {r['score']:6.3f} "
              f"{r['rank'] or '-':>4}  {mark}")
    print(f"\ntop-1 accuracy {summary['top1_accuracy']:.1%}, mean rank of the right photo "
          f"{summary['mean_rank']}")
    print(f"vocabulary: {voc.n_words} words ({summary['feature']}, branching {voc.branching}, depth "
          f"{voc.depth}) trained in {summary['train_s']:.1f} s; add {summary['add_ms_per_image']:.0f} "
          f"ms/image; query {summary['query_ms_median']:.0f} ms/image (median, features included)")
    if kept is not None:
        print(f"images and database kept in {kept}")
