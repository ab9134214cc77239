"""Descriptor distances, chosen by dtype when a kernel compiles: squared Euclidean for float
rows, Hamming for binary ones (bytes or uint64 words), the margin distance of float rows to
match codes.

Pure-NumPy twins of every kernel are in ``tests/reference.py``."""

from __future__ import annotations

import numba as nb
import numpy as np
from numba.extending import overload
from numba.np.numpy_support import as_dtype

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int32)


@nb.njit(cache=True, fastmath=True)
def _sqdist(a, i, b, j):
    """Squared distance of rows a[i] and b[j] (explicit 2-D indexing: slices do not vectorise)."""
    s = np.float32(0.0)
    for t in range(a.shape[1]):
        d = a[i, t] - b[j, t]
        s += d * d
    return s


@nb.njit(cache=True)
def _hamming(a, i, b, j):
    s = 0
    for t in range(a.shape[1]):
        s += _POPCOUNT[a[i, t] ^ b[j, t]]
    return s


_M1 = np.uint64(0x5555555555555555)


_M2 = np.uint64(0x3333333333333333)


_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)


_H01 = np.uint64(0x0101010101010101)


@nb.njit(cache=True)
def popcount64(x):
    """Set bits of a uint64: a SWAR popcount, 8x fewer steps than the byte table. uint64
    constants throughout (numba promotes uint64 mixed with int64 to float)."""
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return int((x * _H01) >> np.uint64(56))


@nb.njit(cache=True)
def _hamming64(a, i, b, j):
    """Hamming distance of rows of uint64 words (binary descriptors viewed 8 bytes at a time)."""
    s = 0
    for t in range(a.shape[1]):
        s += popcount64(a[i, t] ^ b[j, t])
    return s


@nb.njit(cache=True)
def _margin_distance(m, i, c, j):
    """Asymmetric distance of a float row of margins ``m[i]`` (a descriptor's rotated coordinates
    less its node centre's) to a code ``c[j]`` (uint64 words of sign bits, least significant
    first): the sum of ``|m|`` over the bits whose sign the code does not share."""
    s = np.float32(0.0)
    for w in range(c.shape[1]):
        word = c[j, w]
        for b in range(64):
            v = m[i, w * 64 + b]
            if (v > 0) != (((word >> np.uint64(b)) & np.uint64(1)) == np.uint64(1)):
                s += abs(v)
    return s


#: The distance of each descriptor dtype (others: squared Euclidean).
_DISTANCE = {np.dtype(np.uint64): _hamming64, np.dtype(np.uint8): _hamming}


def dist(a, i, b, j):
    """Distance of rows ``a[i]`` and ``b[j]``, chosen by dtype: Hamming for uint8 rows, Hamming of
    uint64 words (binary descriptors viewed 8 bytes at a time), the margin distance of float rows
    to uint64 codes (:func:`_margin_distance`), squared Euclidean otherwise. Inside kernels numba
    makes the choice once, when it compiles the caller: so one module-level kernel per algorithm
    serves every metric and is cached on disk (numba does not reload closures made by a factory)."""
    if a.dtype != np.uint64 and b.dtype == np.uint64:
        return _margin_distance(a, i, b, j)
    return _DISTANCE.get(a.dtype, _sqdist)(a, i, b, j)


@overload(dist, jit_options={"fastmath": True})
def _dist_for(a, i, b, j):
    if as_dtype(a.dtype) != np.uint64 and as_dtype(b.dtype) == np.uint64:
        return lambda a, i, b, j: _margin_distance(a, i, b, j)
    fn = _DISTANCE.get(as_dtype(a.dtype), _sqdist)
    return lambda a, i, b, j: fn(a, i, b, j)


@nb.njit(cache=True)
def _hamming2(a, i, b, j):
    h = _hamming(a, i, b, j)
    return h * h


#: The squared distance k-means++ seeds with, by dtype (others: squared Euclidean).
_DISTANCE2 = {np.dtype(np.uint8): _hamming2}


def dist2(a, i, b, j):
    """The squared distance k-means++ seeds with (see :func:`dist`): squared Euclidean for float
    rows, the square of the Hamming distance for uint8 rows."""
    return _DISTANCE2.get(a.dtype, _sqdist)(a, i, b, j)


@overload(dist2, jit_options={"fastmath": True})
def _dist2_for(a, i, b, j):
    fn = _DISTANCE2.get(as_dtype(a.dtype), _sqdist)
    return lambda a, i, b, j: fn(a, i, b, j)


@nb.njit(cache=True, fastmath=True)
def margin_shifted(rq, i, off, t, c, j):
    """The margin distance (:func:`_margin_distance`) of a rotated descriptor ``rq[i]`` to code
    ``c[j]``, its margins taken around the code's own node centre ``off[t]`` (rotated)."""
    s = np.float32(0.0)
    for w in range(c.shape[1]):
        word = c[j, w]
        for b in range(64):
            v = rq[i, w * 64 + b] - off[t, w * 64 + b]
            if (v > 0) != (((word >> np.uint64(b)) & np.uint64(1)) == np.uint64(1)):
                s += abs(v)
    return s

