"""The CASE waypoint rule (paper, Sec. III-B): the reference frame R_I with the same
fraction of progress as the agent, k steps ahead: p / T = t / N, I = min(p + k, T)."""

from __future__ import annotations

import numpy as np


def progress_index(t: int | np.ndarray, n: int | np.ndarray,
                   T: int | np.ndarray) -> int | np.ndarray:
    """p = round(t * T / N), rounding halves up (not to even) so that it is the same in
    Python, numpy and torch; t beyond N is clamped to the reference's end."""
    t, n, T = np.asarray(t), np.asarray(n), np.asarray(T)
    if np.any(n <= 0):
        raise ValueError(f"waypoint: N must be >= 1, got {n}")
    p = np.minimum(np.floor(t * T / n + 0.5).astype(np.int64), T)
    return int(p) if p.ndim == 0 else p


def lookahead_index(p: int | np.ndarray, k: int, T: int | np.ndarray) -> int | np.ndarray:
    """I = min(p + k, T): k reference frames past the progress index p (however p was
    found: from the step count, or from the latent match of the agent to the reference)."""
    if k < 0:
        raise ValueError(f"waypoint: k must be >= 0, got {k}")
    i = np.minimum(np.asarray(p) + k, np.asarray(T))
    return int(i) if np.ndim(i) == 0 else i


def waypoint_index(t: int | np.ndarray, n: int | np.ndarray, T: int | np.ndarray,
                   k: int) -> int | np.ndarray:
    """The waypoint R_I of the agent at step t of an episode of expected length N."""
    return lookahead_index(progress_index(t, n, T), k, T)
