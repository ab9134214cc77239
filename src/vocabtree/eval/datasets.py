"""Dataset layouts for evaluation: UKBench, images in named groups (the shared ``landmarks``),
INRIA Holidays, Oxford/Paris, two-traversal VPR and homography sequences (Oxford-affine,
HPatches), each turned into a :class:`Benchmark`."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FormatError, ParameterError, describe
from ..features import list_images


@dataclass
class Benchmark:
    """A dataset laid out for evaluation. ``relevant``/``junk`` index into ``database``."""

    name: str
    database: list[str]
    queries: list[str]
    relevant: list[set[int]]
    junk: list[set[int]] = field(default_factory=list)
    boxes: list[tuple[float, float, float, float] | None] = field(default_factory=list)
    #: homography layout: true homography from the query to a database image, by database index
    homographies: dict[int, np.ndarray] = field(default_factory=dict)


_UKB = re.compile(r"ukbench(\d+)\.\w+$", re.IGNORECASE)


def ukbench(root: str | os.PathLike, distractors: Sequence[str | os.PathLike] = ()) -> Benchmark:
    """UKBench: ``ukbenchNNNNN.jpg``, group NNNNN // 4; every UKBench image queries (itself included)."""
    ukb = [p for p in list_images([root]) if _UKB.search(p)]
    if not ukb:
        raise FormatError(describe(root, "no ukbenchNNNNN images found"))
    extra = list_images(distractors)
    group = [int(m.group(1)) // 4 for p in ukb if (m := _UKB.search(p))]
    members: dict[int, set[int]] = {}
    for i, g in enumerate(group):
        members.setdefault(g, set()).add(i)
    return Benchmark("ukbench", ukb + extra, ukb, [members[g] for g in group])


def groups(root: str | os.PathLike, gt_file: str | os.PathLike,
           distractors: Sequence[str | os.PathLike] = ()) -> Benchmark:
    """Images in groups: ``gt_file`` maps each file name under ``root`` to its group (JSON
    ``{"name.jpg": "group", ...}``); every such image queries, the others of its group are
    relevant, the query itself is junk (it is in the database). ``distractors`` join the
    database only."""
    try:
        gt = json.loads(Path(gt_file).read_text())
        if not isinstance(gt, dict):
            raise ValueError("not an object of file name -> group")
    except (OSError, ValueError) as e:
        raise FormatError(describe(gt_file, f"cannot read ground truth ({e})")) from None
    imgs = [p for p in list_images([root]) if Path(p).name in gt]
    if not imgs:
        raise FormatError(describe(root, f"none of the images {gt_file} names is here"))
    extra = list_images(distractors)
    group = [str(gt[Path(p).name]) for p in imgs]
    relevant = [{j for j, h in enumerate(group) if h == g and j != i} for i, g in enumerate(group)]
    return Benchmark("groups", imgs + extra, imgs, relevant, [{i} for i in range(len(imgs))])


def holidays(root: str | os.PathLike) -> Benchmark:
    """INRIA Holidays: ``NNNNNN.jpg``; block = NNNNNN // 100; the first image of a block queries,
    the others of its block are relevant; the query itself is junk (it is in the database)."""
    imgs = sorted((p for p in list_images([root]) if re.fullmatch(r"\d+", Path(p).stem)),
                  key=lambda p: int(Path(p).stem))
    if not imgs:
        raise FormatError(describe(root, "no Holidays images (NNNNNN.jpg) found"))
    ids = [int(Path(p).stem) for p in imgs]
    blocks: dict[int, list[int]] = {}
    for i, n in enumerate(ids):
        blocks.setdefault(n // 100, []).append(i)
    queries, relevant, junk = [], [], []
    for members in blocks.values():
        q = members[0]
        queries.append(imgs[q])
        relevant.append(set(members[1:]))
        junk.append({q})
    return Benchmark("holidays", imgs, queries, relevant, junk)


def oxford(root: str | os.PathLike, gt_dir: str | os.PathLike) -> Benchmark:
    """Oxford5k / Paris6k: ``NAME_query.txt`` holds ``image x0 y0 x1 y1`` (image name may carry an
    ``oxc1_`` prefix); relevant = ``_good`` + ``_ok``; ``_junk`` ignored. The query is its box."""
    imgs = list_images([root])
    index = {Path(p).stem: i for i, p in enumerate(imgs)}
    gt_dir = Path(gt_dir)
    qfiles = sorted(gt_dir.glob("*_query.txt"))
    if not qfiles:
        raise FormatError(describe(gt_dir, "no *_query.txt ground-truth files"))

    def names(path: Path) -> set[int]:
        if not path.exists():
            return set()
        return {index[n] for n in path.read_text().split() if n in index}

    queries, relevant, junk = [], [], []
    boxes: list[tuple[float, float, float, float] | None] = []
    for qf in qfiles:
        base = qf.name[: -len("_query.txt")]
        fields = qf.read_text().split()
        name = re.sub(r"^oxc1_", "", fields[0])
        if name not in index:
            raise FormatError(describe(qf, f"query image {name!r} not under {root}"))
        queries.append(imgs[index[name]])
        x0, y0, x1, y1 = (float(v) for v in fields[1:5])
        boxes.append((x0, y0, x1, y1))
        relevant.append(names(gt_dir / f"{base}_good.txt") | names(gt_dir / f"{base}_ok.txt"))
        junk.append(names(gt_dir / f"{base}_junk.txt"))
    return Benchmark("oxford", imgs, queries, relevant, junk, boxes)


def vpr(ref: str | os.PathLike, query: str | os.PathLike, gt_file: str | os.PathLike) -> Benchmark:
    """Two traversals: database ``ref``, queries ``query``; ``gt_file`` maps a query's integer file
    stem to the integer stems of its matching ref images (``{"k": [j, ...]}``)."""
    refs, qs = list_images([ref]), list_images([query])
    try:
        raw = json.loads(Path(gt_file).read_text())
        gt = {int(k): {int(j) for j in v} for k, v in (raw.items() if isinstance(raw, dict) else raw)}
    except (OSError, ValueError, TypeError) as e:
        raise FormatError(describe(gt_file, f"cannot read ground truth ({e})")) from None
    ref_index = {int(Path(p).stem): i for i, p in enumerate(refs)}
    keep = [q for q in qs if int(Path(q).stem) in gt]
    relevant = [{ref_index[j] for j in gt[int(Path(q).stem)] if j in ref_index} for q in keep]
    return Benchmark("vpr", refs, keep, relevant)


def traversed(protocol: Benchmark, reverse: bool = False, every: int = 1) -> Benchmark:
    """The query traversal of a two-traversal protocol driven another way: every ``every``-th frame
    (a faster pass, or a lower frame rate), and with ``reverse`` backwards along the route."""
    if every < 1:
        raise ParameterError(f"every must be >= 1 (got {every})")
    keep = list(range(len(protocol.queries)))[::every]
    if reverse:
        keep.reverse()
    return Benchmark(protocol.name, protocol.database, [protocol.queries[i] for i in keep],
                    [protocol.relevant[i] for i in keep])


def homography(seq: str | os.PathLike) -> Benchmark:
    """Oxford-affine (``img1..imgN`` + ``H1toNp``) or HPatches (``1..N.ppm`` + ``H_1_N``) sequence:
    database = all images, query = the first; relevant = the others, ranked without the query."""
    seq = Path(seq)
    imgs = list_images([seq])
    first = [p for p in imgs if Path(p).stem in ("img1", "1")]
    if not first:
        raise FormatError(describe(seq, "no img1 / 1 image (Oxford-affine or HPatches layout)"))
    q = imgs.index(first[0])
    truth = {}
    for i, p in enumerate(imgs):
        stem = Path(p).stem
        name = f"H1to{stem[3:]}p" if stem.startswith("img") else f"H_1_{stem}"
        if i != q and (seq / name).is_file():
            try:
                truth[i] = np.loadtxt(seq / name).reshape(3, 3)
            except ValueError:
                raise FormatError(describe(seq / name, "not a 3x3 matrix of numbers")) from None
    return Benchmark("homography", imgs, [imgs[q]], [set(range(len(imgs))) - {q}], junk=[{q}],
                    homographies=truth)
