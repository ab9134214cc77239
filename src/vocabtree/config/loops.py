"""Loop closure and sequences: the loop detector (:class:`LoopConfig`), FAB-MAP
(:class:`FabMapConfig`) and the sequence matcher (:class:`SequenceConfig`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .rules import INT64_MAX, checked_fields, need, one_of, rule
from .search import VerifyConfig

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
    new_place: str = one_of("sampling", NEW_PLACE, "new-place model")
    smoothing: float = rule(0.5, 0)
    temperature: float = rule(70.0, 0)

    def __post_init__(self) -> None:
        checked_fields(self)
        need(0 < self.p_false < self.p_detect < 1, "need 0 < p_false < p_detect < 1")
        need(0 < self.p_new < 1 and self.min_p > 0, "need 0 < p_new < 1 and min_p > 0")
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
    method: str = one_of("default", LOOP_METHODS, "loop method")
    fabmap: FabMapConfig = field(default_factory=FabMapConfig)
    embed_weight: float | None = rule(1.0, 0)

    def __post_init__(self) -> None:
        checked_fields(self)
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

