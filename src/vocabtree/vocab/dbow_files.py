"""The vocabulary files of DBoW2, DBoW3 and ORB-SLAM, read and written (see docs/interop.md).

- ORB-SLAM text (``ORBvoc.txt``): a line ``k L scoring weighting``, then one line per node,
  ``parent is_leaf d_0 ... d_n weight``; a node's id is its line number (the root, 0, is not
  listed), word ids number the leaves in line order.
- DBoW2/DBoW3 YAML, as OpenCV's FileStorage writes it (``.yml``, ``.yml.gz``): ``vocabulary`` with
  ``k, L, scoringType, weightingType``, ``nodes`` ``{nodeId, parentId, weight, descriptor}`` and
  ``words`` ``{wordId, nodeId}``. A descriptor string is DBoW2's bytes (``"252 188 ..."``) or
  DBoW3's ``"dbw3 <cv type> <cols> v ..."``.
- DBoW3 binary (``.dbow3``): little-endian uint64 signature 88877711233, a bool "compressed",
  uint32 number of nodes (root included), then the payload, raw or as QuickLZ chunks of 10,000
  bytes (uint32 count first): int32 k, L, scoring, weighting; per node uint32 id, uint32 parent,
  float64 weight, int32 cols, rows, cv type and the descriptor's bytes; uint32 number of words and
  (uint32 word id, uint32 node id) pairs.

Children keep the order in which the file lists them: DBoW's descent takes the first of equally
near children, so the order decides ties.
"""

from __future__ import annotations

import gzip
import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

from ..errors import FormatError, describe
from . import quicklz

SIGNATURE = 88877711233
#: OpenCV element types DBoW3 stores: CV_8UC1 and CV_32FC1.
CV_8U, CV_32F = 0, 5
#: Descriptor lengths (bytes) of binary descriptors in text files, where nothing says the type.
BINARY_LENGTHS = (32, 61, 64)


@dataclass
class Nodes:
    """A DBoW tree as its files hold it: node ``ids`` (root excluded) with their ``parents``,
    node ``weights`` (float64; the idf of a word) and ``descriptors`` (uint8 or float32 rows), in
    file order; ``words[w]`` is the node id of word ``w``. ``k, L, scoring, weighting`` are
    DBoW's enums."""

    k: int
    L: int
    scoring: int
    weighting: int
    ids: np.ndarray
    parents: np.ndarray
    weights: np.ndarray
    descriptors: np.ndarray
    words: np.ndarray


