"""Every picture vocabtree draws: query results with their inlier matches (``show``), the loop
matrix of a sequence, evaluation plots. matplotlib is needed for the plots only."""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np

from .errors import Error, ImageError, describe
from .features import decode, read_bytes, to_gray8

#: Height in pixels of each drawn row; lines drawn per pair at most.
ROW_HEIGHT = 360
MAX_LINES = 150


def _load(path: str, height: int) -> tuple[np.ndarray, float]:
    """The image as BGR scaled to ``height``, and the scale; a gray panel when it is unreadable
    (verification needs no image, so a moved database image must not stop the drawing)."""
    try:
        img = cv2.cvtColor(to_gray8(decode(read_bytes(path), path)), cv2.COLOR_GRAY2BGR)
    except ImageError:
        panel = np.full((height, height * 4 // 3, 3), 96, np.uint8)
        cv2.putText(panel, "image not readable", (10, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    (255, 255, 255), 1, cv2.LINE_AA)
        return panel, 0.0
    s = height / img.shape[0]
    return cv2.resize(img, (max(1, round(img.shape[1] * s)), height),
                      interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR), s


def _caption(img: np.ndarray, text: str, y: int = 22) -> None:
    for colour, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(img, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, thick, cv2.LINE_AA)


def draw_results(query: str, hits: Sequence, out: str | os.PathLike, query_xy: np.ndarray | None = None,
         result_xy: Sequence[np.ndarray | None] = ()) -> None:
    """Write ``out`` (PNG): one row per hit, the query left, the result right, inlier matches as
    lines (green: verified, red: rejected). ``query_xy`` / ``result_xy`` are the keypoints the
    hits' inlier pairs index (the query's features and each result's stored keypoints)."""
    if not hits:
        raise Error(describe(query, "no results to draw"))
    qimg, qs = _load(query, ROW_HEIGHT)
    rows = []
    for rank, h in enumerate(hits, 1):
        rimg, rs = _load(h.path, ROW_HEIGHT)
        row = np.concatenate([qimg, rimg], axis=1)
        v = h.verification
        if v is not None and len(v.pairs) and qs and rs and query_xy is not None:
            rxy = result_xy[rank - 1]
            colour = (0, 200, 0) if v.verified else (0, 0, 230)
            step = max(1, len(v.pairs) // MAX_LINES)
            for i, j in v.pairs[::step]:
                a = tuple(int(round(c)) for c in (query_xy[i] + 0.5) * qs - 0.5)
                b = (rxy[j] + 0.5) * rs - 0.5
                b = (int(round(b[0])) + qimg.shape[1], int(round(b[1])))
                cv2.line(row, a, b, colour, 1, cv2.LINE_AA)
                cv2.circle(row, a, 2, colour, -1)
                cv2.circle(row, b, 2, colour, -1)
        label = f"#{rank}  id {h.id}  score {h.score:.3f}"
        if v is not None:
            label += (f"  {'verified' if v.verified else 'rejected'}: {v.inliers} inliers"
                      + (f" ({v.model})" if v.model else ""))
        _caption(row, label)
        _caption(row[:, qimg.shape[1]:], os.path.basename(h.path), ROW_HEIGHT - 10)
        rows.append(row)
    width = max(r.shape[1] for r in rows)
    canvas = np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows])
    try:
        written = cv2.imwrite(str(out), canvas)
    except cv2.error:
        written = False
    if not written:
        raise Error(describe(out, "cannot write the image (unknown extension or no such directory)"))


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise Error("--plot needs matplotlib: pip install 'vocabtree[plot]'") from None
    return plt


def _save(fig, out: str | os.PathLike) -> None:
    plt = _pyplot()
    try:
        fig.savefig(out)
    except (OSError, ValueError) as e:
        raise Error(describe(out, f"cannot write ({getattr(e, 'strerror', None) or e})")) from None
    finally:
        plt.close(fig)


def plot_loops(results: Sequence, out: str | os.PathLike) -> None:
    """The frames' similarity matrix (each row: a frame's scores against the frames it could
    match), with accepted loops marked, as a PNG (results kept with ``keep_scores``)."""
    plt = _pyplot()
    n = len(results)
    sim = np.full((n, n), np.nan, np.float32)
    for r in results:
        if r.scores is not None:
            sim[r.frame, : len(r.scores)] = np.where(np.isfinite(r.scores), r.scores, np.nan)
    fig, ax = plt.subplots(figsize=(6.5, 6), dpi=110)
    ax.imshow(sim, cmap="viridis", interpolation="nearest", origin="upper")
    loops = [r.loop for r in results if r.loop is not None]
    if loops:
        ax.scatter([lo.match for lo in loops], [lo.frame for lo in loops], s=14, c="red",
                   marker="x", label=f"{len(loops)} accepted loops")
        ax.legend(loc="lower left")
    ax.set(xlabel="earlier frame", ylabel="frame", title="bag-of-words similarity")
    fig.tight_layout()
    _save(fig, out)


def plot_evaluation(result: dict, out: str | os.PathLike) -> None:
    """Precision-recall curve (vpr) or per-query AP (other protocols) of an evaluation, as a PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    if "pr_curve" in result:
        ax.plot(result["pr_curve"]["recall"], result["pr_curve"]["precision"], marker=".")
        ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
               title=f"{result['protocol']}: top-1 precision-recall (AUC {result['pr_auc']:.3f})")
    else:
        aps = [q["ap"] for q in result["per_query"]]
        ax.bar(range(len(aps)), aps, width=1.0)
        ax.set(xlabel="query", ylabel="average precision", ylim=(0, 1.02),
               title=f"{result['protocol']}: per-query AP (mAP {result['map']:.3f})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, out)
