"""Every setting of vocabtree, each default written once, validated once at construction.

The command line, evaluation, database headers and (later) the HTTP schemas are built from these
frozen dataclasses; code below the :class:`~vocabtree.Database` façade trusts them. A change is a
new object (``dataclasses.replace(config, top=5)``), which validates again.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar

from ..errors import ParameterError  # noqa: F401 - what the checks raise
from .rules import (  # noqa: F401 - the checks and builders, used across the house
    INT64_MAX,
    check,
    checked_fields,
    choice,
    default,
    from_dict,
    kind_of_field,
    need,
    rule,
    rule_of,
    updated,
)

#: Descriptor kinds (see :mod:`vocabtree.features.extractors`), float ones first.
FEATURE_KINDS = ("sift", "rootsift", "orb", "brisk", "akaze")
#: How a query uses whole-image descriptors (``QueryConfig.whole``).
WHOLE_MODES = ("off", "fuse", "only")
#: Word weightings and similarity scores (see :mod:`vocabtree.index.weights`, ``.scores``).
WEIGHTINGS = ("tf-idf", "tf", "idf", "binary")
SCORES = ("l1", "l2", "chi2", "kl", "bhattacharyya", "dot")
#: How a vocabulary keeps float centres (see :class:`TreeConfig`).
CENTRES = ("exact", "float16", "uint8")
#: Tilt of a query's affine views (QueryConfig.affine_views): a camera turned by 60° = arccos(1/2);
#: with SIFT's own tolerance of about 45° either way, this covers views 45–70° off the axis.
AFFINE_TILT = 2.0

#: Chunks of 65,536 image ids a segment merge reads and writes at a time (:mod:`vocabtree.index.merge`):
#: its memory is about 3 GB a chunk at 1,000 words an image, however large the index.
MERGE_CHUNKS = 1
#: Largest random seed (NumPy's legacy generators and numba take 32 bits).
SEED_MAX = 2**32 - 1
#: Most images in one page of the service's catalogue.
PAGE_MAX = 1000
#: How deeply an upload's metadata may nest (JSON objects and arrays): deeper is refused (400).
METADATA_DEPTH = 32
#: Most worker processes of ``--dask local:N`` per core (each holds a vocabulary and its own
#: Python; past this a laptop only swaps: start a scheduler and workers for more).
DASK_LOCAL_PER_CORE = 4
#: Match codes (:mod:`vocabtree.vocab.codes`) are relative to the node this many levels above the
#: leaves: the direct index verification matches in by default (``VerifyConfig.match_levels``).
CODE_LEVELS = 4
#: How a database keeps its features for verification (:class:`IndexConfig` ``keypoints``).
KEYPOINT_FORMS = ("compact", "full")
#: Most affine views of a query (ASIFT's tilt 2 needs about 5; each view is one more extraction).
AFFINE_VIEWS_MAX = 32

@dataclass(frozen=True)
class FeatureConfig:
    """How features are extracted; stored with every vocabulary so databases extract alike.

    kind: one of :data:`FEATURE_KINDS`. max_features: cap per image (strongest kept).
    max_side: larger images are shrunk to this longer side. min_side: smaller images are enlarged
    to this longer side (tiny robot frames). max_pixels: images with more pixels are refused
    unread (decompression bombs). grid: keypoints are spread over a grid x grid partition of the
    image (as ORB-SLAM spreads its features); 0 or 1 keeps the strongest. first_octave: where
    SIFT's scale space starts, as in COLMAP and VLFeat: -1 at the image doubled (OpenCV's own SIFT,
    four times the pixels of the image itself, about 3/4 of the time), 0 at the working resolution
    (a quarter of the cost, fewer fine features; docs/tuning.md measures both); SIFT kinds only.
    """

    kind: str = "sift"
    max_features: int = rule(1000, 1, 1_000_000)
    max_side: int = rule(1024, 1, 65_536)
    min_side: int = rule(640, 1, 65_536)
    max_pixels: int = rule(100_000_000, 1, INT64_MAX)
    grid: int = rule(4, 0, 64)
    first_octave: int = rule(-1, -1, 0)

    #: Settings added after vocabularies were first saved, with the value every earlier
    #: vocabulary was extracted with: what a stored setting without them means.
    LEGACY: ClassVar[dict[str, object]] = {"first_octave": -1}

    def __post_init__(self) -> None:
        checked_fields(self)
        choice("feature", self.kind, FEATURE_KINDS)
        need(self.first_octave == -1 or self.kind in ("sift", "rootsift"),
             f"first_octave applies to SIFT kinds only (got {self.first_octave} with {self.kind})")
        need(self.min_side <= self.max_side,
              f"need min_side <= max_side (got {self.min_side}, {self.max_side})")

    @property
    def binary(self) -> bool:
        """True for binary descriptors (Hamming distance)."""
        return self.kind in ("orb", "brisk", "akaze")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def stored(cls, d: dict) -> FeatureConfig:
        """The settings a saved vocabulary records (those it predates at their :attr:`LEGACY` value)."""
        return from_dict(cls, {**cls.LEGACY, **d})

    def identity(self) -> dict:
        """:meth:`to_dict` without the settings at their :attr:`LEGACY` value, so that what a
        vocabulary's digest hashes is unchanged by settings added after it was saved."""
        return {k: v for k, v in self.to_dict().items() if self.LEGACY.get(k, object()) != v}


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

    branching: int = rule(10, 2, 1024)
    depth: int = rule(6, 1, 12)
    sample: int = rule(1_000_000, 2, INT64_MAX)
    max_iter: int = rule(25, 1, 10_000)
    tol: float = rule(1e-4, 0)
    seed: int = rule(0, 0, SEED_MAX)
    centres: str = "exact"

    def __post_init__(self) -> None:
        checked_fields(self)
        need(self.sample >= self.branching, f"sample must be >= branching (got {self.sample})")
        choice("centres", self.centres, CENTRES)


