"""Task metrics, defined once and used by the agent, the harness and every report.

**Success** (the definition used everywhere): the pendulum tip stays within ``goal_radius``
(0.2 m) of its upright position for the whole last ``hold_seconds`` (1 s) of the episode,
whatever the episode's length (4 s by default, longer when the horizon grew).
"""
from __future__ import annotations

import numpy as np

GOAL_RADIUS = 0.2
HOLD_SECONDS = 1.0


def _distances(distances) -> np.ndarray:
    d = np.asarray(distances, dtype=float)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"distances must be a non-empty 1-D sequence, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError("distances contain NaN or inf")
    return d


def is_success(distances, dt: float, goal_radius: float = GOAL_RADIUS,
               hold_seconds: float = HOLD_SECONDS) -> bool:
    """``distances [T]``: distance to the goal after each step (``d_1..d_T``); ``dt`` step.

    True if every one of the last ``round(hold_seconds / dt)`` distances is below
    ``goal_radius``.
    """
    d = _distances(distances)
    k = max(1, int(round(hold_seconds / dt)))
    if d.size < k:
        return False
    return bool(np.all(d[-k:] < goal_radius))


def completion_time(distances, dt: float, goal_radius: float = GOAL_RADIUS):
    """First time (s) after which the distance stays below ``goal_radius`` to the end of the
    episode; ``None`` if the final distance is outside the goal region. ``distances[t]`` is the
    distance at time ``(t + 1) dt``."""
    d = _distances(distances)
    inside = d < goal_radius
    if not inside[-1]:
        return None
    outside = np.nonzero(~inside)[0]
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return round((first + 1) * dt, 10)   # no float noise such as 2.2000000000000003


def cumulative_cost(costs) -> float:
    """``J = sum_t c_t`` over an episode."""
    c = np.asarray(costs, dtype=float)
    if c.ndim != 1:
        raise ValueError(f"costs must be 1-D, got shape {c.shape}")
    return float(np.sum(c))