def sniff(path: str | os.PathLike) -> str | None:
    """The DBoW format of a file from its first bytes: ``"dbow3"``, ``"yaml"``, ``"text"`` or None."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError:
        return None
    if len(head) >= 8 and struct.unpack("<Q", head[:8])[0] == SIGNATURE:
        return "dbow3"
    if head[:2] == b"\x1f\x8b":
        try:
            with gzip.open(path, "rb") as g:
                head = g.read(64)
        except (OSError, EOFError):
            return None
    if head.lstrip().startswith((b"%YAML", b"vocabulary:")):
        return "yaml"
    first = head.split(b"\n", 1)[0].split()
    if len(first) == 4 and all(t.isdigit() for t in first):
        return "text"
    return None


def read(path: str | os.PathLike) -> Nodes:
    """Read a DBoW vocabulary file in any of the three formats (recognised by content)."""
    kind = sniff(path)
    if kind is None:
        raise FormatError(describe(path, "not a vocabtree, DBoW2/DBoW3 or ORB-SLAM vocabulary"))
    reader = {"dbow3": read_binary, "yaml": read_yaml, "text": read_text}[kind]
    try:
        nodes = reader(path)
    except FormatError as e:
        raise FormatError(describe(path, str(e))) from None
    except (ValueError, IndexError, struct.error, UnicodeDecodeError) as e:
        raise FormatError(describe(path, f"damaged {kind} vocabulary ({e})")) from None
    return nodes


def _header(k: int, L: int, scoring: int, weighting: int) -> tuple[int, int, int, int]:
    if not (k >= 1 and L >= 1 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise FormatError(f"bad header: k={k} L={L} scoring={scoring} weighting={weighting} "
                          "(scoring 0..5, weighting 0..3)")
    return k, L, scoring, weighting


# ------------------------------------------------------------------------------ ORB-SLAM text

@nb.njit(cache=True, inline="always")
def _int(buf, i, end):
    """(value, next position, ok) of the integer token at ``buf[i:]`` after blanks; ok is 0 for no
    integer, 2 for a token that continues with other characters (a float)."""
    while i < end and (buf[i] == 32 or buf[i] == 9):
        i += 1
    neg = i < end and buf[i] == 45
    if neg:
        i += 1
    j, v = i, 0
    while j < end:
        c = np.int64(buf[j]) - 48
        if c < 0 or c > 9:
            break
        v = v * 10 + c
        j += 1
    if j == i:
        return 0, j, 0
    if j < end and buf[j] != 32 and buf[j] != 9 and buf[j] != 10 and buf[j] != 13:
        return 0, j, 2
    return -v if neg else v, j, 1


@nb.njit(cache=True, inline="always")
def _decimal(buf, i, end):
    """(value, next position, exact) of a decimal token: exact when the digits fit 2**53 and the
    power of ten 10**22, where one division gives the correctly rounded double (Clinger)."""
    neg = i < end and buf[i] == 45
    if neg or (i < end and buf[i] == 43):
        i += 1
    m, scale, digits, seen_dot, ok = 0, 0, 0, False, i < end
    while i < end:
        c = np.int64(buf[i])
        if 48 <= c <= 57:
            if m < 10 ** 17:
                m = m * 10 + (c - 48)
                digits += 1
                if seen_dot:
                    scale += 1
            else:
                ok = False
            i += 1
        elif c == 46 and not seen_dot:
            seen_dot = True
            i += 1
        else:
            break
    if i < end and buf[i] != 32 and buf[i] != 9 and buf[i] != 10 and buf[i] != 13:
        ok = False  # an exponent, or junk: left to the exact fallback
    if digits == 0 or m >= 2 ** 53 or scale > 22:
        ok = False
    v = m / 10.0 ** scale
    return -v if neg else v, i, ok


@nb.njit(cache=True, parallel=True)
def _parse_text(buf, starts, parents, leaf, desc, weights, wspan, status):
    """Parse node line ``i`` (from ``starts[i]``) into the arrays (binary descriptors). Per line,
    ``status``: 0 ok, 1 malformed, 2 a non-integer descriptor value, 3 one outside 0..255, 4 a
    weight to convert exactly elsewhere (its bytes are ``wspan``)."""
    end, d = len(buf), desc.shape[1]
    for i in nb.prange(len(starts)):
        pos = starts[i]
        p, pos, ok = _int(buf, pos, end)
        lf, pos, ok2 = _int(buf, pos, end)
        if ok != 1 or ok2 != 1:
            status[i] = 1
            continue
        parents[i] = p
        leaf[i] = lf
        bad = 0
        for t in range(d):
            v, pos, ok = _int(buf, pos, end)
            if ok != 1:
                bad = 2 if ok == 2 else 1
                break
            if v < 0 or v > 255:
                bad = 3
                break
            desc[i, t] = v
        if bad:
            status[i] = bad
            continue
        while pos < end and (buf[pos] == 32 or buf[pos] == 9):
            pos += 1
        w, after, exact = _decimal(buf, pos, end)
        while after < end and buf[after] != 32 and buf[after] != 9 and buf[after] != 10 and buf[after] != 13:
            after += 1
        if after == pos:
            status[i] = 1
            continue
        wspan[i, 0], wspan[i, 1] = pos, after
        weights[i] = w
        while after < end and (buf[after] == 32 or buf[after] == 9 or buf[after] == 13):
            after += 1
        if after < end and buf[after] != 10:
            status[i] = 1
        elif not exact:
            status[i] = 4


def read_text(path: str | os.PathLike) -> Nodes:
    """ORB-SLAM's text layout (binary descriptors as byte values; float ones as decimals), plain
    or gzip-compressed (``ORBvoc.txt.gz``)."""
    data = Path(path).read_bytes()
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as e:
            raise FormatError(f"damaged gzip file ({e})") from None
    buf = np.frombuffer(data, dtype=np.uint8)
    newlines = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], newlines + 1])
    ends = np.concatenate([newlines, [len(data)]])
    k, L, scoring, weighting = _header(*map(int, data[:ends[0]].split()))
    starts, ends = starts[1:], ends[1:]
    size = ends - starts
    empty = (size == 0) | ((size == 1) & (buf[np.minimum(starts, len(buf) - 1)] == 13))
    stop = np.flatnonzero(empty)
    if len(stop):  # DBoW stops reading at the first empty line
        starts, ends = starts[:stop[0]], ends[:stop[0]]
    if len(starts) == 0:
        raise FormatError("no node lines after the header")
    d = len(data[starts[0]:ends[0]].split()) - 3
    if d < 1:
        raise FormatError("malformed node line 2 (want: parent is_leaf values weight)")
    n = len(starts)
    parents, leaf = np.empty(n, np.int64), np.empty(n, np.int8)
    desc, weights = np.empty((n, d), np.uint8), np.empty(n, np.float64)
    wspan, status = np.zeros((n, 2), np.int64), np.zeros(n, np.int8)
    _parse_text(buf, starts, parents, leaf, desc, weights, wspan, status)
    binary = d in BINARY_LENGTHS
    wrong = np.flatnonzero((status > 0) & (status < 4))
    if len(wrong):
        i, why = int(wrong[0]), int(status[wrong[0]])
        if why == 2 or (why == 3 and not binary):
            return _read_float_text(data[starts[0]:], k, L, scoring, weighting, d)
        if why == 3:
            raise FormatError(f"node line {i + 2}: binary descriptor values outside 0..255")
        raise FormatError(f"malformed node line {i + 2} (want: parent is_leaf {d} values weight)")
    for i in np.flatnonzero(status == 4).tolist():  # digits beyond the fast path: Python's exact parse
        weights[i] = float(data[wspan[i, 0]:wspan[i, 1]])
    descriptors = desc if binary else desc.astype(np.float32)
    return _text_nodes(k, L, scoring, weighting, parents, leaf, weights, descriptors)


def _read_float_text(body: bytes, k: int, L: int, scoring: int, weighting: int, d: int) -> Nodes:
    values = np.array(body.split(), dtype=np.float64)
    if len(values) % (d + 3):
        raise FormatError(f"node lines of unequal length (want: parent is_leaf {d} values weight)")
    rows = values.reshape(-1, d + 3)
    return _text_nodes(k, L, scoring, weighting, rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int8),
                       rows[:, -1].copy(), rows[:, 2:-1].astype(np.float32))


def _text_nodes(k, L, scoring, weighting, parents, leaf, weights, descriptors) -> Nodes:
    ids = np.arange(1, len(parents) + 1, dtype=np.int64)
    bad = np.nonzero((parents < 0) | (parents >= ids))[0]
    if len(bad):
        raise FormatError(f"node {bad[0] + 1} names parent {parents[bad[0]]}, not an earlier node")
    return Nodes(k, L, scoring, weighting, ids, parents, weights, descriptors,
                 words=ids[leaf > 0])


def write_text(nodes: Nodes, path: str | os.PathLike) -> None:
    """ORB-SLAM's text layout: lines in node id order; weights with 17 digits, so reading gives
    the same doubles."""
    ids, parents = nodes.ids, nodes.parents
    siblings_in_order = ((parents[1:] != parents[:-1]) | (ids[1:] > ids[:-1])).all()
    perm = np.argsort(ids, kind="stable")
    ids, parents = ids[perm], parents[perm]
    if not (siblings_in_order and np.array_equal(ids, np.arange(1, len(ids) + 1)) and (parents < ids).all()):
        raise FormatError("node ids are not 1..n with parents before children and siblings in id "
                          "order, as ORB-SLAM text needs; write .dbow3 instead")
    leaf = np.zeros(len(ids) + 1, dtype=bool)
    leaf[nodes.words] = True
    if not np.array_equal(nodes.words, np.nonzero(leaf)[0]):
        raise FormatError("word ids are not numbered in node order, as ORB-SLAM text numbers them; "
                          "write .dbow3 instead")
    desc, weights = nodes.descriptors[perm], nodes.weights[perm]
    head = f"{nodes.k} {nodes.L}  {nodes.scoring} {nodes.weighting}\n".encode()
    words = weights.astype("U32")  # the shortest decimals that read back as the same doubles
    wbytes = np.frombuffer("".join(words.tolist()).encode(), dtype=np.uint8)
    wend = np.cumsum(np.char.str_len(words), dtype=np.int64)
    if desc.dtype == np.uint8:
        out = np.empty(len(ids) * (4 * desc.shape[1] + 48) + len(wbytes), dtype=np.uint8)
        n = _format_lines(parents, leaf[ids].astype(np.int8), desc, wbytes, wend, out)
        body = out[:n].tobytes()
    else:
        body = "".join(f"{p} {int(f)} {' '.join(f'{v:.9g}' for v in row.tolist())}  {w}\n"
                       for p, f, row, w in zip(parents.tolist(), leaf[ids].tolist(), desc, words.tolist(),
                                               strict=True)).encode()
    _atomic(path, head + body)


@nb.njit(cache=True)
def _put_int(out, at, v):
    n, rest = 1, v // 10
    while rest > 0:
        n += 1
        rest //= 10
    for t in range(n - 1, -1, -1):
        out[at + t] = 48 + v % 10
        v //= 10
    return at + n


@nb.njit(cache=True)
def _format_lines(parents, leaf, desc, wbytes, wend, out):
    """ORB-SLAM text lines ``parent is_leaf d_0 .. d_n  weight`` into ``out``; returns its length."""
    at, w0 = 0, 0
    for i in range(len(parents)):
        at = _put_int(out, at, parents[i])
        out[at] = 32
        out[at + 1] = 48 + leaf[i]
        out[at + 2] = 32
        at += 3
        for t in range(desc.shape[1]):
            at = _put_int(out, at, np.int64(desc[i, t]))
            out[at] = 32
            at += 1
        out[at] = 32
        at += 1
        for b in range(w0, wend[i]):
            out[at] = wbytes[b]
            at += 1
        w0 = wend[i]
        out[at] = 10
        at += 1
    return at


# ------------------------------------------------------------------------------ YAML

def _descriptor(s: str) -> np.ndarray:
    parts = s.split()
    if parts and parts[0] == "dbw3":
        cv_type, cols = int(parts[1]), int(parts[2])
        values = parts[3:3 + cols]
        if len(values) != cols or cv_type not in (CV_8U, CV_32F):
            raise FormatError(f"bad DBoW3 descriptor string {s[:40]!r}")
        return np.array(values, dtype=np.uint8 if cv_type == CV_8U else np.float32)
    if any("." in p or "e" in p for p in parts):
        return np.array(parts, dtype=np.float32)  # DBoW2's float descriptors (SURF)
    return np.array(parts, dtype=np.int64).astype(np.uint8)


def read_yaml(path: str | os.PathLike) -> Nodes:
    """DBoW2/DBoW3 YAML, read with OpenCV's FileStorage (the parser DBoW itself uses)."""
    import cv2

    try:  # a truncated file fails inside the constructor (cv2.error, or SystemError around it)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        cause = e.__cause__ if isinstance(e, SystemError) and e.__cause__ is not None else e
        detail = getattr(cause, "err", "") or "cannot parse it"
        raise FormatError(f"truncated or damaged YAML (OpenCV: {detail.strip()})") from None
    try:
        if not fs.isOpened():
            raise FormatError("OpenCV cannot read it as YAML")
        voc = fs.getNode("vocabulary")
        if voc.empty():
            raise FormatError("no 'vocabulary' node")
        head = [int(voc.getNode(key).real()) for key in ("k", "L", "scoringType", "weightingType")]
        k, L, scoring, weighting = _header(*head)
        fn = voc.getNode("nodes")
        n = fn.size()
        ids, parents, weights = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.float64)
        desc = []
        for i in range(n):
            node = fn.at(i)
            ids[i] = int(node.getNode("nodeId").real())
            parents[i] = int(node.getNode("parentId").real())
            weights[i] = node.getNode("weight").real()
            desc.append(_descriptor(node.getNode("descriptor").string()))
        wn = voc.getNode("words")
        words = np.empty(wn.size(), np.int64)
        for i in range(wn.size()):
            words[int(wn.at(i).getNode("wordId").real())] = int(wn.at(i).getNode("nodeId").real())
    finally:
        fs.release()
    if len({len(x) for x in desc}) > 1 or len({x.dtype for x in desc}) > 1:
        raise FormatError("descriptors of different lengths or types")
    return Nodes(k, L, scoring, weighting, ids, parents, weights, np.stack(desc), words)


