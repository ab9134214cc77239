"""Feature extraction and vocabulary training: the descriptor kinds, :class:`FeatureConfig`
and :class:`TreeConfig`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

from .rules import INT64_MAX, checked_fields, from_dict, need, one_of, rule


@dataclass(frozen=True)
class FeatureKind:
    """A descriptor kind: its ``name``, whether it is ``binary`` (Hamming distance), its ``size``
    (values, or bytes for binary kinds) and whether it is SIFT's (``sift``: a scale space with
    an upsampled octave; what a COLMAP database stores)."""

    name: str
    binary: bool
    size: int
    sift: bool = False


#: The one table of descriptor kinds, float ones first: the extractors
#: (:mod:`vocabtree.features.extractors`), :class:`FeatureConfig`, DBoW's imports and COLMAP's
#: conversions read it.
FEATURES = {k.name: k for k in (FeatureKind("sift", False, 128, sift=True),
                                 FeatureKind("rootsift", False, 128, sift=True),
                                 FeatureKind("orb", True, 32), FeatureKind("brisk", True, 64),
                                 FeatureKind("akaze", True, 61))}
#: The descriptor kinds' names, float ones first.
FEATURE_KINDS = tuple(FEATURES)


#: How a vocabulary keeps float centres (see :class:`TreeConfig`).
CENTRES = ("exact", "float16", "uint8")


#: Largest random seed (NumPy's legacy generators and numba take 32 bits).
SEED_MAX = 2**32 - 1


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

    kind: str = one_of("sift", FEATURE_KINDS, "feature")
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
        need(self.first_octave == -1 or FEATURES[self.kind].sift,
             f"first_octave applies to SIFT kinds only (got {self.first_octave} with {self.kind})")
        need(self.min_side <= self.max_side,
              f"need min_side <= max_side (got {self.min_side}, {self.max_side})")

    @property
    def binary(self) -> bool:
        """True for binary descriptors (Hamming distance)."""
        return FEATURES[self.kind].binary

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
    centres: str = one_of("exact", CENTRES, "centres")

    def __post_init__(self) -> None:
        checked_fields(self)
        need(self.sample >= self.branching, f"sample must be >= branching (got {self.sample})")

