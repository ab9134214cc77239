"""Loop-closure detection: the staged detector, sequence evidence, and the sequence pipeline, and
sequence queries across traversals."""

from .detector import FrameResult, Loop, LoopDetector
from .pipeline import detect, sample_idf
from .traversal import SequenceAnswer, SequenceMatcher

__all__ = ["FrameResult", "Loop", "LoopDetector", "SequenceAnswer", "SequenceMatcher", "detect", "sample_idf"]
