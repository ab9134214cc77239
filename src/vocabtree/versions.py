"""The versions a figure depends on: vocabtree's and those of Python, NumPy, OpenCV and numba
(OpenCV's SIFT and numba's float reductions change results between releases, so every benchmark
JSON, evaluation and ``vocabtree --version`` records them)."""

from __future__ import annotations

import platform

import cv2
import numba
import numpy as np


def versions() -> dict[str, str]:
    """``{"vocabtree": ..., "python": ..., "numpy": ..., "opencv": ..., "numba": ...}``."""
    from . import __version__

    return {"vocabtree": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "numba": numba.__version__}


def versions_line() -> str:
    """``vocabtree 0.1.0 (Python 3.11.7, NumPy 2.4.6, OpenCV 4.14.0, numba 0.68.1)``."""
    v = versions()
    return (f"vocabtree {v['vocabtree']} (Python {v['python']}, NumPy {v['numpy']}, OpenCV {v['opencv']}, "
            f"numba {v['numba']})")