@dataclass(frozen=True)
class IndexConfig:
    """How a database indexes images; fixed when the database is created (its header).

    weighting: word weights (:data:`WEIGHTINGS`). score: the default similarity
    (:data:`SCORES`). score_levels: index terms per feature, the leaf and its ancestors up to this
    many levels (Nistér & Stewénius score every level; the coarser terms forgive descent errors;
    docs/tuning.md). beam: width of the tree descent quantising database and query features
    (1: greedy; 3 expands the 3 nearest nodes of every level). keypoints: what is kept of each
    feature for verification (:data:`KEYPOINT_FORMS`): "compact" keeps float descriptors as
    16-byte match codes and positions as 16-bit fractions of the image (40 bytes a SIFT feature;
    ``update-vocab`` then reads the images again), "full" the descriptors themselves (156 bytes);
    binary descriptors are kept as they are either way (docs/formats.md). whole: every image also
    keeps its whole-image descriptor (HOG and DenseVLAD, :mod:`vocabtree.features.whole`; 16,580
    bytes an image with a SIFT tree of branching 10), which ``QueryConfig.whole`` queries by:
    what holds across seasons and on frames too small for local features (docs/conditions.md).
    """

    weighting: str = "tf-idf"
    score: str = "l1"
    score_levels: int = rule(4, 1, 12)
    beam: int = rule(3, 1, 64)
    keypoints: str = "compact"
    whole: bool = False

    def __post_init__(self) -> None:
        checked_fields(self)
        choice("weighting", self.weighting, WEIGHTINGS)
        choice("score", self.score, SCORES)
        choice("keypoints", self.keypoints, KEYPOINT_FORMS)


