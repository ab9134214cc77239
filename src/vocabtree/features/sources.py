"""Where images come from: file lists (files, directories, ``@listfiles``), frame sequences and
videos."""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImageError, ParameterError, describe
from ..storage.store import kind_of
from .decode import IMAGE_EXTENSIONS, decode, read_bytes, to_gray8

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


def natural_order(name: str) -> tuple[list, str]:
    """A sort key that orders the numbers in names by value: frames ``180.png``, ``1800.png``,
    ``10430.png`` in that order (a traversal's frames numbered without leading zeros, as
    Nordland's are, were read out of order by name); zero-padded names keep their order."""
    parts = re.split(r"(\d+)", name)
    return [int(x) if k % 2 else x for k, x in enumerate(parts)], name


def list_images(args: Iterable[str | os.PathLike]) -> list[str]:
    """Expand files, directories (recursive, image extensions only, in :func:`natural_order`) and
    ``@listfile``s.

    Paths are returned as given (a directory's files joined to the directory as given; a list's
    relative lines joined to the list's own folder, as FFmpeg's concat lists are); a path that does
    not exist is kept so the caller can report it. A directory scan skips vocabtree databases inside
    it (their thumbnails are not images of the collection).
    """
    out: list[str] = []
    for arg in args:
        s = os.fspath(arg)
        if s.startswith("@"):
            try:
                lines = Path(s[1:]).read_text().splitlines()
            except OSError as e:
                raise ImageError(describe(s[1:], f"cannot read list file ({e.strerror})")) from None
            folder = os.path.dirname(s[1:])
            out.extend(os.path.join(folder, line.strip()) for line in lines
                       if line.strip() and not line.startswith("#"))
        elif os.path.isdir(s):
            found: list[str] = []
            for root, dirs, files in os.walk(s):
                dirs[:] = sorted((d for d in dirs
                                  if kind_of(os.path.join(root, d)) not in ("database", "sharded")),
                                 key=natural_order)
                found.extend(
                    os.path.join(root, f)
                    for f in files
                    if os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS
                )
            out.extend(sorted(found, key=natural_order))
        else:
            out.append(s)
    return out


@dataclass(frozen=True, repr=False)
class Frame:
    """One frame of a sequence: its 0-based ``position`` in the input (after thinning), its
    ``name`` (the file, or ``video#index``), the gray ``image`` or the :class:`ImageError` that
    reading it raised, and for videos its time in seconds."""

    position: int
    name: str
    image: np.ndarray | ImageError
    time_s: float | None = None

    def __repr__(self) -> str:
        return f"Frame({self.position}, {self.name!r})"


def frames(source: str, every: int) -> Iterator[Frame]:
    """The frames of a sequence, in order: a directory (files in :func:`natural_order`), an
    ``@listfile`` (one path per line), or a video file (every ``every``-th frame, named ``video#index``). A
    frame that cannot be read comes with the :class:`ImageError` as its image."""
    if every < 1:
        raise ParameterError(f"every must be >= 1 (got {every})")
    path = Path(source[1:] if source.startswith("@") else source)
    if not source.startswith("@") and path.suffix.lower() in VIDEO_SUFFIXES:
        yield from _video(path, every)
        return
    if not (source.startswith("@") or path.is_dir()):
        raise ImageError(describe(path, "not a directory, @listfile or video file"))
    for position, name in enumerate(list_images([source])[::every]):
        try:
            yield Frame(position, name, decode(read_bytes(name), name))
        except ImageError as e:
            yield Frame(position, name, e)


def frames_for(window: str, source: str, every: int) -> int:
    """A window given as frames (``"40"``) or seconds (``"4s"``, videos only: their frame rate
    turns it into frames of the sequence taken every ``every``)."""
    text = window.strip().lower()
    try:
        if not text.endswith("s"):
            return int(text)
        seconds = float(text[:-1])
    except ValueError:
        raise ParameterError(f"not a number of frames or seconds: {window!r}") from None
    path = Path(source)
    fps = 0.0
    if path.suffix.lower() in VIDEO_SUFFIXES and path.is_file():
        cap = cv2.VideoCapture(str(path))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        cap.release()
    if fps <= 0:
        raise ParameterError(f"{source}: a window in seconds needs a video with a frame rate; "
                             "give it in frames")
    return max(1, int(np.ceil(seconds * fps / every)))


def _video(path: Path, every: int) -> Iterator[Frame]:
    if not path.is_file():
        raise ImageError(describe(path, "file not found"))
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ImageError(describe(path, "cannot open the video"))
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    k = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if k % every == 0:
                yield Frame(k // every, f"{path}#{k}", to_gray8(img), round(k / fps, 4) if fps > 0 else None)
            k += 1
    finally:
        cap.release()
    if k == 0:
        raise ImageError(describe(path, "no frame could be read"))
