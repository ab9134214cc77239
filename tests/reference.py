"""Pure-NumPy definitions of the numba kernels in :mod:`vocabtree.kernels`.

They are slow and simple on purpose: the tests run both on random data and compare.
"""

from __future__ import annotations

import numpy as np

from vocabtree.index.postings import Postings, Segment
from vocabtree.kernels import BHATTACHARYYA, CHI2, KL, L1

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)


def distances(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, k) squared Euclidean (float rows) or Hamming (uint8 rows) distances."""
    if x.dtype == np.uint8:
        return _POPCOUNT[np.bitwise_xor(x[:, None, :], c[None, :, :])].sum(axis=2)
    return ((x[:, None, :].astype(np.float64) - c[None, :, :]) ** 2).sum(axis=2)


def descend(x, centres, first_child, n_children, word_of) -> np.ndarray:
    """Reference of ``kernels.descend``."""
    node = np.zeros(len(x), dtype=np.int64)
    while True:
        active = np.nonzero(n_children[node] > 0)[0]
        if len(active) == 0:
            return word_of[node].astype(np.int32)
        for i in active:
            kids = np.arange(first_child[node[i]], first_child[node[i]] + n_children[node[i]])
            node[i] = kids[np.argmin(distances(x[i : i + 1], centres[kids])[0])]


def descend_beam(x, centres, first_child, n_children, word_of, beam) -> np.ndarray:
    """Reference of ``kernels.descend_beam``: expand the ``beam`` nearest nodes per level."""
    out = np.empty(len(x), dtype=np.int32)
    for i in range(len(x)):
        front = [(0.0, 0)]
        while any(n_children[n] > 0 for _, n in front):
            cand = []
            for d, n in front:
                if n_children[n] == 0:
                    cand.append((d, n))
                    continue
                kids = np.arange(first_child[n], first_child[n] + n_children[n])
                dist = distances(x[i : i + 1], centres[kids])[0].astype(np.float32)
                cand.extend(zip(dist.tolist(), kids.tolist(), strict=True))
            front = sorted(cand)[:beam]
        out[i] = word_of[min(front)[1]]
    return out


def kmeans_one(x: np.ndarray, k: int, max_iter: int, tol: float, u: np.ndarray):
    """Reference of one segment of ``kmeans_segments_l2`` / ``_hamming``: (centres, labels)."""
    binary = x.dtype == np.uint8
    n = len(x)
    chosen = [min(int(u[0] * n), n - 1)]
    dmin = distances(x, x[chosen[0] : chosen[0] + 1])[:, 0].astype(np.float64) ** (2 if binary else 1)
    while len(chosen) < k and dmin.sum() > 0:
        cum = np.cumsum(dmin)
        ok = np.nonzero((cum > u[len(chosen)] * dmin.sum()) & (dmin > 0))[0]
        pick = ok[0] if len(ok) else np.nonzero(dmin > 0)[0][-1]
        chosen.append(pick)
        d = distances(x, x[pick : pick + 1])[:, 0].astype(np.float64) ** (2 if binary else 1)
        dmin = np.minimum(dmin, d)
    c = x[chosen].copy()
    kc = len(c)
    limit = 0.0 if binary else tol * ((x - x.mean(axis=0)) ** 2).sum() / n
    labels = np.full(n, -1)
    for _ in range(max_iter):
        d = distances(x, c)
        new = np.argmin(d, axis=1)
        dist = d[np.arange(n), new].astype(np.float64)
        if np.array_equal(new, labels):
            return c, labels
        labels = new
        counts = np.bincount(labels, minlength=kc)
        for j in range(kc):  # empty-cluster repair
            if counts[j] == 0:
                cand = np.nonzero(counts[labels] > 1)[0]
                if len(cand) == 0:
                    break
                far = cand[np.argmax(dist[cand])]
                counts[labels[far]] -= 1
                labels[far] = j
                counts[j] = 1
                dist[far] = 0.0
                c[j] = x[far]
        old = c.copy()
        for j in np.nonzero(counts)[0]:
            members = x[labels == j]
            if binary:
                bits = np.unpackbits(members, axis=1).sum(axis=0)
                c[j] = np.packbits((2 * bits > len(members)).astype(np.uint8))
            else:
                c[j] = (members.astype(np.float64).sum(axis=0) / len(members)).astype(np.float32)
        if binary:
            if np.array_equal(old, c):
                break
        elif ((c.astype(np.float64) - old) ** 2).sum(axis=1).max() <= limit:
            break
    labels = np.argmin(distances(x, c), axis=1)
    return c, labels


def build_csr(keys, ids, counts, n_keys):
    """Reference of ``build_csr``: stable sort of postings by key."""
    order = np.argsort(keys, kind="stable")
    offsets = np.zeros(n_keys + 1, dtype=np.int64)
    np.add.at(offsets, keys + 1, 1)
    return np.cumsum(offsets), ids[order], counts[order]


def expand(offsets, ids, counts, base, n_words, chunk):
    """Reference of ``expand``: key ``k`` is word ``k % n_words`` of chunk ``k // n_words``."""
    keys = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    return keys % n_words, base + (keys // n_words) * chunk + ids.astype(np.int64), counts


def expand_dense(words, dense, first):
    """Reference of ``expand_dense``: the non-zero cells, by term then image."""
    rows, cols = np.nonzero(dense)
    return words[rows], first + cols.astype(np.int64), dense[rows, cols].astype(np.uint32)


def vote(n_images, starts, ends, firsts, qw, gw, ids, counts, img_scale, use_count, kind):
    """Reference of ``vote``: the summed per-image score terms (float64)."""
    acc = np.zeros(n_images)
    for s, e, f, q, g in zip(starts, ends, firsts, qw, gw, strict=True):
        j = f + ids[s:e].astype(np.int64)
        d = (g * counts[s:e].astype(np.float64) if use_count else np.full(e - s, g)) * img_scale[j]
        if kind == L1:
            term = np.minimum(q, d)
        elif kind == CHI2:
            term = q * d / (q + d)
        elif kind == KL:
            term = q * (np.log(np.finfo(np.float32).eps) - np.log(d))
        elif kind == BHATTACHARYYA:
            term = np.sqrt(q * d)
        else:
            term = q * d
        np.add.at(acc, j, term)
    return acc


def dense_scores(db_bows, q_bow, n_words: int, weighting: str, score: str) -> np.ndarray:
    """Brute-force definition of every score on dense vectors (see vocabtree.index.scores)."""
    n = len(db_bows)

    def dense(bow):
        v = np.zeros(n_words)
        v[bow[0]] = bow[1]
        return v

    c = np.array([dense(b) for b in db_bows])
    qc = dense(q_bow)
    df = (c > 0).sum(axis=0)
    idf = np.maximum(np.log(max(n, 1) / np.maximum(df, 1)), 1e-3)
    counted = weighting in ("tf-idf", "tf")
    g = idf if weighting in ("tf-idf", "idf") else np.ones(n_words)
    d = (c if counted else (c > 0)) * g
    q = (qc if counted else (qc > 0)) * g
    if score == "l2":
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        q /= np.linalg.norm(q)
    elif score == "dot":
        if counted:
            d /= c.sum(axis=1, keepdims=True)
            q /= qc.sum()
    else:
        d /= d.sum(axis=1, keepdims=True)
        q /= q.sum()
    if score == "l1":
        return 1 - 0.5 * np.abs(q - d).sum(axis=1)
    if score == "l2":
        return 1 - np.linalg.norm(q - d, axis=1) / np.sqrt(2)
    if score == "chi2":
        s = q + d
        terms = np.where(s > 0, (q - d) ** 2 / np.where(s > 0, s, 1), 0)
        return 1 - 0.5 * terms.sum(axis=1)
    if score == "kl":
        eps = np.finfo(np.float32).eps
        safe = np.where(d > 0, d, eps)
        qq = np.where(q > 0, q, 1)
        return 1 - np.where(q > 0, q * np.log(qq / safe), 0).sum(axis=1)
    if score == "bhattacharyya":
        return np.sqrt(q * d).sum(axis=1)
    own = float((q * q).sum())
    return (q * d).sum(axis=1) / (own if own > 0 else 1.0)


def margin_distances(m, codes):
    """Definition of the margin distance of float margins ``m (nq, 64 k)`` to uint64 codes
    ``(nd, k)``: the sum of ``|m|`` over the bits whose sign the code does not share."""
    bits = np.unpackbits(np.ascontiguousarray(codes).view(np.uint8), axis=1, bitorder="little").astype(bool)
    wrong = (m[:, None, :] > 0) != bits[None, :, :]
    return (np.abs(m).astype(np.float64)[:, None, :] * wrong).sum(axis=2)


def match(qd, qnode, dd, dnode, ratio, binary):
    """Definition of :func:`vocabtree.kernels.match` by dense distances.

    ``ratio`` compares distances as the kernels do: squared distances for float rows, bit counts
    for binary rows, margin distances for float rows against uint64 codes. Returns (query index,
    database index) pairs sorted by (query node, query id).
    """
    if dd.dtype == np.uint64 and qd.dtype != np.uint64:
        dist = margin_distances(qd, dd).astype(np.float32)
    elif binary:
        bits = np.unpackbits(qd[:, None, :] ^ dd[None, :, :], axis=2)
        dist = bits.sum(axis=2).astype(np.float32)
    else:
        dist = distances(qd.astype(np.float32), dd.astype(np.float32)).astype(np.float32)
    same = qnode[:, None] == dnode[None, :]
    dist = np.where(same, dist, np.inf)
    pairs = []
    for i in range(len(qd)):
        row = dist[i]
        if not np.isfinite(row).any():
            continue
        j = int(np.argmin(row))  # ties: lowest index
        second = np.partition(row, 1)[1] if len(row) > 1 else np.inf
        if not row[j] < ratio * second:
            continue
        col = dist[:, j]
        if int(np.argmin(col)) == i:
            pairs.append((int(qnode[i]), i, j))
    pairs.sort()
    return (np.array([p[1] for p in pairs], np.int64), np.array([p[2] for p in pairs], np.int64))


def hamming_votes(qnode, qbits, images, weight, max_distance, sigma):
    """Definition of the Hamming embedding similarity sums (:func:`vocabtree.kernels.hamming_votes`)
    by dense distances: ``images`` is a list of (nodes, bits) in any order."""
    out = []
    qb = np.unpackbits(qbits.view(np.uint8).reshape(-1, 8), axis=1)
    for dnode, dbits in images:
        db = np.unpackbits(dbits.view(np.uint8).reshape(-1, 8), axis=1)
        h = (qb[:, None, :] != db[None, :, :]).sum(axis=2)
        ok = (qnode[:, None] == dnode[None, :]) & (h <= max_distance)
        w = weight[qnode][:, None] * np.exp(-(h.astype(np.float64) ** 2) / sigma**2)
        out.append(float(np.where(ok, w, 0.0).sum()))
    return np.array(out)


def row_sums(weight, rows, values, sizes):
    """Reference of ``row_sums``: each image's ``weight[row] * value`` summed (NumPy's bincount,
    which adds in feature order)."""
    owner = np.repeat(np.arange(len(sizes)), sizes)
    return np.bincount(owner, weights=weight[rows] * values, minlength=len(sizes))


# --------------------------------------------------------------------------- DBoW2 / DBoW3

def dbow_word(tree: dict, desc: np.ndarray) -> int:
    """DBoW3's ``transform`` of one descriptor on a tree given as DBoW holds it (``children``:
    node id -> ordered child ids, ``descriptor``, ``word_id``): the first nearest child wins;
    Hamming distance for bytes, float32 squared differences summed in float64 and truncated
    to an integer for floats."""
    node = 0
    while tree["children"].get(node):
        best, best_d = None, None
        for c in tree["children"][node]:
            other = tree["descriptor"][c]
            if desc.dtype == np.uint8:
                dist = int(_POPCOUNT[np.bitwise_xor(desc, other)].sum())
            else:
                terms = (desc - other) * (desc - other)  # float32 arithmetic
                total = 0.0
                for t in terms.tolist():
                    total += t
                dist = int(total)
            if best_d is None or dist < best_d:
                best, best_d = c, dist
        node = best
    return tree["word_id"][node]


def dbow_bow(tree: dict, descriptors: np.ndarray, weighting: int, scoring: int) -> dict[int, float]:
    """DBoW's BowVector, written as its C++ (a sorted map, added to feature by feature)."""
    v: dict[int, float] = {}
    for desc in descriptors:
        w_id = dbow_word(tree, desc)
        w = tree["weight"][tree["word_node"][w_id]]
        if w <= 0:
            continue
        if weighting in (0, 1):
            v[w_id] = v.get(w_id, 0.0) + w
        elif w_id not in v:
            v[w_id] = w
    must = scoring != 5
    if weighting in (0, 1) and v and not must:
        v = {k: x / len(v) for k, x in v.items()}
    if must:
        norm = 0.0
        for k in sorted(v):
            norm += abs(v[k]) if scoring != 1 else v[k] * v[k]
        if scoring == 1:
            norm = norm ** 0.5
        if norm > 0:
            v = {k: x / norm for k, x in v.items()}
    return dict(sorted(v.items()))


# --------------------------------------------------------------------------- FAB-MAP

def chow_liu_parents(x: np.ndarray, a: float, root: int) -> np.ndarray:
    """Reference of ``kernels.chow_liu_tree``: the pairwise mutual information of the binary
    columns of ``x`` (each cell of a pair's 2 x 2 table smoothed by ``a``) written out, then
    Prim's maximum spanning tree from ``root``, ties to the lowest index: (parents, the
    information matrix)."""
    n_frames, n = x.shape
    norm = n_frames + 4 * a
    mi = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            total = 0.0
            for vi in (0, 1):
                for vj in (0, 1):
                    pxy = (np.sum((x[:, i] == vi) & (x[:, j] == vj)) + a) / norm
                    px = (np.sum(x[:, i] == vi) + 2 * a) / norm
                    py = (np.sum(x[:, j] == vj) + 2 * a) / norm
                    total += pxy * np.log(pxy / (px * py))
            mi[i, j] = total
    parent = np.full(n, -1)
    inside = {root}
    while len(inside) < n:
        best = max((mi[u, v], -v, u) for u in sorted(inside) for v in range(n) if v not in inside)
        _, v, u = best
        parent[-v] = u
        inside.add(-v)
    return parent, mi


def fabmap_log_likelihood(query: np.ndarray, place: np.ndarray, parent, marginal, seen, unseen,
                          p_detect: float, p_false: float) -> float:
    """FAB-MAP 1.0's log p(Z | L) summed over every word, written as the paper states it."""
    total = 0.0
    for q in range(len(query)):
        z = bool(query[q])
        zp = bool(query[parent[q]]) if parent[q] >= 0 else False
        cond = seen[q] if zp else unseen[q]
        pz = {True: marginal[q], False: 1 - marginal[q]}
        pc = {True: cond, False: 1 - cond}
        lik = 0.0
        for e, pd in ((True, p_detect), (False, p_false)):
            pdet = {True: pd, False: 1 - pd}
            alpha = pz[z] * pdet[not z] * pc[not z]
            beta = pz[not z] * pdet[z] * pc[z]
            g = 1 / (1 + alpha / beta)
            saw = bool(place[q])
            l1 = p_detect if saw else 1 - p_detect
            l0 = p_false if saw else 1 - p_false
            pe = l1 * marginal[q] / (l1 * marginal[q] + l0 * (1 - marginal[q]))
            lik += (pe if e else 1 - pe) * g
        total += np.log(lik)
    return total


# --------------------------------------------------------------------------- verification shapes


def similarity_votes(p, r, log_scale, rotation, hypotheses, tol_sq, tol_rotation, tol_log_scale):
    """Definition of :func:`vocabtree.kernels.similarity_votes`: for each hypothesis m, the
    similarity x -> s R(theta) (x - p_m) + r_m of its scale and rotation, and the matches it maps
    within the tolerance whose own rotation and log scale agree with it."""
    out = []
    for m in hypotheses:
        s, t = np.exp(log_scale[m]), rotation[m]
        a = s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        e = ((p - p[m]) @ a.T + r[m] - r) ** 2
        da = np.abs((rotation - t + np.pi) % (2 * np.pi) - np.pi)
        same = np.abs(log_scale - log_scale[m]) <= tol_log_scale
        ok = (e.sum(axis=1) <= tol_sq) & (da <= tol_rotation) & same
        out.append(int(ok.sum()))
    return np.array(out, np.int64)


def best_similarity(p, r, log_scale, rotation, max_hypotheses, tol_sq, tol_rotation, tol_log_scale):
    """Definition of :func:`vocabtree.kernels.best_similarity`: hypotheses spread over the matches
    of known shape by ``np.linspace``, the first with most votes, and its consensus."""
    known = np.flatnonzero(np.isfinite(log_scale) & np.isfinite(rotation))
    if len(known) == 0:
        return np.ones(len(p), bool), -1
    spread = np.linspace(0, len(known) - 1, min(len(known), max_hypotheses)).astype(np.int64)
    hyps = known[np.unique(spread)]
    ok = np.isfinite(log_scale) & np.isfinite(rotation)
    votes = similarity_votes(p, r, np.where(ok, log_scale, 1e9), np.where(ok, rotation, 0.0), hyps,
                             tol_sq, tol_rotation, tol_log_scale)
    m = int(hyps[np.argmax(votes)])
    s, t = np.exp(log_scale[m]), rotation[m]
    e = (p - p[m]) @ (s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])).T + r[m] - r
    with np.errstate(invalid="ignore"):
        turned = np.abs((rotation - t + np.pi) % (2 * np.pi) - np.pi) <= tol_rotation
        scaled = np.abs(log_scale - log_scale[m]) <= tol_log_scale
    return ((e**2).sum(axis=1) <= tol_sq) & turned & scaled, m


