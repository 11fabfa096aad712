"""Resampling onto the output clock: the ``k / fps`` grid and the nearest source sample of each time."""

from __future__ import annotations

import numpy as np


def resample_grid(duration_s: float, fps: int) -> np.ndarray:
    """Output times ``k / fps`` covering ``[0, duration_s]`` (the last one not past the end)."""
    n = int(np.floor(duration_s * fps + 1e-6)) + 1
    return np.arange(n, dtype=np.float64) / fps


def nearest_indices(src_t: np.ndarray, query_t: np.ndarray) -> np.ndarray:
    """Index of the nearest ``src_t`` sample for each query time (images: nearest frame)."""
    src_t = np.asarray(src_t, dtype=np.float64)
    j = np.clip(np.searchsorted(src_t, query_t), 1, len(src_t) - 1)
    left_closer = (query_t - src_t[j - 1]) <= (src_t[j] - query_t)
    return np.where(left_closer, j - 1, j).astype(np.int64)