@dataclass(frozen=True)
class VerifyConfig:
    """Geometric verification (defaults measured in docs/verification.md).

    ratio: Lowe's ratio test, nearest against second nearest in the node. match_levels: the
    direct index groups features by their node this many levels above the leaves (float
    descriptors of a compact store match within their codes' node, :data:`CODE_LEVELS`).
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
    guided_radius: once a homography is accepted, every query feature is matched to the
    candidate's features within this many detection pixels of its projection (ratio test among
    them) and the model refitted on that consensus (0: off; docs/verification.md).
    guided_rounds: at most this many rounds of it, each from the model the last one refitted,
    until its matches no longer change (one round keeps the first model's errors: the matches
    are those near its projections).
    """

    ratio: float = rule(0.9, 0, 1)
    match_levels: int = rule(CODE_LEVELS, 0, 12)
    threshold: float = rule(4.0, 0)
    threshold_fundamental: float = rule(2.0, 0)
    min_inliers: int = rule(12, 4, 1_000_000)
    min_inliers_fundamental: int = rule(15, 8, 1_000_000)
    min_share_fundamental: float = rule(0.2, 0, 1)
    planar_ratio: float = rule(0.7, 0, 1)
    max_iters: int = rule(500, 1, 1_000_000)
    confidence: float = rule(0.999, 0, 1)
    shape_rotation: float = rule(30.0, 0, 180)
    shape_scale: float = rule(2.0, 1)
    hypothesis_tolerance: float = rule(32.0, 0)
    max_hypotheses: int = rule(300, 1, 1_000_000)
    min_consensus: int = rule(6, 1, 1_000_000)
    contrast: float = rule(2.0, 0)
    contrast_cap: int = rule(30, 0, 1_000_000)
    guided_radius: float = rule(2.0, 0)
    guided_rounds: int = rule(5, 1, 100)

    def __post_init__(self) -> None:
        checked_fields(self)
        need(self.planar_ratio > 0 and self.ratio > 0, "need planar_ratio > 0 and ratio > 0")
        need(self.threshold > 0 and self.threshold_fundamental > 0, "thresholds must be > 0")
        need(0 < self.confidence < 1, f"confidence must be strictly between 0 and 1 (got {self.confidence})")
        need(self.shape_rotation > 0 and self.shape_scale > 1, "need shape_rotation > 0 and shape_scale > 1")
        need(self.hypothesis_tolerance > 0, "hypothesis_tolerance must be > 0")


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

    bits: int = rule(64, 64, 64)
    level_nodes: int = rule(10_000, 2, INT64_MAX)
    seed: int = rule(20080, 0, SEED_MAX)
    max_distance: int = rule(28, 0, 64)
    sigma: float = rule(16.0, 0)

    def __post_init__(self) -> None:
        checked_fields(self)
        need(self.sigma > 0, f"sigma must be > 0 (got {self.sigma})")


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
    (0: off): h (embedding similarity) and s (bag-of-words score), each standardised against the
    shortlist (less its median, over its median absolute deviation), summed with ``embed_weight``
    on s and divided by what a perfect match sums to (1 for the same image under every score, about
    0 for a typical candidate; :class:`~vocabtree.vocab.embedding.Fusion`); the others score as if h were
    0. Hits then carry, are ordered by, and ``min_score`` applies to that score. affine_views: the
    candidates the query does not verify are verified again against this many affine views of
    it (ASIFT's tilts, :mod:`vocabtree.features.views`: photos 45–70° off the query's axis; 0:
    off); the query must then be an image, not :class:`Features` without views. whole
    (:data:`WHOLE_MODES`, a database made with ``IndexConfig.whole``): "only" ranks every image by
    its whole-image similarity instead of the bag of words (no embedding, no expansion: both are
    the bag of words'; no verification of a query narrower than 128 px, whose local features are
    interpolated); "fuse" adds that similarity (z-scored
    over the database) to the shortlist's bag-of-words score (standardised against it), the whole
    image's best candidates joining the shortlist; "off": not used (docs/conditions.md).
    """

    top: int = rule(10, 1, INT64_MAX)
    score: str | None = None
    stop_words: int = rule(0, 0, INT64_MAX)
    min_score: float | None = None
    max_id: int | None = rule(None, None, INT64_MAX)
    verify: bool = True
    verify_top: int = rule(20, 1, 100_000)
    verify_config: VerifyConfig = field(default_factory=VerifyConfig)
    expand: int = rule(5, 0, 1000)
    embed_top: int = rule(100, 0, 1_000_000)
    embed_weight: float = rule(1.0, 0)
    affine_views: int = rule(0, 0, AFFINE_VIEWS_MAX)
    whole: str = "off"

    def __post_init__(self) -> None:
        checked_fields(self)
        if self.score is not None:
            choice("score", self.score, SCORES)
        choice("whole", self.whole, WHOLE_MODES)


@dataclass(frozen=True)
class AddConfig:
    """Adding images. batch_size: images per atomic commit (a killed add keeps its finished
    batches). workers: threads that extract features (None: one per core). wait: seconds a writer
    waits for another writer's lock before giving up (0: give up at once; the default outlasts
    a server's commit of an upload, tens of milliseconds). shards: an add that
    creates its database makes it of this many shards (None: one plain database)."""

    batch_size: int = rule(256, 1, 1_000_000)
    workers: int | None = rule(None, 1, 4096)
    wait: float = rule(5.0, 0)
    shards: int | None = rule(None, 1, 1024)

    def __post_init__(self) -> None:
        checked_fields(self)


@dataclass(frozen=True)
class PairsConfig:
    """Image pairs for matching (hloc's / COLMAP's pair lists). top: other images kept per image.
    directed: one line per (image, neighbour), else each unordered pair once. query: how each
    image queries the others through the search pipeline (its ``top`` is ``top``; the image itself
    is left out)."""

    top: int = rule(20, 1, 1_000_000)
    directed: bool = False
    #: verification is asked for (``--verify``): a pair list feeds a matcher that verifies anyway
    query: QueryConfig = field(default_factory=lambda: QueryConfig(verify=False))

    def __post_init__(self) -> None:
        checked_fields(self)


#: Verification of a loop candidate. The sequence evidence has already picked the place, so the
#: geometry only has to agree: at least 12 inliers of either model, with no share of the matches
#: required. On the 160x120 corridor frames true revisits give fundamental matrices of 11-25
#: inliers, short of what a retrieval query needs to be verified (docs/loops.md). No guided
#: matching: it refines an accepted model, and a loop needs only the verdict, which comes before
#: it (on the corridor with ORB it took a frame's p95 from 0.79-0.97 to 0.97-1.33 x its ORB
#: extraction; the same loops either way).
LOOP_VERIFY = VerifyConfig(min_inliers=12, min_inliers_fundamental=12, min_share_fundamental=0.0,
                           guided_radius=0.0)
#: The same for binary descriptors (ORB, BRISK, AKAZE), whose chance matches are more frequent: a
#: fundamental matrix needs 15 inliers. On the corridor, ORB's wrong loops (to the second
#: traversal's own frames 45-49 back) had fundamental matrices of 13-14 inliers, SIFT's true
#: revisits 12 and more; at 15 for both, SIFT's recall fell from 0.40 to 0.24 (docs/loops.md).
LOOP_VERIFY_BINARY = VerifyConfig(min_inliers=12, min_inliers_fundamental=15, min_share_fundamental=0.0,
                                  guided_radius=0.0)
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
    is uniform over the places). min_p: least posterior of the best place to accept a new loop;
    min_p_continued: the least for a place that carries on the last accepted loop within
    ``continuity`` frames (never more than min_p; hysteresis; the temporal consistency of
    :class:`LoopConfig` and the geometry apply to both). On the corridor with SIFT, min_p 0.06
    alone accepted 3 wrong loops (posteriors 0.060-0.083) on OpenCV 4.14; 0.08-0.10 with
    0.02-0.05 to carry on kept precision 1.00 at recall 0.33-0.43 (docs/loops.md).
    new_place: how p(Z | new place) is estimated. smoothing: pseudo-count of the training
    frequencies. temperature: log-likelihoods are divided by it before the posterior, because
    FAB-MAP's product over thousands of words is over-confident: untempered, one frame's evidence
    swamps the motion prior (the corridor's measured choices: docs/loops.md).
    """

    max_words: int = rule(12000, 2, INT64_MAX)
    p_detect: float = rule(0.39, 0, 1)
    p_false: float = rule(0.05, 0, 1)
    p_new: float = rule(0.05, 0, 1)
    motion: float = rule(0.99, 0, 1)
    min_p: float = rule(0.09, 0, 1)
    min_p_continued: float = rule(0.03, 0, 1)
    new_place: str = "sampling"
    smoothing: float = rule(0.5, 0)
    temperature: float = rule(70.0, 0)

    def __post_init__(self) -> None:
        checked_fields(self)
        need(0 < self.p_false < self.p_detect < 1, "need 0 < p_false < p_detect < 1")
        need(0 < self.p_new < 1 and self.min_p > 0, "need 0 < p_new < 1 and min_p > 0")
        choice("new-place model", self.new_place, NEW_PLACE)
        need(self.smoothing > 0 and self.temperature > 0, "need smoothing > 0 and temperature > 0")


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

    exclude_recent: int = rule(40, 1, INT64_MAX)
    sequence: int = rule(20, 1, 100_000)
    velocities: tuple[float, ...] = (1.0,)
    min_score: float = 1.4
    min_ratio: float = rule(0.5, 0)
    consistency: int = rule(3, 1, 100_000)
    island_gap: int = rule(3, 0, 100_000)
    continuity: int = rule(20, 0, INT64_MAX)
    train_frames: int = rule(100, 1, INT64_MAX)
    every: int = rule(1, 1, INT64_MAX)
    verify: VerifyConfig | None = None
    method: str = "default"
    fabmap: FabMapConfig = field(default_factory=FabMapConfig)
    embed_weight: float | None = rule(1.0, 0)

    def __post_init__(self) -> None:
        checked_fields(self)
        choice("loop method", self.method, LOOP_METHODS)
        need(bool(self.velocities) and all(math.isfinite(v) and v > 0 for v in self.velocities),
              f"velocities must be positive (got {', '.join(f'{v:g}' for v in self.velocities) or 'none'})")


