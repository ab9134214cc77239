"""A flat file of named NumPy arrays, memory-mapped on read (see docs/formats.md).

Layout: 8-byte magic, little-endian uint64 header length, a UTF-8 JSON header
``{"version": 1, "meta": {...}, "arrays": {name: {"dtype", "shape", "offset"}}}``, then the raw
arrays, each at a 64-byte aligned offset. Writing goes to a temporary name, is flushed to disk and
then renamed, so a reader sees the whole file or none of it.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError, ParameterError, describe

VERSION = 1
#: Magic of vocabulary files (database array files have their own, in ``store``).
VOCABULARY_MAGIC = b"VTVOCAB\0"
_ALIGN = 64


def _pad(n: int) -> int:
    return (-n) % _ALIGN


def write(path: str | os.PathLike, magic: bytes, arrays: dict[str, np.ndarray], meta: dict) -> int:
    """Write ``arrays`` and ``meta`` to ``path`` atomically; returns the file size in bytes."""
    if len(magic) != 8:
        raise ParameterError(f"container magic must be 8 bytes (got {magic!r})")
    table: dict[str, dict[str, Any]] = {}
    specs = []
    for name, arr in arrays.items():
        a = np.ascontiguousarray(arr)
        if a.dtype.byteorder == ">" or a.dtype.hasobject:
            raise ParameterError(f"array {name!r}: unsupported dtype {a.dtype}")
        specs.append((name, a))
    # offsets depend on the header length, which depends on the offsets: fix the header size first
    def header_for(base: int) -> bytes:
        pos = base
        for name, a in specs:
            pos += _pad(pos)
            table[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": pos}
            pos += a.nbytes
        return json.dumps({"version": VERSION, "meta": meta, "arrays": table}).encode()

    header = header_for(0)
    while True:
        base = 16 + len(header)
        new = header_for(base)
        if len(new) == len(header):
            header = new
            break
        header = new
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        with open(tmp, "wb") as f:
            f.write(magic + struct.pack("<Q", len(header)) + header)
            pos = 16 + len(header)
            for name, a in specs:
                pad = table[name]["offset"] - pos
                f.write(b"\0" * pad)
                f.write(np.ascontiguousarray(a).data.cast("B") if a.nbytes else b"")
                pos += pad + a.nbytes
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a failed or interrupted write leaves nothing behind
        tmp.unlink(missing_ok=True)
        raise
    return pos


def read(path: str | os.PathLike, magic: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Map the file at ``path``: returns ``(meta, {name: read-only array})``.

    Raises :class:`FormatError` naming the file when it is missing, not of this kind, of a newer
    version, or shorter than its header says (truncated).
    """
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < 16:
                raise FormatError(describe(path, "file is truncated or not a vocabtree file"))
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except FileNotFoundError:
        raise FormatError(describe(path, "file not found")) from None
    except (OSError, ValueError) as e:
        raise FormatError(describe(path, f"cannot read ({getattr(e, 'strerror', None) or e})")) from None
    if mm[:8] != magic:
        raise FormatError(describe(path, "not a vocabtree file of this kind"))
    (hlen,) = struct.unpack("<Q", mm[8:16])
    if 16 + hlen > size:
        raise FormatError(describe(path, "file is truncated (header)"))
    try:
        header = json.loads(mm[16 : 16 + hlen].decode())
        version = int(header["version"])
        table = header["arrays"]
    except (ValueError, KeyError, TypeError):
        raise FormatError(describe(path, "damaged header")) from None
    if version > VERSION:
        raise FormatError(
            describe(path, f"written by a newer vocabtree (format {version} > {VERSION})")
        )
    arrays = {}
    try:
        for name, spec in table.items():
            dtype = np.dtype(spec["dtype"])
            shape = tuple(int(s) for s in spec["shape"])
            count = int(np.prod(shape, dtype=np.int64))
            offset = int(spec["offset"])
            if offset < 16 + hlen or offset + count * dtype.itemsize > size:
                raise FormatError(describe(path, f"file is truncated (array {name!r})"))
            arrays[name] = np.frombuffer(mm, dtype=dtype, count=count, offset=offset).reshape(shape)
    except (KeyError, TypeError, ValueError):
        raise FormatError(describe(path, "damaged header")) from None
    return header.get("meta", {}), arrays
