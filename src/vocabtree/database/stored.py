"""The stored-features part: the images' keypoint files (kept mapped, least recently used dropped)
and what verification and the Hamming embedding read from them (docs/formats.md)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from ..config import VerifyConfig
from ..errors import Error, FormatError, ParameterError, describe
from ..features import Features, extractor, work_scale
from ..features.whole import WholeImage
from ..storage import ImageRow
from ..verify import Side, Verification, verify_pair
from ..vocab import Vocabulary
from ..vocab.codes import packed
from ..vocab.embedding import HammingEmbedding, Signatures
from .catalogue import Catalogue
from .core import Core

#: Bytes stored per feature besides its descriptor, for geometric verification: x, y (float32),
#: size and angle (float16), word id (int32). The descriptor adds its own size as uint8 (SIFT and
#: RootSIFT 128, ORB 32, BRISK 64, AKAZE 61), and float descriptors 12 for their embedding signature
#: (8) and its twins (4). A compact store keeps x, y as uint16 (4 bytes less) and a float
#: descriptor as its match code (16 bytes): 40 bytes a SIFT feature in all (docs/formats.md).
KEYPOINT_BYTES = 16
#: Steps of a compact store's positions across the image's width and height (uint16).
XY_STEPS = 65535
#: Keypoint files kept mapped at once (least recently used ones are dropped).
KEYPOINT_CACHE = 64
#: Bytes of candidates' verification data kept at once (:meth:`StoredFeatures.sides`; about 70 kB
#: an image of 1,000 features, so about 110 of them): an image verified again, by another query,
#: reuses its positions, nodes and their orders instead of restoring and sorting them again. A
#: budget in bytes, not in images: a service's reader kept 512 sides, and filled them for half an
#: hour with the candidates its uploads became (``benchmarks/soak.py``: a worker holding two
#: shards grew 11 % after its first 5 minutes).
SIDE_CACHE_BYTES = 8 * 2**20
#: A keypoint file's per-image arrays (the rest are per feature): the ids of the batch's images
#: that carry a whole-image descriptor, and the descriptors (int8 rows, docs/formats.md).
WHOLE_ARRAYS = ("whole_ids", "whole")
#: What the Hamming embedding reads of a stored image (its descriptors, in databases made
#: before signatures were stored).
SIGNATURE_ARRAYS = ("words", "sig", "twins", "desc")


class VocabularyMoved(Error):
    """A reader found stored words of a vocabulary newer than its own (another process updated
    it): the query it answered was overtaken, and every layout answers it again after a refresh."""

    code = "moved"


class StoredFeatures:
    """Keypoints, word ids, descriptors and signatures of the indexed images, and verification."""

    def __init__(self, core: Core, catalogue: Catalogue) -> None:
        self.core, self.catalogue = core, catalogue

    def keypoints(self, image_id: int) -> dict[str, np.ndarray]:
        """Stored ``xy`` (float32, original pixels), ``size``, ``angle``, ``words`` and ``desc``
        (uint8) of an image's features (``desc`` is missing in databases of format version 1, and
        in compact ones, which keep float descriptors as their match codes ``code``), and for
        float descriptors their embedding signatures ``sig`` and ``twins`` (docs/formats.md)."""
        return self.keypoints_of(self.catalogue.row(image_id))

    def _keypoints_many(self, ids: Sequence[int], keys: tuple[str, ...] | None = None
                        ) -> list[dict[str, np.ndarray]]:
        """:meth:`keypoints` of many images (only the arrays ``keys``, when given), their rows
        read in one catalogue query."""
        return [self.keypoints_of(row, keys) for row in self.catalogue.rows_of(ids)]

    def keypoints_of(self, row: ImageRow, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """:meth:`keypoints` of a catalogue row (only the arrays ``keys`` it has, when given)."""
        arrays = self.keypoint_file(row.keypoints)
        n, off = row.n_features, row.kp_offset
        wanted = [k for k in (keys or arrays) if k in arrays and k not in WHOLE_ARRAYS]
        out = {k: arrays[k][off: off + n] for k in wanted}
        if "xy" in out and out["xy"].dtype == np.uint16:
            out["xy"] = restored_xy(out["xy"], row.width, row.height)
        return out

    def keypoint_file(self, name: str) -> dict[str, np.ndarray]:
        """The arrays of one keypoint file, mapped (the last ``KEYPOINT_CACHE`` kept)."""
        cache = self.core.caches.files
        with self.core.caches.lock:
            arrays = cache.get(name)
            if arrays is None:
                self._check_vocabulary()  # the file's words may be those of a newer vocabulary
                try:
                    arrays = self.core.st.files.read(name)
                except Error:
                    self._check_vocabulary()  # the update that moved on deleted the file
                    raise
                cache[name] = arrays
                if len(cache) > KEYPOINT_CACHE:
                    cache.popitem(last=False)
            else:
                cache.move_to_end(name)
        return arrays

    @property
    def whole(self) -> WholeImage | None:
        """How this database describes whole images (None: it does not, ``IndexConfig.whole``)."""
        return self.core.vocabulary.whole if self.core.config.whole else None

    def whole_cosines(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every image's whole-image cosines to a query's descriptor (:attr:`Features.whole`):
        the image ids (int64, ascending) and the cosines per block (blocks, n); images stored
        without a descriptor are left out. Raises :class:`ParameterError` for a database made
        without them (``IndexConfig.whole``)."""
        if not self.core.config.whole:
            raise ParameterError(f"{self.core.path}: made without whole-image descriptors "
                                 "(create it with whole=True: vocabtree add --whole)")
        files = ((name, self.keypoint_file(name), live) for name, live in self._live_by_file().items())
        return self.core.caches.wholes.cosines(self.core.vocabulary.whole, query, files)

    def _live_by_file(self) -> dict[str, list[int]]:
        """The live image ids of each keypoint file, read from the catalogue once a generation
        (not once a query)."""
        number = self.core.st.generation["number"]
        kept = self.core.caches.by_file
        if kept is None or kept[0] != number:
            by_file: dict[str, list[int]] = {}
            for r in self.core.st.catalog.rows():
                by_file.setdefault(r.keypoints, []).append(r.id)
            kept = self.core.caches.by_file = (number, by_file)
        return kept[1]

    def _check_vocabulary(self) -> None:
        """Raise :class:`VocabularyMoved` when another process updated the vocabulary since this
        one read: its stored word ids are no longer this reader's."""
        st = self.core.st
        if not st.writable and st.catalog.generation().get("vocabulary") != self.core.vocabulary_name:
            raise VocabularyMoved

    def words(self, ids: Sequence[int]) -> list[np.ndarray]:
        """The word ids of each image's features (as indexed), in ``ids`` order."""
        return [self.keypoints(int(i))["words"] for i in ids]

    def signatures(self, ids: Sequence[int]) -> list[Signatures]:
        """The embedding signatures of each image's features (stored, or computed from the stored
        descriptors in databases made before signatures were stored)."""
        return self._signatures_of(self._keypoints_many(ids, SIGNATURE_ARRAYS))

    def _signatures_of(self, kps: list[dict[str, np.ndarray]]) -> list[Signatures]:
        """:meth:`signatures` of images whose :data:`SIGNATURE_ARRAYS` are read."""
        emb, ex = self._embedding(), extractor(self.core.vocabulary.feature.kind)
        return [emb.signatures(None, kp["words"], kp["sig"], kp["twins"]) if "twins" in kp
                else emb.signatures(ex.restored(self._desc(kp)), kp["words"]) for kp in kps]

    def embedding_scores(self, query: Signatures, ids: Sequence[int]) -> dict[int, float]:
        """Hamming embedding similarity of a query's signatures to images by id (their stored
        signatures compared at once, :meth:`HammingEmbedding.similarities_stored`)."""
        emb = self._embedding()
        kps = self._keypoints_many(ids, SIGNATURE_ARRAYS)
        if kps and all("twins" in kp for kp in kps):
            words, bits, twins = (np.concatenate([kp[k] for kp in kps]) for k in SIGNATURE_ARRAYS[:3])
            sizes = np.array([len(kp["words"]) for kp in kps], np.int64)
            sims = emb.similarities_stored(query, words, bits, twins, sizes, self.core.inverted.g)
        else:  # none, or a database made before signatures were stored
            sims = emb.similarities(query, self._signatures_of(kps), self.core.inverted.g)
        return {int(i): float(v) for i, v in zip(ids, sims, strict=True)}

    def _embedding(self) -> HammingEmbedding:
        emb = self.core.vocabulary.embedding
        if emb is None:
            raise ParameterError(f"{self.core.path}: binary descriptors have no Hamming embedding")
        return emb

    def _desc(self, kp: dict[str, np.ndarray]) -> np.ndarray:
        if "desc" not in kp:
            raise FormatError(describe(self.core.path, "made by an older vocabtree without stored "
                                                       "descriptors; rebuild it to verify"))
        return kp["desc"]

    def sides(self, ids: Sequence[int], cfg: VerifyConfig | None = None) -> list[Side]:
        """The stored data verification needs of database images (no image is read), their rows
        read in one catalogue query; the most recently used are kept, up to ``SIDE_CACHE_BYTES``,
        with what verification computed of them (the order of their nodes, positions at detection
        resolution)."""
        cfg = cfg or VerifyConfig()
        caches, out = self.core.caches, []
        for row in self.catalogue.rows_of(ids):
            key = (row.keypoints, row.kp_offset, row.n_features, self._levels(cfg))
            side = caches.take_side(key) or self._side(row, cfg)
            caches.keep_side(key, side, SIDE_CACHE_BYTES)
            out.append(side)
        return out

    def _levels(self, cfg: VerifyConfig) -> int:
        """What a side's nodes depend on besides the vocabulary: the match levels (-1 in a compact
        store, whose nodes are its codes')."""
        return -1 if self.compact else cfg.match_levels

    def _side(self, row: ImageRow, cfg: VerifyConfig) -> Side:
        voc, kp = self.core.vocabulary, self.keypoints_of(row)
        scale = work_scale(row.width, row.height, voc.feature)
        if self.compact and voc.codes is not None:
            return Side(kp["xy"], kp["code"], voc.codes.nodes(kp["words"]), scale, kp["size"], kp["angle"])
        return Side(kp["xy"], self._desc(kp), voc.nodes_at(kp["words"], cfg.match_levels), scale,
                    kp["size"], kp["angle"])

    @property
    def compact(self) -> bool:
        """Whether float descriptors are kept as match codes (:class:`IndexConfig` ``keypoints``)."""
        return self.core.config.keypoints == "compact" and self.core.vocabulary.codes is not None

    def verify(self, features: Features, words: np.ndarray, ids: Sequence[int],
               config: VerifyConfig | None = None) -> dict[int, Verification]:
        """Verify a query (its features and their word ids) against database images, in parallel
        on the database's threads (OpenCV and the match kernel release the GIL). In a compact
        store the query's descriptors may be given as their match codes (uint64 rows, as
        :meth:`keypoints` has them)."""
        cfg = config or VerifyConfig()
        q = self._query_side(features, words, cfg)
        binary = self.core.vocabulary.binary or self.compact  # codes given for the query: Hamming distance
        sides = self.sides(ids, cfg)  # SQLite: this thread only
        if len(sides) == 1:  # one candidate (a loop detector's): no hand-over to a thread
            done: Iterable[Verification] = [verify_pair(q, sides[0], cfg, binary)]
        else:
            done = self.core.executor().map(lambda d: verify_pair(q, d, cfg, binary), sides)
        return dict(zip([int(i) for i in ids], done, strict=True))

    def _query_side(self, features: Features, words: np.ndarray, cfg: VerifyConfig) -> Side:
        """The query's side of verification. The last one is kept: the candidates query expansion
        lifts are verified with the same features and words, which are not rotated and sorted
        again."""
        levels = self._levels(cfg)
        last = self.core.caches.last_query
        if last is not None and last[0] is features and last[1] is words and last[2] == levels:
            return last[3]
        voc = self.core.vocabulary
        scale = work_scale(features.width, features.height, voc.feature)
        d = features.descriptors
        if self.compact and voc.codes is not None:
            # the query's margins against the stored codes (its own codes when only those are given)
            rotated = None if d.dtype == np.uint64 else voc.codes.rotated(d)
            side = d if rotated is None else voc.codes.margins(d, words, rotated)
            q = Side(features.xy, side, voc.codes.nodes(words), scale, features.size, features.angle,
                     rotated, voc.codes.centres)
        else:
            q = Side(features.xy, extractor(voc.feature.kind).storable(d),
                     voc.nodes_at(words, cfg.match_levels), scale, features.size, features.angle)
        self.core.caches.last_query = (features, words, levels, q)  # one assignment: safe across threads
        return q