# ------------------------------------------------------------------------------ DBoW3 binary

def read_binary(path: str | os.PathLike) -> Nodes:
    """DBoW3's binary layout, compressed or not."""
    data = Path(path).read_bytes()
    if len(data) < 13:
        raise FormatError("truncated DBoW3 header")
    compressed, nnodes = data[8] != 0, struct.unpack_from("<I", data, 9)[0]
    payload = _decompressed(data, 13) if compressed else data[13:]
    k, L, scoring, weighting = _header(*struct.unpack_from("<4i", payload, 0))
    n = nnodes - 1
    cols, _rows, cv_type = struct.unpack_from("<3i", payload, 16 + 16)
    if cv_type not in (CV_8U, CV_32F) or cols < 1:
        raise FormatError(f"descriptors of OpenCV type {cv_type} x {cols}; DBoW3 stores CV_8U or CV_32F")
    elem = np.uint8 if cv_type == CV_8U else np.float32
    rec = np.dtype([("id", "<u4"), ("parent", "<u4"), ("weight", "<f8"), ("cols", "<i4"),
                    ("rows", "<i4"), ("type", "<i4"), ("d", elem, (cols,))])
    end = 16 + n * rec.itemsize
    if len(payload) < end + 4:
        raise FormatError("truncated DBoW3 nodes")
    r = np.frombuffer(payload, dtype=rec, count=n, offset=16)
    if (r["cols"] != cols).any() or (r["type"] != cv_type).any():
        raise FormatError("descriptors of different lengths or types")
    n_words = struct.unpack_from("<I", payload, end)[0]
    pairs = np.frombuffer(payload, dtype="<u4", count=2 * n_words, offset=end + 4).reshape(-1, 2)
    words = np.empty(n_words, np.int64)
    words[pairs[:, 0].astype(np.int64)] = pairs[:, 1]
    return Nodes(k, L, scoring, weighting, r["id"].astype(np.int64), r["parent"].astype(np.int64),
                 r["weight"].astype(np.float64), np.ascontiguousarray(r["d"]), words)


