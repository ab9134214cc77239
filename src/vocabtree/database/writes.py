"""Adding and removing images: each batch or removal is one commit of a new generation (a crash
leaves the previous one), and an add skips content already indexed before decoding it."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import AddConfig, updated
from ..errors import ImageError, NotFound, ParameterError
from ..features import Extracted, Features, extract_many
from ..features.decode import ImageSources, Upload, image_list, is_file, read_bytes, source_name
from ..features.whole import WholeImage
from ..index import Segment
from ..progress import progress
from ..storage import ImageRow
from ..storage.store import now
from .core import Core
from .stored import StoredFeatures, keypoint_arrays, whole_arrays

#: One new image of a batch: its name, what extraction gave, and where it came from.
BatchItem = tuple[str, Extracted, object]


@dataclass(repr=False)
class AddReport:
    """What :meth:`Database.add` did: new ids, and the inputs it skipped with the reason (the
    errors themselves, in the same order, in ``errors``)."""

    ids: list[int] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    errors: list[ImageError] = field(default_factory=list)
    duplicates: list[tuple[str, int | str]] = field(default_factory=list)
    #: (path, old id, new id) of paths whose file changed: the old entry was replaced
    updated: list[tuple[str, int, int]] = field(default_factory=list)

    def __repr__(self) -> str:
        return (f"AddReport({len(self.ids)} added, {len(self.updated)} updated, "
                f"{len(self.duplicates)} duplicates, {len(self.skipped)} skipped)")


def new_content(results: Iterable[tuple[object, Extracted | ImageError]], known: dict[str, int | str],
                report: AddReport, batch_size: int, total: int | None = None,
                show_progress: bool | None = None) -> Iterator[list[BatchItem]]:
    """The new content among extraction results (:func:`~vocabtree.features.extract_many`'s, in
    input order), in batches of ``batch_size`` ``(name, extracted, source)``; unreadable inputs
    go to ``report.skipped``, content already in ``known`` (sha256 -> id, extended as it goes)
    to ``report.duplicates``."""
    pending: list[BatchItem] = []
    for src, res in progress(results, total=total, desc="adding", enabled=show_progress):
        name = os.fspath(source_name(src))
        if isinstance(res, ImageError):
            report.skipped.append((name, str(res)))
            report.errors.append(res)
        elif res.features is None or res.sha256 in known:
            report.duplicates.append((name, known[res.sha256]))
        else:
            known[res.sha256] = name  # met first in this call: its id once committed (settle)
            pending.append((name, res, src))
        if len(pending) >= batch_size:
            yield pending
            pending = []
    if pending:
        yield pending


def settle(report: AddReport, added: dict[str, int]) -> None:
    """Give the duplicates of content first met in the same call (``known`` held its name) the
    id it was committed under (``added``: name -> id)."""
    report.duplicates = [(n, added.get(i, i) if isinstance(i, str) else i) for n, i in report.duplicates]


def extracted(images: ImageSources, known: dict[str, int | str], config: AddConfig, feature,
              extract: Callable | None, whole: WholeImage | None = None) -> tuple[list, Iterable]:
    """``images`` as a list, and their extraction results in input order (``extract`` or local
    threads), content in ``known`` recognised by its hash before any decoding, each described
    whole by ``whole`` when given."""
    images = image_list(images)
    if whole is None:  # an ``extract`` of before whole-image descriptors is called as it was
        return images, (extract or extract_many)(images, feature, config.workers, known.__contains__)
    return images, (extract or extract_many)(images, feature, config.workers, known.__contains__, whole)


def check_lengths(features: Sequence, paths: Sequence, words: Sequence | None) -> None:
    """Refuse precomputed features whose lists differ in length."""
    if len(features) != len(paths) or (words is not None and len(words) != len(paths)):
        raise ParameterError("add_features: features, paths (and words) differ in length")


class Writer:
    """The writing part: ``add``, ``add_features`` and ``remove``."""

    def __init__(self, core: Core, stored: StoredFeatures) -> None:
        self.core, self.stored = core, stored

    def add(self, images: ImageSources, config: AddConfig | None = None, *,
            show_progress: bool | None = None, extract: Callable | None = None, **changes) -> AddReport:
        """Index images (paths or bytes). Bad files are skipped and reported, never fatal.

        Work is committed every ``batch_size`` images (:class:`AddConfig`); if the process dies,
        completed batches stay and re-running the same call skips what is already indexed (same
        sha256). A path indexed before whose file has changed is replaced (old id removed, new id
        given, in the same commit) and reported in ``updated``. ``extract`` replaces the local
        threads of :func:`~vocabtree.features.extract_many` (same arguments, results in input
        order): :func:`vocabtree.distributed.dask_extract` runs it on a Dask cluster.
        """
        config = updated(config, AddConfig, changes)
        st = self.core.writable()
        report = AddReport()
        known: dict[str, int | str] = dict(st.catalog.hashes())
        images, results = extracted(images, known, config, self.core.vocabulary.feature, extract,
                                    self.stored.whole)
        added: dict[str, int] = {}
        for batch in new_content(results, known, report, config.batch_size, len(images), show_progress):
            ids, changed = self.index_batch(batch)
            added.update(zip((name for name, _, _ in batch), ids, strict=True))
            report.ids += ids
            report.updated += changed
        settle(report, added)
        return report

    def index_batch(self, batch: list[BatchItem]
                    ) -> tuple[list[int], list[tuple[str, int, int]]]:
        """Commit one batch of new content (:func:`new_content`): the new ids, and ``(path, old id,
        new id)`` of the file paths whose earlier entries it replaced in the same commit. Uploads
        are kept (their bytes, their metadata) and never replace another entry."""
        st = self.core.writable()
        files = [n for n, _, src in batch if is_file(src)]
        old = st.catalog.ids_of_paths(files)
        replace = sorted({i for ids in old.values() for i in ids})
        for _, res, src in batch:
            if isinstance(src, Upload):
                st.keep_original(res.sha256, read_bytes(src))
        metadata = [src.metadata if isinstance(src, Upload) else None for _, _, src in batch]
        ids = self._commit_batch([(n, e) for n, e, _ in batch], replace=replace, metadata=metadata)
        changed = [(name, o, new) for (name, _, _), new in zip(batch, ids, strict=True)
                   for o in old.get(name, [])]
        return ids, changed

    def add_features(self, features: Sequence[Features], paths: Sequence[str],
                     sha256: Sequence[str] | None = None,
                     words: Sequence[np.ndarray] | None = None) -> list[int]:
        """Index precomputed features (one commit); ``paths`` are what query results report.
        ``words``: the features' word ids when already quantised (with this database's beam)."""
        self.core.writable()
        check_lengths(features, paths, words)
        hashes = sha256 or [""] * len(paths)
        batch = [(p, Extracted(f, h)) for p, f, h in zip(paths, features, hashes, strict=True)]
        return self._commit_batch(batch, words)

    def _commit_batch(self, batch: list[tuple[str, Extracted]],
                      words: Sequence[np.ndarray] | None = None, replace: Sequence[int] = (),
                      metadata: Sequence[dict | None] = ()) -> list[int]:
        st, inv, voc = self.core.st, self.core.inverted, self.core.vocabulary
        feats = [_features(e) for _, e in batch]
        if words is None:
            beam = self.core.config.beam
            words = [e.words if e.words is not None else voc.quantize(f.descriptors, beam)
                     for (_, e), f in zip(batch, feats, strict=True)]
        old_bows = [self.core.bag(self.stored.keypoints(i)["words"]) for i in replace]
        try:
            if replace:
                inv.remove(np.asarray(replace), old_bows)
            ids = inv.add([self.core.bag(w) for w in words])
            merged = self._compacted()
            inv.refresh()
            names = self.core.segment_names[:merged[0]] + [merged[1]] if merged else \
                self.core.segment_names + [st.write_arrays("seg", inv.segments[-1].arrays())]
            kp_name = st.write_arrays("kp", keypoint_arrays(feats, words, voc, self.stored.compact)
                                     | whole_arrays(ids, feats))
            state = st.write_arrays("state", inv.state_arrays())
            offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])[:-1]])
            added = now()
            rows = [ImageRow(int(i), p, f.width, f.height, len(f), e.sha256, added, kp_name, int(o))
                    for i, (p, e), f, o in zip(ids, batch, feats, offsets, strict=True)]
            st.commit(names, state, insert=rows, delete=list(replace),
                      cwd=os.getcwd() if st.root is not None else None,
                      metadata={int(i): m for i, m in zip(ids, metadata, strict=False) if m is not None})
        except BaseException:
            self.core.load_index()  # back to what is on disk
            raise
        self.core.segment_names = names
        return [int(i) for i in ids]

    def _compacted(self, force: bool = False) -> tuple[int, str] | None:
        """Merge the index's newest segments when there are too many (all of them with
        ``force``: :meth:`InvertedFile.maybe_compact`), streamed through scratch files
        (:meth:`Store.scratch`), and write the merged one: its position and file name, or None
        when nothing was merged. The index then maps the written file."""
        st, inv = self.core.st, self.core.inverted
        with st.scratch() as allocate:
            k = inv.maybe_compact(force, allocate)
            if k is None:
                return None
            name = st.write_arrays("seg", inv.segments[k].arrays())
            inv.segments[k] = Segment.from_arrays(st.files.read(name), inv.n_words)
        return k, name

    def remove(self, ids: Iterable[int]) -> None:
        """Remove images by id (their postings are dropped at the next merge)."""
        st = self.core.writable()
        ids = sorted({int(i) for i in ids})
        rows = st.catalog.rows(ids)
        known = {r.id for r in rows}
        missing = [i for i in ids if i not in known]
        if missing:
            raise NotFound(f"{st.where}: no image with id {', '.join(map(str, missing))}")
        if not ids:
            return
        bows = [self.core.bag(self.stored.keypoints(i)["words"]) for i in ids]
        inv = self.core.inverted
        try:
            inv.remove(np.array(ids), bows)
            merged = self._compacted(force=inv.n_slots > 2 * max(inv.n_images, 1))
            if merged:
                self.core.segment_names = [merged[1]]
            inv.refresh()
            st.commit(self.core.segment_names, st.write_arrays("state", inv.state_arrays()), delete=ids)
        except BaseException:
            self.core.load_index()
            raise
        st.drop_originals({r.sha256 for r in rows})


def _features(e: Extracted) -> Features:
    if e.features is None:  # duplicates carry no features and never reach a commit
        raise ParameterError("a batch item without features cannot be indexed")
    return e.features
