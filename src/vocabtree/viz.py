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


def _load(path: str | os.PathLike, height: int) -> tuple[np.ndarray, float, str | None]:
    """The image as BGR scaled to ``height``, its scale and None; or, when it is unreadable, a
    grey panel, 0 and the reason (verification needs no image, so a moved database image must not
    stop the drawing)."""
    try:
        img = cv2.cvtColor(to_gray8(decode(read_bytes(path), path)), cv2.COLOR_GRAY2BGR)
    except ImageError as e:
        panel = np.full((height, height * 4 // 3, 3), 96, np.uint8)
        cv2.putText(panel, "image not readable", (10, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    (255, 255, 255), 1, cv2.LINE_AA)
        return panel, 0.0, str(e)
    s = height / img.shape[0]
    return cv2.resize(img, (max(1, round(img.shape[1] * s)), height),
                      interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR), s, None


def _caption(img: np.ndarray, text: str, y: int = 22) -> None:
    for colour, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(img, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, thick, cv2.LINE_AA)


def draw_results(query: str, hits: Sequence, out: str | os.PathLike, query_xy: np.ndarray | None = None,
                 result_xy: Sequence[np.ndarray | None] = (),
                 files: Sequence[str | os.PathLike] | None = None) -> list[str]:
    """Write ``out``: one row per hit, the query left, the result right, inlier matches as
    lines (green: verified, red: rejected). ``query_xy`` / ``result_xy`` are the keypoints the
    hits' inlier pairs index (the query's features and each result's stored keypoints); ``files``
    are where the results' images are (default: their paths). Returns why images could not be
    read (they are drawn as grey panels)."""
    if not hits:
        raise Error(describe(query, "no results to draw"))
    qimg, qs, problem = _load(query, ROW_HEIGHT)
    unreadable = [problem] if problem else []
    rows = []
    for rank, h in enumerate(hits, 1):
        rimg, rs, problem = _load(files[rank - 1] if files else h.path, ROW_HEIGHT)
        unreadable += [problem] if problem else []
        row = np.concatenate([qimg, rimg], axis=1)
        v = h.verification
        rxy = result_xy[rank - 1] if rank <= len(result_xy) else None
        if v is not None and len(v.pairs) and qs and rs and query_xy is not None and rxy is not None:
            _draw_pairs(row, v, query_xy, rxy, qs, rs, qimg.shape[1])
        label = f"#{rank}  id {h.id}  score {h.score:.3f}"
        if v is not None:
            label += (f"  {'verified' if v.verified else 'rejected'}: {v.inliers} inliers"
                      + (f" ({v.model})" if v.model else "") + (f", affine view {v.view}" if v.view else ""))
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
    return unreadable


def _draw_pairs(row: np.ndarray, v, query_xy: np.ndarray, rxy: np.ndarray, qs: float, rs: float,
                offset: int) -> None:
    """Inlier correspondences as lines from the query (left) to the result (right, at ``offset``)."""
    colour = (0, 200, 0) if v.verified else (0, 0, 230)
    step = max(1, len(v.pairs) // MAX_LINES)
    for q, j in zip(v.query_points(query_xy)[::step], v.pairs[::step, 1], strict=True):
        a = tuple(int(round(c)) for c in (q + 0.5) * qs - 0.5)
        b = (rxy[j] + 0.5) * rs - 0.5
        b = (int(round(b[0])) + offset, int(round(b[1])))
        cv2.line(row, a, b, colour, 1, cv2.LINE_AA)
        cv2.circle(row, a, 2, colour, -1)
        cv2.circle(row, b, 2, colour, -1)


def check_plotting() -> None:
    """Raise :class:`Error` now, before any work, when the plots could not be drawn (no matplotlib)."""
    _pyplot()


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


def plot_loops(results: Sequence, out: str | os.PathLike, truth: dict[int, set[int]] | None = None,
               what: str = "bag-of-words score") -> None:
    """The frames' similarity matrix (each row: a frame's scores against the frames it could
    match), a colour bar, the accepted loops and (given ``truth``: frame -> true earlier frames)
    the true loops, as a PNG (results kept with ``keep_scores``)."""
    plt = _pyplot()
    n = max((r.frame for r in results), default=-1) + 1
    sim = np.full((n, n), np.nan, np.float32)
    position = [r.frame for r in results]  # database id -> input position
    for r in results:
        if r.scores is not None:
            k = len(r.scores)
            sim[r.frame, position[:k]] = np.where(np.isfinite(r.scores), r.scores, np.nan)
    fig, ax = plt.subplots(figsize=(7.2, 6), dpi=110)
    im = ax.imshow(sim, cmap="viridis", interpolation="nearest", origin="upper")
    fig.colorbar(im, ax=ax, label=what)
    if truth:
        pairs = [(j, f) for f, js in truth.items() for j in js if f < n]
        ax.scatter([p[0] for p in pairs], [p[1] for p in pairs], s=6, c="white", marker="s",
                   alpha=0.5, linewidths=0, label=f"{len(pairs)} true loop pairs")
    loops = [r.loop for r in results if r.loop is not None]
    if loops:
        ax.scatter([lo.match for lo in loops], [lo.frame for lo in loops], s=14, c="red",
                   marker="x", label=f"{len(loops)} accepted loops")
    if loops or truth:
        ax.legend(loc="lower left")
    ax.set(xlabel="earlier frame", ylabel="frame", title=f"{what}, frame against earlier frames")
    fig.tight_layout()
    _save(fig, out)


def plot_evaluation(result: dict, out: str | os.PathLike) -> None:
    """An evaluation as a PNG: the precision-recall curve (vpr), the rank and corner error of each
    image (homography sequences), or the AP of each query (the other protocols)."""
    plt = _pyplot()
    if result["protocol"] == "homography":
        fig = _plot_homography(plt, result)
    else:
        fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
        if "pr_curve" in result:
            ax.plot(result["pr_curve"]["recall"], result["pr_curve"]["precision"], marker=".",
                    label=f"single image (AUC {result['pr_auc']:.3f}, "
                          f"R@100P {result['recall@100%precision']:.2f})")
            seq = result.get("sequence")
            if seq:
                ax.plot(seq["pr_curve"]["recall"], seq["pr_curve"]["precision"], marker=".",
                        label=f"sequence of {seq['length']} (AUC {seq['pr_auc']:.3f}, "
                              f"R@100P {seq['recall@100%precision']:.2f})")
            ax.legend(loc="lower left")
            ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
                   title=f"{result['protocol']}: top-1 precision-recall")
        else:
            aps = [q["ap"] for q in result["per_query"]]
            ax.bar(range(len(aps)), aps, width=1.0)
            ax.set(xlabel="query", ylabel="average precision", ylim=(0, 1.02),
                   title=f"{result['protocol']}: per-query AP (mAP {result['map']:.3f})")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, out)


def _plot_homography(plt, result: dict):
    """Two panels over the sequence's images: the rank img1 gives each, and (with verification)
    the corner error of each verified homography ("not verified" where there is none)."""
    names = list(result["ranks"])
    ranks = [result["ranks"][n] or 0 for n in names]
    errors = result.get("corner_error", {})
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    a.bar(names, ranks, color="tab:blue")
    a.set(ylabel="rank for img1 (1 = first)", title="retrieval rank", ylim=(0, max(ranks + [1]) + 1))
    if errors:
        vals = [errors.get(n) for n in names]
        b.bar(names, [v if v is not None else 0 for v in vals], color="tab:green")
        for x, v in enumerate(vals):
            b.text(x, (v or 0) + 0.05, "not verified" if v is None else f"{v:.2f}", ha="center",
                   fontsize=8)
        b.set(ylabel="mean corner error (px)", title="verified homography vs ground truth")
    else:
        b.text(0.5, 0.5, "run with --verify for corner errors", ha="center", va="center",
               transform=b.transAxes)
        b.set_axis_off()
    for ax in (a, b):
        ax.grid(alpha=0.3, axis="y")
    return fig