def _decompressed(data: bytes, pos: int) -> bytes:
    (n_chunks,) = struct.unpack_from("<I", data, pos)
    pos += 4
    out = io.BytesIO()
    for _ in range(n_chunks):
        _, csize, _ = quicklz.chunk_sizes(data[pos:pos + 9])
        out.write(quicklz.decompress(data[pos:pos + csize]))
        pos += csize
    return out.getvalue()


def write_binary(nodes: Nodes, path: str | os.PathLike, compressed: bool = True) -> None:
    """DBoW3's binary layout (QuickLZ-compressed as DBoW3 writes it by default)."""
    d = nodes.descriptors
    cv_type = CV_8U if d.dtype == np.uint8 else CV_32F
    rec = np.dtype([("id", "<u4"), ("parent", "<u4"), ("weight", "<f8"), ("cols", "<i4"),
                    ("rows", "<i4"), ("type", "<i4"), ("d", d.dtype, (d.shape[1],))])
    r = np.empty(len(nodes.ids), dtype=rec)
    r["id"], r["parent"], r["weight"] = nodes.ids, nodes.parents, nodes.weights
    r["cols"], r["rows"], r["type"], r["d"] = d.shape[1], 1, cv_type, d
    pairs = np.stack([np.arange(len(nodes.words)), nodes.words], axis=1).astype("<u4")
    payload = b"".join([struct.pack("<4i", nodes.k, nodes.L, nodes.scoring, nodes.weighting),
                        r.tobytes(), struct.pack("<I", len(nodes.words)), pairs.tobytes()])
    head = struct.pack("<Q?I", SIGNATURE, compressed, len(nodes.ids) + 1)
    if compressed:
        chunks = [quicklz.compress(payload[i:i + quicklz.CHUNK])
                  for i in range(0, len(payload), quicklz.CHUNK)]
        payload = struct.pack("<I", len(chunks)) + b"".join(chunks)
    _atomic(path, head + payload)


def _atomic(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
