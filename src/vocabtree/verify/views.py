"""Verification through a query's affine views (:mod:`vocabtree.features.views`): a candidate
the query does not verify is matched against each view, and the best outcome is kept, its model
expressed in the query's own pixels."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..features.views import View
from .models import Verification


def through_view(v: Verification, view: View, k: int) -> Verification:
    """``v``, the verification of the ``k``-th view (1-based), in the query's pixels: the model
    composed with the view's map (a homography's and a fundamental matrix's alike: they take the
    view's points, which are ``view.matrix`` times the query's), the inliers' query points mapped
    back."""
    back = np.linalg.inv(view.matrix)
    xy = view.features.xy[v.pairs[:, 0]].astype(np.float64)
    pts = (np.c_[xy, np.ones(len(xy))] @ back.T)[:, :2].astype(np.float32)
    matrix = None
    if v.matrix is not None:
        matrix = v.matrix @ view.matrix
        matrix = matrix / matrix[2, 2] if v.model == "homography" else matrix / np.linalg.norm(matrix)
    return replace(v, matrix=matrix, view=k, query_xy=pts)


def better(a: Verification, b: Verification) -> bool:
    """Whether ``a`` is the better outcome: verified before not, then more inliers, then the
    wider consensus."""
    return (a.verified, a.evidence, a.consensus) > (b.verified, b.evidence, b.consensus)
