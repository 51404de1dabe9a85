"""Row-wise vector operations the stepping core's modules share (docs/performance_notes.md says why
they are written as broadcast products)."""

from __future__ import annotations

import numpy as np


def dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (n, 3) arrays: (n,)."""
    return (a * b).sum(axis=1)


def in_axes(rel: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """``rel @ xmat`` row by row: offsets (..., 3) in the frames ``xmat`` (..., 3, 3) (MuJoCo's
    geom_xmat, columns the axes), (..., 3)."""
    return (rel[..., None] * xmat).sum(axis=-2)