# --------------------------------------------------------------------------- homographies


def _transfer_sq(h, p, r):
    q = np.c_[p, np.ones(len(p))] @ h.T
    return ((q[:, :2] / q[:, 2:] - r) ** 2).sum(axis=1)


def local_similarity(h, p):
    """Log scale change and rotation of homography ``h`` at points ``p``: its Jacobian
    J = (H[:2, :2] - x' h3[:2]) / w, as sqrt|det J| and the angle of its rotation part."""
    q = np.c_[p, np.ones(len(p))] @ h.T
    w = q[:, 2]
    u, v = q[:, 0] / w, q[:, 1] / w
    j00, j01 = (h[0, 0] - u * h[2, 0]) / w, (h[0, 1] - u * h[2, 1]) / w
    j10, j11 = (h[1, 0] - v * h[2, 0]) / w, (h[1, 1] - v * h[2, 1]) / w
    return 0.5 * np.log(np.abs(j00 * j11 - j01 * j10)), np.arctan2(j10 - j01, j00 + j11)


def homography_check(h, p, r, log_scale, rotation, tol_rotation, tol_log_scale):
    """Definition of :func:`vocabtree.kernels.homography_check`: a quarter of the forward and
    backward squared transfer errors, and the agreement of each match's shape with the local
    similarity of ``h`` (unknown shapes agree)."""
    e2 = (_transfer_sq(h, p, r) + _transfer_sq(np.linalg.inv(h), r, p)) / 4
    ls, rot = local_similarity(h, p)
    with np.errstate(invalid="ignore"):
        ok = (np.abs((rotation - rot + np.pi) % (2 * np.pi) - np.pi) <= tol_rotation) \
            & (np.abs(log_scale - ls) <= tol_log_scale)
    return e2, ok | ~(np.isfinite(log_scale) & np.isfinite(rotation))


