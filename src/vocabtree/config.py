"""Every setting of vocabtree, each default written once, validated once at construction.

The command line, evaluation, database headers and (later) the HTTP schemas are built from these
frozen dataclasses; code below the :class:`~vocabtree.Database` façade trusts them. A change is a
new object (``dataclasses.replace(config, top=5)``), which validates again.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, TypeVar

from .errors import ParameterError

#: Descriptor kinds (see :mod:`vocabtree.features.extractors`), float ones first.
FEATURE_KINDS = ("sift", "rootsift", "orb", "brisk", "akaze")
#: Word weightings and similarity scores (see :mod:`vocabtree.index.weights`, ``.scores``).
WEIGHTINGS = ("tf-idf", "tf", "idf", "binary")
SCORES = ("l1", "l2", "chi2", "kl", "bhattacharyya", "dot")
#: How a vocabulary keeps float centres (see :class:`TreeConfig`).
CENTRES = ("exact", "float16", "uint8")
#: Tilt of a query's affine views (QueryConfig.affine_views): a camera turned by 60° = arccos(1/2);
#: with SIFT's own tolerance of about 45° either way, this covers views 45–70° off the axis.
AFFINE_TILT = 2.0

C = TypeVar("C")


def _need(ok: bool, message: str) -> None:
    if not ok:
        raise ParameterError(message)


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    _need(value in choices, f"unknown {name} {value!r} (choose from {choices})")


def default(cls: type, name: str) -> Any:
    """The default of field ``name`` of config class ``cls`` (what the CLI shows and uses)."""
    f = cls.__dataclass_fields__[name]
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def from_dict(cls: type[C], d: dict) -> C:
    """A config from a dict, ignoring keys it does not know (headers of other versions)."""
    return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def updated(config: C | None, cls: type[C], changes: dict) -> C:
    """``config`` (or the defaults of ``cls``) with the non-None ``changes`` applied."""
    base = config if config is not None else cls()
    changes = {k: v for k, v in changes.items() if v is not None}
    unknown = set(changes) - set(cls.__dataclass_fields__)
    _need(not unknown, f"unknown {cls.__name__} setting(s): {', '.join(sorted(unknown))}")
    return dataclasses.replace(base, **changes) if changes else base


@dataclass(frozen=True)
class FeatureConfig:
    """How features are extracted; stored with every vocabulary so databases extract alike.

    kind: one of :data:`FEATURE_KINDS`. max_features: cap per image (strongest kept).
    max_side: larger images are shrunk to this longer side. min_side: smaller images are enlarged
    to this longer side (tiny robot frames). max_pixels: images with more pixels are refused
    unread (decompression bombs). grid: keypoints are spread over a grid x grid partition of the
    image (as ORB-SLAM spreads its features); 0 or 1 keeps the strongest.
    """

    kind: str = "sift"
    max_features: int = 1000
    max_side: int = 1024
    min_side: int = 640
    max_pixels: int = 100_000_000
    grid: int = 4

    def __post_init__(self) -> None:
        _choice("feature", self.kind, FEATURE_KINDS)
        _need(self.max_features >= 1 and 1 <= self.min_side <= self.max_side,
              "need max_features >= 1 and 1 <= min_side <= max_side "
              f"(got {self.max_features}, {self.min_side}, {self.max_side})")
        _need(self.max_pixels >= 1 and self.grid >= 0, "need max_pixels >= 1 and grid >= 0")

    @property
    def binary(self) -> bool:
        """True for binary descriptors (Hamming distance)."""
        return self.kind in ("orb", "brisk", "akaze")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TreeConfig:
    """Training of a vocabulary tree (hierarchical k-means).

    branching: children per node. depth: levels (10^6 words at 10 x 6, as in Nistér & Stewénius
    and DBoW2; a node holding one distinct descriptor stays a leaf, so small training sets give
    shallower trees). sample: descriptors kept for training, a uniform reservoir sample of the
    stream. max_iter, tol: Lloyd iterations per node are capped, and stop early when no centre
    moves by more than ``tol`` of the node's spread. seed: same data and seed, same tree.
    centres: how float centres are kept, "exact" (float32), "float16" (half the room) or "uint8"
    (a quarter; SIFT only, its values being integers 0..255); docs/tuning.md measures what the
    rounding costs.
    """

    branching: int = 10
    depth: int = 6
    sample: int = 1_000_000
    max_iter: int = 25
    tol: float = 1e-4
    seed: int = 0
    centres: str = "exact"

    def __post_init__(self) -> None:
        _need(self.branching >= 2, f"branching must be >= 2 (got {self.branching})")
        _need(1 <= self.depth <= 12, f"depth must be in 1..12 (got {self.depth})")
        _need(self.sample >= self.branching, f"sample must be >= branching (got {self.sample})")
        _need(self.max_iter >= 1 and self.tol >= 0, "need max_iter >= 1 and tol >= 0")
        _choice("centres", self.centres, CENTRES)


@dataclass(frozen=True)
class IndexConfig:
    """How a database indexes images; fixed when the database is created (its header).

    weighting: word weights (:data:`WEIGHTINGS`). score: the default similarity
    (:data:`SCORES`). score_levels: index terms per feature, the leaf and its ancestors up to this
    many levels (Nistér & Stewénius score every level; the coarser terms forgive descent errors;
    docs/tuning.md). beam: width of the tree descent quantising database and query features
    (1: greedy; 3 expands the 3 nearest nodes of every level).
    """

    weighting: str = "tf-idf"
    score: str = "l1"
    score_levels: int = 4
    beam: int = 3

    def __post_init__(self) -> None:
        _choice("weighting", self.weighting, WEIGHTINGS)
        _choice("score", self.score, SCORES)
        _need(1 <= self.score_levels <= 12, f"score_levels must be in 1..12 (got {self.score_levels})")
        _need(1 <= self.beam <= 64, f"beam must be in 1..64 (got {self.beam})")


@dataclass(frozen=True)
class VerifyConfig:
    """Geometric verification (defaults measured in docs/verification.md).

    ratio: Lowe's ratio test, nearest against second nearest in the node. match_levels: the
    direct index groups features by their node this many levels above the leaves.
    threshold: inlier threshold of the homography, transfer error in pixels at detection
    resolution; threshold_fundamental: of the fundamental matrix, distance to the epipolar line
    (tighter: a 1-D constraint catches random points far more easily). min_inliers: inliers of a
    verified homography; min_inliers_fundamental: of a verified fundamental matrix, which must
    also explain ``min_share_fundamental`` of the tentative matches. planar_ratio: share of the
    fundamental matrix's inliers a homography must explain to be the model. max_iters,
    confidence: USAC. shape_rotation (degrees), shape_scale (factor): how far a match's own
    rotation and scale change may be from a hypothesis's, or from what a homography predicts
    where it is. hypothesis_tolerance: transfer error (detection pixels) of a match counted by
    a single-correspondence hypothesis; max_hypotheses: correspondences tried as hypotheses;
    min_consensus: matches the best hypothesis must gather, else the pair is rejected unfitted.
    contrast, contrast_cap: a verified candidate needs ``contrast`` times the lower quartile of
    the inliers of the query's candidates, at most ``contrast_cap`` (0: no such rule).
    """

    ratio: float = 0.9
    match_levels: int = 4
    threshold: float = 4.0
    threshold_fundamental: float = 2.0
    min_inliers: int = 12
    min_inliers_fundamental: int = 15
    min_share_fundamental: float = 0.2
    planar_ratio: float = 0.7
    max_iters: int = 500
    confidence: float = 0.999
    shape_rotation: float = 30.0
    shape_scale: float = 2.0
    hypothesis_tolerance: float = 32.0
    max_hypotheses: int = 300
    min_consensus: int = 6
    contrast: float = 2.0
    contrast_cap: int = 30

    def __post_init__(self) -> None:
        _need(0 < self.planar_ratio <= 1, f"planar_ratio must be in (0, 1] (got {self.planar_ratio})")
        _need(0 < self.ratio <= 1, f"ratio must be in (0, 1] (got {self.ratio})")
        _need(self.match_levels >= 0, f"match_levels must be >= 0 (got {self.match_levels})")
        _need(self.threshold > 0 and self.threshold_fundamental > 0, "thresholds must be > 0")
        _need(self.min_inliers >= 4 and self.min_inliers_fundamental >= 8,
              "need min_inliers >= 4 and min_inliers_fundamental >= 8")
        _need(0 <= self.min_share_fundamental <= 1, "min_share_fundamental must be in [0, 1]")
        _need(self.max_iters >= 1 and 0 < self.confidence < 1, "need max_iters >= 1, 0 < confidence < 1")
        _need(0 < self.shape_rotation <= 180 and self.shape_scale > 1,
              "need 0 < shape_rotation <= 180 and shape_scale > 1")
        _need(self.hypothesis_tolerance > 0 and self.max_hypotheses >= 1 and self.min_consensus >= 1,
              "need hypothesis_tolerance > 0, max_hypotheses >= 1 and min_consensus >= 1")
        _need(self.contrast >= 0 and self.contrast_cap >= 0, "need contrast >= 0 and contrast_cap >= 0")


@dataclass(frozen=True)
class EmbeddingConfig:
    """Hamming embedding of float descriptors (Jégou, Douze & Schmid 2008; docs/tuning.md).

    Fixed by the vocabulary, not by a database: a database stores each feature's signature,
    computed with these. bits: signature length, the first ``bits`` rows of a random orthogonal
    projection drawn from ``seed``. level_nodes: signatures are compared within the nodes of the
    deepest tree level that has at most this many nodes at full branching (level 4 of a 10-way
    tree, or its leaves when it is shallower), each bit thresholded at the node centre's
    projection. max_distance, sigma: two features of one node match when their
    signatures differ in at most ``max_distance`` bits, weighted ``exp(-h^2 / sigma^2)``.
    """

    bits: int = 64
    level_nodes: int = 10_000
    seed: int = 20080
    max_distance: int = 28
    sigma: float = 16.0

    def __post_init__(self) -> None:
        _need(self.bits == 64, f"bits must be 64 (got {self.bits})")
        _need(self.level_nodes >= 2, f"level_nodes must be >= 2 (got {self.level_nodes})")
        _need(0 <= self.max_distance <= self.bits and self.sigma > 0,
              "need 0 <= max_distance <= bits and sigma > 0")


@dataclass(frozen=True)
class QueryConfig:
    """One query.

    top: results returned. score: similarity (None: the database's). stop_words: ignore that
    many of the most frequent terms (faster, no longer exact). min_score: results scoring less
    are dropped (None: keep all). max_id: only images with ids up to this one are candidates
    (DBoW2's ``max_id``; None: all). verify: verify the ``verify_top`` best candidates
    geometrically and re-rank, verified first. verify_config: how. expand: the words of the best
    this many verified results join the query's to rank the rest (average query expansion; 0:
    off). embed_top: the best this many candidates (at least ``verify_top`` when verifying)
    are scored again with Hamming embedding when the vocabulary's descriptors are float ones
    (0: off): ``(h + embed_weight * s) / (1 + embed_weight)`` (h: embedding similarity, s:
    bag-of-words score; 1 for the same image under l1); the others score as if h were 0. Hits
    then carry, are ordered by, and ``min_score`` applies to that score. affine_views: the
    candidates the query does not verify are verified again against this many affine views of
    it (ASIFT's tilts, :mod:`vocabtree.features.views`: photos 45–70° off the query's axis; 0:
    off); the query must then be an image, not :class:`Features` without views.
    """

    top: int = 10
    score: str | None = None
    stop_words: int = 0
    min_score: float | None = None
    max_id: int | None = None
    verify: bool = True
    verify_top: int = 20
    verify_config: VerifyConfig = field(default_factory=VerifyConfig)
    expand: int = 5
    embed_top: int = 100
    embed_weight: float = 0.25
    affine_views: int = 0

    def __post_init__(self) -> None:
        _need(self.embed_top >= 0 and self.embed_weight >= 0, "need embed_top >= 0 and embed_weight >= 0")
        _need(self.affine_views >= 0, f"affine_views must be >= 0 (got {self.affine_views})")
        _need(self.top >= 1, f"top must be >= 1 (got {self.top})")
        if self.score is not None:
            _choice("score", self.score, SCORES)
        _need(self.stop_words >= 0, f"stop_words must be >= 0 (got {self.stop_words})")
        _need(self.verify_top >= 1, f"verify_top must be >= 1 (got {self.verify_top})")
        _need(self.expand >= 0, f"expand must be >= 0 (got {self.expand})")


@dataclass(frozen=True)
class AddConfig:
    """Adding images. batch_size: images per atomic commit (a killed add keeps its finished
    batches). workers: threads that extract features (None: one per core). wait: seconds a writer
    waits for another writer's lock before giving up (0: give up at once)."""

    batch_size: int = 256
    workers: int | None = None
    wait: float = 0.0

    def __post_init__(self) -> None:
        _need(self.batch_size >= 1, f"batch_size must be >= 1 (got {self.batch_size})")
        _need(self.workers is None or self.workers >= 1, f"workers must be >= 1 (got {self.workers})")
        _need(self.wait >= 0, f"wait must be >= 0 seconds (got {self.wait})")


@dataclass(frozen=True)
class PairsConfig:
    """Image pairs for matching (hloc's / COLMAP's pair lists). top: other images kept per image.
    directed: one line per (image, neighbour), else each unordered pair once. query: how each
    image queries the others (its ``top`` is ``top`` + 1: the image itself is left out)."""

    top: int = 20
    directed: bool = False
    #: verification is asked for (``--verify``): a pair list feeds a matcher that verifies anyway
    query: QueryConfig = field(default_factory=lambda: QueryConfig(verify=False))

    def __post_init__(self) -> None:
        _need(self.top >= 1, f"top must be >= 1 (got {self.top})")


#: Verification of a loop candidate. The sequence evidence has already picked the place, so the
#: geometry only has to agree: at least 12 inliers of either model, with no share of the matches
#: required. On the 160x120 corridor frames true revisits give fundamental matrices of 11-25
#: inliers, short of what a retrieval query needs to be verified (docs/loops.md).
LOOP_VERIFY = VerifyConfig(min_inliers=12, min_inliers_fundamental=12, min_share_fundamental=0.0)
#: The same for binary descriptors (ORB, BRISK, AKAZE), whose chance matches are more frequent: a
#: fundamental matrix needs 15 inliers. On the corridor, ORB's wrong loops (to the second
#: traversal's own frames 45-49 back) had fundamental matrices of 13-14 inliers, SIFT's true
#: revisits 12 and more; at 15 for both, SIFT's recall fell from 0.40 to 0.24 (docs/loops.md).
LOOP_VERIFY_BINARY = VerifyConfig(min_inliers=12, min_inliers_fundamental=15, min_share_fundamental=0.0)
#: Frames a sequence's extraction runs ahead of the detector, on all cores. Frame i's detector
#: starts at the threshold frame i - LOOKAHEAD settled on: a fixed distance, so that the features
#: are the same on any machine, however many cores extract them.
LOOKAHEAD = 4
#: Loop detectors: the sequence/consistency stages of docs/loops.md, or FAB-MAP's probabilities.
LOOP_METHODS = ("default", "fabmap")
#: FAB-MAP's likelihood of a new place: the average place, or training frames as sampled places.
NEW_PLACE = ("mean-field", "sampling")


@dataclass(frozen=True)
class FabMapConfig:
    """FAB-MAP (Cummins & Newman 2008, 2011) over the vocabulary tree (docs/loops.md).

    max_words: its words are the tree's nodes at the deepest level with at most this many (the
    Chow-Liu tree is learned over all pairs of them). p_detect, p_false: the detector model
    p(z=1 | e=1) and p(z=1 | e=0). p_new: prior probability that a frame is a new place. motion:
    share of the remaining prior that follows the last frame's posterior one place on (the rest
    is uniform over the places). min_p: least posterior of the best place to accept a loop (the
    temporal consistency of :class:`LoopConfig` and the geometry still apply).
    new_place: how p(Z | new place) is estimated. smoothing: pseudo-count of the training
    frequencies. temperature: log-likelihoods are divided by it before the posterior, because
    FAB-MAP's product over thousands of words is over-confident: untempered, one frame's evidence
    swamps the motion prior (the corridor's measured choices: docs/loops.md).
    """

    max_words: int = 12000
    p_detect: float = 0.39
    p_false: float = 0.05
    p_new: float = 0.05
    motion: float = 0.99
    min_p: float = 0.06
    new_place: str = "sampling"
    smoothing: float = 0.5
    temperature: float = 70.0

    def __post_init__(self) -> None:
        _need(self.max_words >= 2, f"max_words must be >= 2 (got {self.max_words})")
        _need(0 < self.p_false < self.p_detect < 1, "need 0 < p_false < p_detect < 1")
        _need(0 < self.p_new < 1 and 0 <= self.motion <= 1 and 0 < self.min_p <= 1,
              "need 0 < p_new < 1, 0 <= motion <= 1 and 0 < min_p <= 1")
        _choice("new-place model", self.new_place, NEW_PLACE)
        _need(self.smoothing > 0, f"smoothing must be > 0 (got {self.smoothing})")
        _need(self.temperature > 0, f"temperature must be > 0 (got {self.temperature})")


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure decisions; the defaults are measured on the corridor sequence (docs/loops.md).

    exclude_recent: the latest frames never match (a corridor still looks alike 40 frames on).
    sequence: frames of sequence evidence (1: single-frame decisions with ``min_ratio``).
    velocities: speed ratios of the revisit to the first visit that paths may follow. min_score:
    least mean z-score along the best path. min_ratio: with ``sequence=1``, least score against a
    candidate over the score against the previous frame (DBoW2). island_gap: most frames between
    members of an island, and between consecutive matches. consistency: frames in a row whose
    matches must advance together, each within ``island_gap`` frames of the last plus one.
    continuity: frames after an accepted loop during which a new loop must continue it (0: off): its
    match within ``island_gap`` plus half the frames since of where the last match, advancing at one
    of the ``velocities``, would be. train_frames: frames read ahead to train a vocabulary (when
    none is given) and to fix the idf weights. every: only every such frame of the source is used (a
    video's frame rate thinned). verify: the geometric check of the accepted pair (None:
    :data:`LOOP_VERIFY`, or :data:`LOOP_VERIFY_BINARY` for binary descriptors). method:
    ``"default"`` (the stages above) or ``"fabmap"`` (:class:`FabMapConfig`: FAB-MAP's posterior
    replaces the similarity, sequence and consistency stages; continuity and verification still gate
    the loops).
    embed_weight: with float descriptors, frames are compared by ``(h + w s) / (1 + w)`` of their
    Hamming embedding similarity h and bag-of-words score s (:class:`QueryConfig`), w this weight;
    None: by the score alone.
    """

    exclude_recent: int = 40
    sequence: int = 20
    velocities: tuple[float, ...] = (1.0,)
    min_score: float = 1.4
    min_ratio: float = 0.5
    consistency: int = 3
    island_gap: int = 3
    continuity: int = 20
    train_frames: int = 100
    every: int = 1
    verify: VerifyConfig | None = None
    method: str = "default"
    fabmap: FabMapConfig = field(default_factory=FabMapConfig)
    embed_weight: float | None = 1.0

    def __post_init__(self) -> None:
        _choice("loop method", self.method, LOOP_METHODS)
        _need(self.embed_weight is None or self.embed_weight >= 0,
              f"embed_weight must be >= 0 (got {self.embed_weight})")
        _need(self.exclude_recent >= 1, f"exclude_recent must be >= 1 (got {self.exclude_recent})")
        _need(self.sequence >= 1 and self.consistency >= 1 and self.island_gap >= 0,
              "need sequence >= 1, consistency >= 1 and island_gap >= 0")
        _need(self.continuity >= 0, f"continuity must be >= 0 (got {self.continuity})")
        _need(bool(self.velocities) and all(v > 0 for v in self.velocities),
              f"velocities must be positive (got {self.velocities})")
        _need(self.train_frames >= 1, f"train_frames must be >= 1 (got {self.train_frames})")
        _need(self.every >= 1, f"every must be >= 1 (got {self.every})")


@dataclass(frozen=True)
class ServeConfig:
    """The HTTP service (``vocabtree serve``).

    host, port: where it listens (loopback by default). max_upload_mb: largest request body; larger
    ones get 413 before they are read. write_wait: seconds a write waits for the writer lock
    (another process adding, or another upload) before it gets 503. retry_after: the seconds a 503
    asks the client to wait. thumbnail_side: longer side of thumbnails (made once per image).
    workers: queries computed at once (None: one per core); more wait their turn, so that each
    is answered as fast as the cores allow. page_size: images per page of ``GET /api/images``
    when no limit is given (the largest limit is 1000).
    """

    host: str = "127.0.0.1"
    port: int = 8000
    max_upload_mb: float = 20.0
    write_wait: float = 2.0
    retry_after: int = 5
    thumbnail_side: int = 256
    workers: int | None = None
    page_size: int = 100

    def __post_init__(self) -> None:
        _need(0 <= self.port <= 65535, f"port must be in 0..65535 (got {self.port})")
        _need(self.max_upload_mb > 0, f"max_upload_mb must be > 0 (got {self.max_upload_mb})")
        _need(self.write_wait >= 0 and self.retry_after >= 1, "need write_wait >= 0 and retry_after >= 1")
        _need(16 <= self.thumbnail_side <= 4096,
              f"thumbnail_side must be in 16..4096 (got {self.thumbnail_side})")
        _need(self.workers is None or self.workers >= 1, f"workers must be >= 1 (got {self.workers})")
        _need(1 <= self.page_size <= 1000, f"page_size must be in 1..1000 (got {self.page_size})")