#: Relative speeds a sequence query searches (reference frames per query frame): 2^(k/6) for
#: k = -6..9 either way, 0.5 to 2.8 times the reference's pace forwards or backwards. The step,
#: 12 % a speed, is about what ten frames can tell apart. Speed 0 (a stop) is left out: on the
#: corridor it took matches from moving frames (recall@1 0.970 -> 0.928 at seed 0; docs/sequences.md);
#: a stop of a few frames is followed by the slowest speeds.
SEQUENCE_SPEEDS = tuple(sorted(s * round(2 ** (k / 6), 4) for k in range(-6, 10) for s in (1, -1)))


@dataclass(frozen=True)
class SequenceConfig:
    """Sequence queries across traversals (SeqSLAM, Milford & Wyeth 2012; docs/sequences.md).

    length: query frames, the latest ones, whose scores against the reference traversal decide a
    frame (fewer at the start). speeds: relative speeds searched (reference frames per query
    frame; negative: the query runs the route backwards). temperature: a place's evidence is
    ``temperature * log mean exp(P / temperature)`` over the speeds of the paths ``P`` ending there
    (the mean z-score along each), so that a place many speeds reach beats one a single lucky
    speed reaches (0 would be the best path alone). spread: the match is the evidence-weighted
    centre of the reference frames within this many of the best one. window: a frame's score is
    its evidence over the best evidence more than this many reference frames away. hold: a frame
    whose best evidence exceeds that of the place the previous answer predicts (its match moved
    on by its speed) by less than this keeps the prediction (0: off), so a stop in front of a
    scene that repeats (a station, a tunnel) is crossed at the speed the route was followed at.
    """

    length: int = rule(10, 1, 10_000)
    speeds: tuple[float, ...] = SEQUENCE_SPEEDS
    temperature: float = rule(0.3, 0)
    spread: int = rule(4, 0, 10_000)
    window: int = rule(5, 0, 10_000)
    hold: float = rule(0.0, 0)

    def __post_init__(self) -> None:
        checked_fields(self)
        need(bool(self.speeds) and all(math.isfinite(v) for v in self.speeds),
             f"speeds must be finite numbers (got {self.speeds})")
        need(self.temperature > 0, f"temperature must be > 0 (got {self.temperature})")