def fit_homography(p, r):
    """Definition of :func:`vocabtree.kernels.fit_homography`: the homography minimising the
    algebraic error of Hartley-normalised points, by a singular value decomposition."""
    def normaliser(x):
        c = x.mean(axis=0)
        s = np.sqrt(2) / np.sqrt(((x - c) ** 2).sum(axis=1)).mean()
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])
    tp, tr = normaliser(p), normaliser(r)
    x = np.c_[p, np.ones(len(p))] @ tp.T
    u = np.c_[r, np.ones(len(r))] @ tr.T
    zero = np.zeros((len(p), 3))
    a = np.r_[np.c_[-x, zero, u[:, :1] * x], np.c_[zero, -x, u[:, 1:2] * x]]
    h = np.linalg.inv(tr) @ np.linalg.svd(a)[2][-1].reshape(3, 3) @ tp
    return h / h[2, 2]


def merge(segments, alive: np.ndarray, n_words: int):
    """One segment holding the postings of live images from ``segments``, in order.

    Segments hold ascending id ranges, and within a segment a term's postings are in one
    form, narrow or dense (each expanding in ascending ids), besides the wide ones: the
    narrow and dense postings, concatenated segment by segment, are in order for the (stable)
    counting sort; so are the wide ones, apart."""

    def live(parts: list[Postings]) -> Postings:
        words, images, counts = (np.concatenate([p[i] for p in parts]) for i in range(3))
        keep = alive[images]
        return words[keep], images[keep], counts[keep]

    main = live([p for s in segments for p in (s.expand(n_words), s.expand_dense())])
    wides = [s.wide.expand(n_words) for s in segments if s.wide is not None]
    wide = live(wides) if wides else None
    ids = np.concatenate([main[1]] + ([wide[1]] if wide else []))
    base = int(ids.min()) if len(ids) else 0
    if wide is None or not len(wide[0]):
        return Segment.from_postings(*main, n_words, base=base)
    words, images, counts = (np.concatenate([m, w]) for m, w in zip(main, wide, strict=True))
    order = np.lexsort((images, words))  # rare: only segments holding counts above 255
    return Segment.from_postings(words[order], images[order], counts[order], n_words, base=base)


