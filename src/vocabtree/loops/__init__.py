"""Loop-closure detection: the staged detector, sequence evidence, and the sequence pipeline."""

from .detector import FrameResult, Loop, LoopDetector
from .pipeline import detect, sample_idf

__all__ = ["FrameResult", "Loop", "LoopDetector", "detect", "sample_idf"]
