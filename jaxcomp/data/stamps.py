"""Timestamp matching shared by the importers (rosbags, TUM RGB-D): the nearest stamp of a
sorted list, and the frames kept by a ``--rate`` clock."""

from __future__ import annotations

import numpy as np

__all__ = ["nearest_index", "select_rate"]


def nearest_index(stamps: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the stamp nearest each query (the earlier one on a tie).

    Args:
      stamps: (N,) sorted stamps, N >= 1 (any numeric type; int64 nanoseconds stay exact).
      query: (M,) stamps to match.

    Returns:
      (M,) int64 indices into ``stamps``.
    """
    stamps = np.asarray(stamps)
    query = np.asarray(query)
    if stamps.size == 1:
        return np.zeros(query.shape, dtype=np.int64)
    k = np.clip(np.searchsorted(stamps, query), 1, stamps.size - 1)
    return np.where(query - stamps[k - 1] <= stamps[k] - query, k - 1, k).astype(np.int64)


def select_rate(stamps_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """The frames a clock at ``rate_hz`` keeps: the one nearest each tick t0 + k / rate_hz of a
    clock started at the first frame, each frame at most once.

    Args:
      stamps_s: (N,) strictly increasing frame times [s], N >= 1.
      rate_hz: the clock's rate, > 0.

    Returns:
      (K,) int64 sorted indices into ``stamps_s``.
    """
    stamps_s = np.asarray(stamps_s, dtype=np.float64)
    if stamps_s.size == 1:
        return np.zeros(1, dtype=np.int64)
    t0, t1 = stamps_s[0], stamps_s[-1]
    ticks = t0 + np.arange(int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1) / rate_hz
    return np.unique(nearest_index(stamps_s, ticks))