def sequence_paths(history: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """kernels.sequence_paths: the mean of each straight path back from every reference frame."""
    n, r = history.shape
    out = np.zeros((len(speeds), r))
    ends = np.arange(r)
    for a, v in enumerate(speeds):
        for k in range(n):
            i = np.floor(ends - v * k + 0.5).astype(np.int64)
            ok = (i >= 0) & (i < r)
            out[a, ok] += history[k, i[ok]]
    return out / n


def guided_match(proj, dxy, radius, dist, same, ratio):
    """kernels.guided_match by dense arrays: ``dist`` (nq, nd) the descriptor distances, ``same``
    (nq, nd) whether a pair may match (its nodes); each query feature's nearest candidate within
    ``radius`` of its projection passing the ratio test (a lone one passes), each candidate kept
    by its nearest such query feature."""
    near = ((dxy[None, :, :] - proj[:, None, :]) ** 2).sum(axis=2) <= radius * radius
    d = np.where(near & same & np.isfinite(proj).all(axis=1)[:, None], dist, np.inf).astype(np.float32)
    pick = np.full(len(proj), -1)
    best = np.full(len(proj), np.inf, np.float32)
    for i in range(len(proj)):
        row = d[i]
        if not np.isfinite(row).any():
            continue
        j = int(np.argmin(row))
        second = np.partition(row, 1)[1] if len(row) > 1 else np.inf
        if not np.isfinite(second) or row[j] < ratio * second:
            pick[i], best[i] = j, row[j]
    keep = [i for i in range(len(proj)) if pick[i] >= 0
            and i == min((k for k in range(len(proj)) if pick[k] == pick[i]), key=lambda k: (best[k], k))]
    return np.array(keep, np.int64), pick[keep].astype(np.int64)


def _transfer(h: np.ndarray, p: np.ndarray) -> np.ndarray:
    w = p @ h[:, :2].T + h[:, 2]
    return w[:, :2] / w[:, 2:]


def symmetric_fit(h: np.ndarray, p: np.ndarray, r: np.ndarray, iterations: int = 10) -> np.ndarray:
    """kernels.symmetric_fit: Levenberg-Marquardt on the symmetric transfer error from ``h`` over
    its 8 free entries, forward-difference Jacobian, the same steps and damping."""
    if len(p) < 8:
        return h
    x = (h / h[2, 2]).ravel()[:8].astype(np.float64)

    def residuals(x: np.ndarray) -> np.ndarray | None:
        m = np.append(x, 1.0).reshape(3, 3)
        if abs(np.linalg.det(m)) < 1e-12:
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.concatenate(((_transfer(m, p) - r).ravel(), (_transfer(np.linalg.inv(m), r) - p).ravel()))
        return e if np.isfinite(e).all() else None

    e, damping = residuals(x), 1e-3
    if e is None:
        return h
    cost = float(e @ e)
    for _ in range(iterations):
        steps = 1e-6 * np.maximum(np.abs(x), 1e-3)
        cols = [residuals(x + np.eye(8)[k] * steps[k]) for k in range(8)]
        if any(c is None for c in cols):
            break
        jac = np.stack([(c - e) / steps[k] for k, c in enumerate(cols)], axis=1)
        a, g = jac.T @ jac, jac.T @ e
        while damping < 1e6:
            dx = np.linalg.solve(a + damping * np.diag(np.diag(a) + 1e-12), -g)
            new = residuals(x + dx)
            if new is not None and float(new @ new) < cost:
                settled = float(new @ new) > cost * (1 - 1e-6)
                x, e, cost, damping = x + dx, new, float(new @ new), damping / 10
                if settled:
                    return np.append(x, 1.0).reshape(3, 3)
                break
            damping *= 10
        else:
            break
    return np.append(x, 1.0).reshape(3, 3)


def loop_paths(history: list[np.ndarray], n_old: int, velocities) -> np.ndarray:
    """kernels.loop_paths (rows given as a list, newest first): each speed's mean along its path
    ending at every old frame, -inf where a step leaves its row; the best speed wins."""
    best = np.full(n_old, -np.inf)
    ends = np.arange(n_old)
    for v in velocities:
        total = np.zeros(n_old)
        ok = np.ones(n_old, bool)
        for t, z in enumerate(history):
            j = np.rint(ends - v * t).astype(np.int64)
            valid = (j >= 0) & (j < len(z))
            ok &= valid
            total[valid] += z[j[valid]]
        best = np.maximum(best, np.where(ok, total / len(history), -np.inf))
    return best
