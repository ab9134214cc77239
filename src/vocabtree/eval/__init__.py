"""Evaluation: dataset layouts, metrics, and runs that train, index and query as the CLI does."""

from .datasets import Benchmark, groups, holidays, homography, oxford, traversed, ukbench, vpr
from .metrics import average_precision, corner_error, metrics, ns_score, precision_recall, recall_at
from .run import Settings, run

__all__ = [
    "Benchmark", "Settings", "average_precision", "corner_error", "groups", "holidays", "homography",
    "metrics", "ns_score", "oxford", "precision_recall", "recall_at", "run", "traversed", "ukbench",
    "vpr",
]
