"""Geometric models from matches: similarity hypotheses from single correspondences, homography
fits and checks, and the symmetric transfer error refinement.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def similarity_votes(p, r, log_scale, rotation, hypotheses, tol_sq, tol_rotation, tol_log_scale):
    """Philbin et al.'s hypotheses from single correspondences: for each match ``m`` of
    ``hypotheses``, the similarity it defines (scale ``exp(log_scale[m])``, ``rotation[m]``
    radians, ``p[m] -> r[m]``) and how many matches it maps within ``sqrt(tol_sq)`` pixels whose
    own rotation and log scale are within ``tol_rotation`` and ``tol_log_scale`` of its own.
    Two rotations are within ``t`` (at most pi) when the cosine of their difference is at least
    ``cos(t)``: no angle is wrapped in the inner loop, which has no branch (and reads the
    coordinates as four contiguous columns, which it vectorises: 4x the row-wise loop)."""
    n = p.shape[0]
    px, py = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    rx, ry = np.ascontiguousarray(r[:, 0]), np.ascontiguousarray(r[:, 1])
    out = np.zeros(len(hypotheses), np.int64)
    cr = np.cos(rotation)
    sr = np.sin(rotation)
    cos_tol = np.cos(min(tol_rotation, np.pi))
    for k in range(len(hypotheses)):
        m = hypotheses[k]
        s = np.exp(log_scale[m])
        c = s * cr[m]
        sn = s * sr[m]
        ox = r[m, 0] - (c * p[m, 0] - sn * p[m, 1])
        oy = r[m, 1] - (sn * p[m, 0] + c * p[m, 1])
        lm, cm, sm = log_scale[m], cr[m], sr[m]
        votes = 0
        for j in range(n):
            ex = c * px[j] - sn * py[j] + ox - rx[j]
            ey = sn * px[j] + c * py[j] + oy - ry[j]
            near = ex * ex + ey * ey <= tol_sq
            turned = cr[j] * cm + sr[j] * sm >= cos_tol
            scaled = abs(log_scale[j] - lm) <= tol_log_scale
            votes += near & turned & scaled
        out[k] = votes
    return out


@nb.njit(cache=True, nogil=True)
def best_similarity(p, r, log_scale, rotation, max_hypotheses, tol_sq, tol_rotation, tol_log_scale):
    """The best of up to ``max_hypotheses`` single-correspondence similarities (matches of known
    shape, i.e. finite ``log_scale`` and ``rotation``, evenly spread over them as
    ``np.linspace`` spreads them) by :func:`similarity_votes`, and its consensus: the matches it
    maps within ``sqrt(tol_sq)`` whose own rotation (wrapped difference) and log scale are within
    the tolerances of its own. Returns (consensus mask, the best match; -1 and every match when
    no shape is known)."""
    n = len(p)
    known = np.empty(n, np.int64)
    ls = np.empty(n)
    rot = np.empty(n)
    k = 0
    for i in range(n):  # unknown shapes never vote
        ok = np.isfinite(log_scale[i]) and np.isfinite(rotation[i])
        ls[i] = log_scale[i] if ok else 1e9
        rot[i] = rotation[i] if ok else 0.0
        if ok:
            known[k] = i
            k += 1
    if k == 0:
        return np.ones(n, np.bool_), -1
    count = min(k, max_hypotheses)
    step = (k - 1) / (count - 1) if count > 1 else 0.0
    hyps = np.empty(count, np.int64)
    h = 0
    for i in range(count):
        at = k - 1 if i == count - 1 and count > 1 else int(i * step)
        if h == 0 or known[at] != hyps[h - 1]:
            hyps[h] = known[at]
            h += 1
    votes = similarity_votes(p, r, ls, rot, hyps[:h], tol_sq, tol_rotation, tol_log_scale)
    m = hyps[np.argmax(votes)]
    sc, t = np.exp(log_scale[m]), rotation[m]
    c, sn = sc * np.cos(t), sc * np.sin(t)
    inl = np.zeros(n, np.bool_)
    for j in range(n):
        dx, dy = p[j, 0] - p[m, 0], p[j, 1] - p[m, 1]
        ex = c * dx - sn * dy + r[m, 0] - r[j, 0]
        ey = sn * dx + c * dy + r[m, 1] - r[j, 1]
        turn = (rotation[j] - t + np.pi) % (2 * np.pi) - np.pi
        inl[j] = ex * ex + ey * ey <= tol_sq and abs(turn) <= tol_rotation \
            and abs(log_scale[j] - log_scale[m]) <= tol_log_scale
    return inl, m


@nb.njit(cache=True, nogil=True)
def _normaliser(p, mask):
    """Hartley's similarity for the rows of ``p`` where ``mask``: centroid to 0, mean distance
    to sqrt(2); scale 0 when the points coincide."""
    cx = 0.0
    cy = 0.0
    n = 0
    for i in range(len(p)):
        if mask[i]:
            cx += p[i, 0]
            cy += p[i, 1]
            n += 1
    cx /= n
    cy /= n
    d = 0.0
    for i in range(len(p)):
        if mask[i]:
            d += np.sqrt((p[i, 0] - cx) ** 2 + (p[i, 1] - cy) ** 2)
    d /= n
    s = np.sqrt(2.0) / d if d > 1e-12 else 0.0
    return s, cx, cy


@nb.njit(cache=True, nogil=True)
def fit_homography(p, r, mask):
    """Least-squares homography mapping the rows of ``p`` to those of ``r`` where ``mask`` (at
    least 4): Hartley's normalised DLT, the smallest right singular vector of the 2n x 9 system,
    taken as the eigenvector of its 9 x 9 normal matrix (a tenth of a decomposition's cost; the
    normalisation keeps it well conditioned). Returns (h with h[2, 2] = 1, ok); not ok when the
    points are degenerate (coincident, collinear: a second null direction)."""
    h = np.zeros((3, 3))
    n = 0
    for i in range(len(p)):
        n += mask[i]
    if n < 4:
        return h, False
    sp, px, py = _normaliser(p, mask)
    sr, rx, ry = _normaliser(r, mask)
    if sp == 0.0 or sr == 0.0:
        return h, False
    ata = np.zeros((9, 9))  # the normal matrix of the 2n x 9 system, row pair by row pair
    row = np.zeros((2, 9))
    for i in range(len(p)):
        if not mask[i]:
            continue
        x, y = sp * (p[i, 0] - px), sp * (p[i, 1] - py)
        u, v = sr * (r[i, 0] - rx), sr * (r[i, 1] - ry)
        row[0, 0], row[0, 1], row[0, 2] = -x, -y, -1.0
        row[0, 6], row[0, 7], row[0, 8] = u * x, u * y, u
        row[1, 3], row[1, 4], row[1, 5] = -x, -y, -1.0
        row[1, 6], row[1, 7], row[1, 8] = v * x, v * y, v
        for s in range(2):
            for j in range(9):
                for k in range(j, 9):
                    ata[j, k] += row[s, j] * row[s, k]
    for j in range(9):
        for k in range(j):
            ata[j, k] = ata[k, j]
    w, vec = np.linalg.eigh(ata)  # ascending: the smallest singular value's vector first
    if w[1] <= 1e-14 * w[8]:
        return h, False
    hn = np.ascontiguousarray(vec[:, 0]).reshape(3, 3)
    # h = Tr^-1 hn Tp, with Tp = [[sp, 0, -sp px], [0, sp, -sp py], [0, 0, 1]]
    tp = np.array([[sp, 0.0, -sp * px], [0.0, sp, -sp * py], [0.0, 0.0, 1.0]])
    tri = np.array([[1.0 / sr, 0.0, rx], [0.0, 1.0 / sr, ry], [0.0, 0.0, 1.0]])
    h = tri @ hn @ tp
    if abs(h[2, 2]) <= 1e-12:
        return h, False
    return h / h[2, 2], True


@nb.njit(cache=True, nogil=True)
def _inverse3(m):
    """Inverse of a 3x3 matrix by its adjugate; ok False when it is singular."""
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    out = np.zeros((3, 3))
    if abs(det) < 1e-300:
        return out, False
    out[0, 0], out[1, 0], out[2, 0] = c00 / det, c01 / det, c02 / det
    out[0, 1] = (m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]) / det
    out[1, 1] = (m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]) / det
    out[2, 1] = (m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]) / det
    out[0, 2] = (m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]) / det
    out[1, 2] = (m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]) / det
    out[2, 2] = (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]) / det
    return out, True


@nb.njit(cache=True, nogil=True)
def _transfer_sq(h, x, y, tx, ty):
    u = h[0, 0] * x + h[0, 1] * y + h[0, 2]
    v = h[1, 0] * x + h[1, 1] * y + h[1, 2]
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    if abs(w) < 1e-12:
        w = 1e-12
    return (u / w - tx) ** 2 + (v / w - ty) ** 2


@nb.njit(cache=True, nogil=True)
def homography_check(h, p, r, log_scale, rotation, tol_rotation, tol_log_scale):
    """Per match: the squared 4-D distance to homography ``h`` (a quarter of the forward and
    backward squared transfer errors; inf backwards when ``h`` is singular), and whether its own
    rotation and log scale change (NaN: unknown, which agrees) are within ``tol_rotation`` and
    ``tol_log_scale`` of those ``h`` predicts at its query point (from its Jacobian)."""
    n = len(p)
    e2 = np.empty(n)
    ok = np.empty(n, np.bool_)
    hi, invertible = _inverse3(h)
    for i in range(n):
        x, y = np.float64(p[i, 0]), np.float64(p[i, 1])
        tx, ty = np.float64(r[i, 0]), np.float64(r[i, 1])
        back = _transfer_sq(hi, tx, ty, x, y) if invertible else np.inf
        e2[i] = (_transfer_sq(h, x, y, tx, ty) + back) / 4
        if not (np.isfinite(log_scale[i]) and np.isfinite(rotation[i])):
            ok[i] = True
            continue
        w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        if abs(w) < 1e-12:
            w = 1e-12
        u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
        v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
        j00 = (h[0, 0] - u * h[2, 0]) / w
        j01 = (h[0, 1] - u * h[2, 1]) / w
        j10 = (h[1, 0] - v * h[2, 0]) / w
        j11 = (h[1, 1] - v * h[2, 1]) / w
        ls = 0.5 * np.log(max(abs(j00 * j11 - j01 * j10), 1e-300))
        turn = rotation[i] - np.arctan2(j10 - j01, j00 + j11)
        turn = (turn + np.pi) % (2 * np.pi) - np.pi
        ok[i] = abs(turn) <= tol_rotation and abs(log_scale[i] - ls) <= tol_log_scale
    return e2, ok


@nb.njit(cache=True, nogil=True)
def _symmetric_cost(x, p, r, e):
    """Residuals ``e`` (4n: forward transfer into ``r``'s image, then backward into ``p``'s) of
    homography ``x`` (its 8 free entries, h[2, 2] = 1) and their sum of squares; inf when the
    model is singular or sends a point to infinity."""
    h = np.empty((3, 3))
    for k in range(8):
        h[k // 3, k % 3] = x[k]
    h[2, 2] = 1.0
    hi, ok = _inverse3(h)
    if not ok:
        return np.inf
    n, total = len(p), 0.0
    for i in range(n):
        for (m, a, b, at) in ((h, p, r, 0), (hi, r, p, 2 * n)):
            w = m[2, 0] * a[i, 0] + m[2, 1] * a[i, 1] + m[2, 2]
            if abs(w) < 1e-12:
                return np.inf
            ex = (m[0, 0] * a[i, 0] + m[0, 1] * a[i, 1] + m[0, 2]) / w - b[i, 0]
            ey = (m[1, 0] * a[i, 0] + m[1, 1] * a[i, 1] + m[1, 2]) / w - b[i, 1]
            e[at + 2 * i], e[at + 2 * i + 1] = ex, ey
            total += ex * ex + ey * ey
    return total


@nb.njit(cache=True, nogil=True)
def _solve(a, b):
    """``a x = b`` for a small square system, Gaussian elimination with partial pivoting; ok False
    when ``a`` is singular."""
    n = len(b)
    m, x = a.copy(), b.copy()
    for c in range(n):
        piv = c + np.argmax(np.abs(m[c:, c]))
        if abs(m[piv, c]) < 1e-300:
            return x, False
        for k in range(n):
            m[c, k], m[piv, k] = m[piv, k], m[c, k]
        x[c], x[piv] = x[piv], x[c]
        for rr in range(c + 1, n):
            f = m[rr, c] / m[c, c]
            for k in range(c, n):
                m[rr, k] -= f * m[c, k]
            x[rr] -= f * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for k in range(c + 1, n):
            s -= m[c, k] * x[k]
        x[c] = s / m[c, c]
    return x, True


@nb.njit(cache=True, nogil=True)
def symmetric_fit(h, p, r, iterations):
    """The homography minimising the symmetric transfer error of ``p -> r`` (forward in ``r``'s
    image plus backward in ``p``'s), by Levenberg-Marquardt from ``h`` over its 8 free entries
    (h[2, 2] = 1) with a forward-difference Jacobian, at most ``iterations`` steps, until a step
    lowers the cost by less than a millionth."""
    x = np.empty(8)
    for k in range(8):
        x[k] = h[k // 3, k % 3] / h[2, 2]
    n4 = 4 * len(p)
    e, trial = np.empty(n4), np.empty(n4)
    jac = np.empty((n4, 8))
    cost = _symmetric_cost(x, p, r, e)
    if not np.isfinite(cost):
        return h / h[2, 2]
    damping = 1e-3
    for _ in range(iterations):
        for k in range(8):
            step = 1e-6 * max(abs(x[k]), 1e-3)
            xk = x.copy()
            xk[k] += step
            if not np.isfinite(_symmetric_cost(xk, p, r, trial)):
                return _homography_of(x)
            for t in range(n4):
                jac[t, k] = (trial[t] - e[t]) / step
        a, g = jac.T @ jac, jac.T @ e
        improved = False
        while damping < 1e6:
            lhs = a.copy()
            for k in range(8):
                lhs[k, k] += damping * (a[k, k] + 1e-12)
            dx, ok = _solve(lhs, -g)
            if ok:
                new = _symmetric_cost(x + dx, p, r, trial)
                if new < cost:
                    settled = new > cost * (1 - 1e-6)  # a millionth less: converged
                    x, cost, damping, improved = x + dx, new, damping / 10, not settled
                    e[:] = trial
                    break
            damping *= 10
        if not improved:
            break
    return _homography_of(x)


@nb.njit(cache=True, nogil=True)
def _homography_of(x):
    h = np.empty((3, 3))
    for k in range(8):
        h[k // 3, k % 3] = x[k]
    h[2, 2] = 1.0
    return h