def keypoint_arrays(feats: Sequence[Features], words: Sequence[np.ndarray], voc: Vocabulary,
                    compact: bool) -> dict:
    """What a batch stores per feature for verification and the embedding (docs/formats.md);
    ``compact``: float descriptors as match codes, positions as uint16."""
    images = [stored_arrays(f, w, voc, compact) for f, w in zip(feats, words, strict=True)]
    return {k: np.concatenate([kp[k] for kp in images]) for k in images[0]}


def stored_arrays(f: Features, words: np.ndarray, voc: Vocabulary, compact: bool) -> dict:
    """One image's stored arrays (:func:`keypoint_arrays`)."""
    ex = extractor(voc.feature.kind)
    w = np.asarray(words, np.int32)
    kp = {"size": f.size.astype(np.float16), "angle": f.angle.astype(np.float16), "words": w}
    desc = ex.storable(f.descriptors)
    emb, codes = voc.embedding, voc.codes
    if compact and codes is not None and emb is not None:
        # the stored descriptors, as a full store's signatures are computed from, rotated once
        # for the code and the signature (the embedding's projection is the rotation's first rows)
        rotated = codes.rotated(ex.restored(desc))
        sig = emb.signatures(None, w, emb.bits_projected(rotated, w))
        return {**kp, "xy": quantised_xy(f.xy, f.width, f.height),
                "code": packed(codes.margins(desc, w, rotated) > 0), "sig": sig.bits, "twins": sig.twins}
    return with_signatures({**kp, "xy": f.xy.astype(np.float32), "desc": desc}, voc)


