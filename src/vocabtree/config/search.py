"""Indexing and searching: :class:`IndexConfig` (fixed when a database is made), the query's
stages (:class:`QueryConfig`, :class:`VerifyConfig`, :class:`EmbeddingConfig`), adding and pairs."""

from __future__ import annotations

from dataclasses import dataclass, field

from .features import SEED_MAX
from .rules import INT64_MAX, checked_fields, need, one_of, rule

#: How a query uses whole-image descriptors (``QueryConfig.whole``).
WHOLE_MODES = ("off", "fuse", "only")


#: Word weightings and similarity scores (see :mod:`vocabtree.index.weights`, ``.scores``).
WEIGHTINGS = ("tf-idf", "tf", "idf", "binary")


SCORES = ("l1", "l2", "chi2", "kl", "bhattacharyya", "dot")


#: Tilt of a query's affine views (QueryConfig.affine_views): a camera turned by 60° = arccos(1/2);
#: with SIFT's own tolerance of about 45° either way, this covers views 45–70° off the axis.
AFFINE_TILT = 2.0


#: Chunks of 65,536 image ids a segment merge reads and writes at a time (:mod:`vocabtree.index.merge`):
#: its memory is about 3 GB a chunk at 1,000 words an image, however large the index.
MERGE_CHUNKS = 1


#: Match codes (:mod:`vocabtree.vocab.codes`) are relative to the node this many levels above the
#: leaves: the direct index verification matches in by default (``VerifyConfig.match_levels``).
CODE_LEVELS = 4


#: How a database keeps its features for verification (:class:`IndexConfig` ``keypoints``).
KEYPOINT_FORMS = ("compact", "full")
#: Where a database's idf comes from (:class:`IndexConfig` ``idf``).
IDF_SOURCES = ("images", "vocabulary")


#: Most affine views of a query (ASIFT's tilt 2 needs about 5; each view is one more extraction).
AFFINE_VIEWS_MAX = 32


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
    idf (:data:`IDF_SOURCES`): "images" weighs words by ``ln(N / N_t)`` over the database's own
    images (a sharded database's over all its shards), following every add and remove, so that a
    change to one shard changes every image's norm; "vocabulary" by the weights the vocabulary
    carries from its training images (:attr:`~vocabtree.Vocabulary.idf`, as DBoW2 does): fixed, so
    an image added changes no other image's norm, and the shards of a sharded database score
    alone (opening or refreshing one reads no postings of the others).
    """

    weighting: str = one_of("tf-idf", WEIGHTINGS, "weighting")
    score: str = one_of("l1", SCORES, "score")
    score_levels: int = rule(4, 1, 12)
    beam: int = rule(3, 1, 64)
    keypoints: str = one_of("compact", KEYPOINT_FORMS, "keypoints")
    whole: bool = False
    idf: str = one_of("images", IDF_SOURCES, "idf")

    def __post_init__(self) -> None:
        checked_fields(self)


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
    geometrically and re-rank, verified first. patience: verification goes down the candidates
    in score order and stops once this many in a row show no spatial evidence (fewer than
    ``min_inliers`` inliers among their matches: unrelated images), and the answer is then
    settled: query expansion runs only when it was not, or when a tried candidate had that much
    evidence without being verified (0: every one of ``verify_top`` is verified, and expansion
    always runs; docs/verification.md). verify_config: how. expand: the words of the best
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
    score: str | None = one_of(None, SCORES, "score")
    stop_words: int = rule(0, 0, INT64_MAX)
    min_score: float | None = None
    max_id: int | None = rule(None, None, INT64_MAX)
    verify: bool = True
    verify_top: int = rule(20, 1, 100_000)
    patience: int = rule(4, 0, 100_000)
    verify_config: VerifyConfig = field(default_factory=VerifyConfig)
    expand: int = rule(5, 0, 1000)
    embed_top: int = rule(100, 0, 1_000_000)
    embed_weight: float = rule(1.0, 0)
    affine_views: int = rule(0, 0, AFFINE_VIEWS_MAX)
    whole: str = one_of("off", WHOLE_MODES, "whole")

    def __post_init__(self) -> None:
        checked_fields(self)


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