#: SeqSLAM's own speeds (Milford & Wyeth 2012: 0.8-1.25 reference frames a query frame).
SEQSLAM_SPEEDS = tuple(round(0.8 + 0.05 * k, 2) for k in range(10))
#: Sequences over whole-image scores (``QueryConfig.whole``; docs/conditions.md): SeqSLAM's
#: speeds forward, the best path's end as the match (its z-scores peak on the place itself, not
#: around it as the bag of words' do), and the route held through stops. Nordland, 3,340 places:
#: 0.836 without hold, 0.955 with 0.4.
SEQUENCE_WHOLE = SequenceConfig(speeds=SEQSLAM_SPEEDS, temperature=0.01, spread=0, hold=0.4)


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
    port: int = rule(8000, 0, 65535)
    max_upload_mb: float = rule(20.0, 0.001, 1_000_000)
    write_wait: float = rule(2.0, 0)
    retry_after: int = rule(5, 1, 86_400)
    thumbnail_side: int = rule(256, 16, 4096)
    workers: int | None = rule(None, 1, 4096)
    page_size: int = rule(100, 1, PAGE_MAX)

    def __post_init__(self) -> None:
        checked_fields(self)


@dataclass(frozen=True)
class ListConfig:
    """A page of a database's catalogue, by id (``vocabtree list``, ``GET /api/images``).
    offset: images skipped; limit: images listed at most (None: all; the service caps it at
    :data:`PAGE_MAX`)."""

    offset: int = rule(0, 0, INT64_MAX)
    limit: int | None = rule(None, 1, INT64_MAX)

    def __post_init__(self) -> None:
        checked_fields(self)