def with_signatures(kp: dict, voc: Vocabulary) -> dict:
    """One image's ``kp`` with the signatures (``sig``) of its stored descriptors and their
    ``twins``, when ``voc`` embeds them: computed from the stored descriptors, so a database
    that lacks them computes the same ones."""
    if voc.embedding is None:
        return kp
    sig = voc.embedding.signatures(extractor(voc.feature.kind).restored(kp["desc"]), kp["words"])
    return {**kp, "sig": sig.bits, "twins": sig.twins}


def quantised_xy(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel positions as uint16 fractions of the image (``XY_STEPS`` steps across it)."""
    size = np.array([width, height], np.float64)
    steps = np.rint((np.asarray(xy, np.float64) + 0.5) / size * XY_STEPS)
    return np.clip(steps, 0, XY_STEPS).astype(np.uint16)


def restored_xy(q: np.ndarray, width: int, height: int) -> np.ndarray:
    """:func:`quantised_xy`'s positions in pixels (to within half a step)."""
    size = np.array([width, height], np.float64)
    return (np.asarray(q, np.float64) / XY_STEPS * size - 0.5).astype(np.float32)


def whole_arrays(ids: Sequence[int] | np.ndarray, feats: Sequence[Features]) -> dict[str, np.ndarray]:
    """A batch's whole-image descriptors by image id (:data:`WHOLE_ARRAYS`; none: {})."""
    have = [(int(i), f.whole) for i, f in zip(ids, feats, strict=True) if f.whole is not None]
    if not have:
        return {}
    return {"whole_ids": np.array([i for i, _ in have], np.int64),
            "whole": np.stack([w for _, w in have]).astype(np.int8)}
