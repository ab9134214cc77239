"""QuickLZ 1.5 level 1 (no streaming buffer), the compression of DBoW3's binary vocabularies.

DBoW3 compresses its payload in independent chunks of 10,000 bytes. A chunk starts with a header:
one flag byte ``01SSLLHC`` (C: compressed, H: 9-byte header, LL: level, SS: streaming buffer),
then the compressed and the decompressed size (4 bytes each in a 9-byte header, 1 byte each in a
3-byte one). A compressed body is a sequence of 32-bit control words, each followed by up to 31
items: a clear bit is a literal byte, a set bit a match, a 12-bit hash of three bytes plus a
length, copied from the last position with that hash (both sides keep the same hash table of the
positions seen). Written from the format's description, with a compressor that makes the same
choices as the reference one, so either side reads the other's chunks.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..errors import FormatError

#: Bytes of uncompressed input per chunk, as DBoW3 writes them.
CHUNK = 10000
_HASH_VALUES = 4096
_MINOFFSET = 2
_UNCONDITIONAL_MATCHLEN = 6
_UNCOMPRESSED_END = 4


@nb.njit(cache=True)
def _hash3(buf, p):
    v = np.uint32(buf[p]) | (np.uint32(buf[p + 1]) << 8) | (np.uint32(buf[p + 2]) << 16)
    return ((v >> 12) ^ v) & (_HASH_VALUES - 1)


@nb.njit(cache=True)
def _read32(buf, p):
    return (np.uint32(buf[p]) | (np.uint32(buf[p + 1]) << 8) | (np.uint32(buf[p + 2]) << 16)
            | (np.uint32(buf[p + 3]) << 24))


@nb.njit(cache=True)
def _decompress_body(src, start, end, dst):
    """Decompress the body ``src[start:end]`` into ``dst`` (its known size); -1 if damaged."""
    size = len(dst)
    last = size - 1
    last_matchstart = last - _UNCONDITIONAL_MATCHLEN - _UNCOMPRESSED_END
    table = np.full(_HASH_VALUES, -1, dtype=np.int64)
    hashed = -1  # the last destination position entered in the table
    s, d = start, 0
    cword = np.uint32(1)
    while True:
        if cword == 1:
            if s + 4 > end:
                return -1
            cword = _read32(src, s)
            s += 4
        if (cword & 1) == 1:
            cword >>= np.uint32(1)
            if s + 2 > end:
                return -1
            f = np.uint32(src[s]) | (np.uint32(src[s + 1]) << 8)
            h = (f >> 4) & 0xFFF
            if (f & 0xF) != 0:
                n = int(f & 0xF) + 2
                s += 2
            else:
                if s + 3 > end:
                    return -1
                n = int(src[s + 2])
                s += 3
            o = table[h]
            if o < 0 or o > d - _MINOFFSET - 1 or n > last - d - _UNCOMPRESSED_END + 1:
                return -1
            for t in range(n):  # overlapping copies repeat the run, byte by byte
                dst[d + t] = dst[o + t]
            while hashed < d:  # positions up to the match start, not inside it
                hashed += 1
                table[_hash3(dst, hashed)] = hashed
            d += n
            hashed = d - 1
        elif d < last_matchstart:
            if s >= end:
                return -1
            dst[d] = src[s]
            d += 1
            s += 1
            cword >>= np.uint32(1)
            while hashed < d - 3:
                hashed += 1
                table[_hash3(dst, hashed)] = hashed
        else:  # the tail: literals only, control words skipped
            while d <= last:
                if cword == 1:
                    s += 4
                    cword = np.uint32(1) << np.uint32(31)
                if s >= end:
                    return -1
                dst[d] = src[s]
                d += 1
                s += 1
                cword >>= np.uint32(1)
            return size


@nb.njit(cache=True)
def _same(buf, p, n):
    t = 1
    while t <= n and buf[p + t] == buf[p]:
        t += 1
    return t > n


@nb.njit(cache=True)
def _write32(buf, p, v):
    for t in range(4):
        buf[p + t] = (v >> np.uint32(8 * t)) & 0xFF


@nb.njit(cache=True)
def _compress_body(src, dst):
    """Compress ``src`` into ``dst`` (room for ``len(src) + 400``); the body length, or 0 when
    compression does not pay (the chunk is then stored)."""
    size = len(src)
    last = size - 1
    last_matchstart = last - _UNCONDITIONAL_MATCHLEN - _UNCOMPRESSED_END
    table = np.full(_HASH_VALUES, -1, dtype=np.int64)
    s, cword_at, d = 0, 0, 4
    cword = np.uint32(1) << np.uint32(31)
    lits = 0
    top = np.uint32(1) << np.uint32(31)
    while s <= last_matchstart:
        if (cword & 1) == 1:
            if s > (size >> 1) and d > s - (s >> 5):
                return 0
            _write32(dst, cword_at, (cword >> np.uint32(1)) | top)
            cword_at = d
            d += 4
            cword = top
        h = _hash3(src, s)
        o = table[h]
        table[h] = s
        if (o > 0 and src[o] == src[s] and src[o + 1] == src[s + 1] and src[o + 2] == src[s + 2]
                and (s - o > _MINOFFSET or (s == o + 1 and lits >= 3 and s > 3 and _same(src, s - 3, 6)))):
            cword = (cword >> np.uint32(1)) | top
            if src[o + 3] != src[s + 3]:
                n = 3
            else:
                n = 4
                if src[o + n] == src[s + n]:
                    n += 1
                    if src[o + n] == src[s + n]:
                        q = last - _UNCOMPRESSED_END - (s + 5) + 5 + 1
                        room = min(q, 255)
                        n += 1
                        while src[o + n] == src[s + n] and n < room:
                            n += 1
            if n < 18:
                v = (n - 2) | (h << 4)
                dst[d] = v & 0xFF
                dst[d + 1] = (v >> 8) & 0xFF
                d += 2
            else:
                v = h << 4
                dst[d] = v & 0xFF
                dst[d + 1] = (v >> 8) & 0xFF
                dst[d + 2] = n
                d += 3
            s += n
            lits = 0
        else:
            lits += 1
            dst[d] = src[s]
            d += 1
            s += 1
            cword >>= np.uint32(1)
    while s <= last:
        if (cword & 1) == 1:
            _write32(dst, cword_at, (cword >> np.uint32(1)) | top)
            cword_at = d
            d += 4
            cword = top
        if s <= last - 3:
            table[_hash3(src, s)] = s
        dst[d] = src[s]
        d += 1
        s += 1
        cword >>= np.uint32(1)
    while (cword & 1) != 1:
        cword >>= np.uint32(1)
    _write32(dst, cword_at, (cword >> np.uint32(1)) | top)
    return max(d, 9)


def chunk_sizes(head: bytes) -> tuple[int, int, int]:
    """(header length, compressed size, decompressed size) of the chunk starting with ``head``
    (at least its first 9 bytes, or 3 for a short chunk)."""
    if not head:
        raise FormatError("truncated QuickLZ chunk")
    long = head[0] & 2
    n = 4 if long else 1
    if len(head) < 1 + 2 * n:
        raise FormatError("truncated QuickLZ chunk header")
    csize = int.from_bytes(head[1:1 + n], "little")
    dsize = int.from_bytes(head[1 + n:1 + 2 * n], "little")
    return 1 + 2 * n, csize, dsize


def decompress(chunk: bytes | np.ndarray) -> bytes:
    """One chunk (header included) back to its bytes."""
    buf = np.frombuffer(chunk, dtype=np.uint8)
    hlen, csize, dsize = chunk_sizes(bytes(buf[:9]))
    if (buf[0] >> 2) & 3 != 1 or (buf[0] >> 4) & 3 != 0:
        raise FormatError(f"QuickLZ chunk of level {(buf[0] >> 2) & 3} or with a streaming buffer; "
                          "DBoW3 writes level 1 without one")
    if csize > len(buf) or csize < hlen:
        raise FormatError("truncated QuickLZ chunk")
    if not buf[0] & 1:
        if csize - hlen != dsize:
            raise FormatError("damaged stored QuickLZ chunk")
        return bytes(buf[hlen:csize])
    out = np.empty(dsize, dtype=np.uint8)
    if dsize == 0 or _decompress_body(buf, hlen, csize, out) != dsize:
        raise FormatError("damaged QuickLZ chunk")
    return out.tobytes()


def compress(data: bytes) -> bytes:
    """One chunk of at most 2**32 - 400 bytes, compressed (or stored when that is smaller)."""
    src = np.frombuffer(data, dtype=np.uint8)
    if len(src) == 0:
        raise FormatError("QuickLZ cannot hold an empty chunk")
    base = 3 if len(src) < 216 else 9
    body = np.empty(len(src) + 400, dtype=np.uint8)
    n = _compress_body(src, body) if len(src) > 0 else 0
    flag = 1
    if n == 0:
        body, n, flag = src, len(src), 0
    total = base + n
    flags = 0x40 | (1 << 2) | flag | (2 if base == 9 else 0)
    width = 4 if base == 9 else 1
    head = bytes([flags]) + total.to_bytes(width, "little") + len(src).to_bytes(width, "little")
    return head + body[:n].tobytes()
