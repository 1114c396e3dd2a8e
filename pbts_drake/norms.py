"""Euclidean norms of small arrays with np.linalg.norm's arithmetic but not its dispatch.

The servo loop takes a few dozen norms of 2- to 6-vectors and (N, 3) arrays a step, where
np.linalg.norm's argument handling costs more than the sums; these give the same numbers.
"""

from __future__ import annotations

import math

import numpy as np


def vector_norm(v: np.ndarray) -> float:
    """|v| of a real 1-D array (np.linalg.norm(v): the square root of v . v)."""
    return math.sqrt(float(v @ v))


def row_norms(vectors: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """The norm of each row of a real (N, k) array (np.linalg.norm(vectors, axis=1))."""
    return np.sqrt(np.add.reduce(vectors * vectors, axis=1, keepdims=keepdims))
