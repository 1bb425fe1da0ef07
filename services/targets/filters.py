"""The thesis' three target filters, plus `coord_skip`, over one profile's ordered points.

Every function takes the points of one profile in profile order and returns the indices
(into its input) it keeps, in order, so filters chain and stay traceable to profile points.
"""

from __future__ import annotations

import numpy as np


def _votes(points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Per point: how many axes break the monotonic trend, and the summed excess (m).

    An interior coordinate that continues its neighbours' trend (increasing or decreasing)
    lies between them; one beyond both breaks the series and gets that axis' vote. An end
    point, with one neighbour, should lie behind it against the trend of the next two.
    """
    n = len(points)
    excess = np.zeros((n, 3))
    prev, cur, nxt = points[:-2], points[1:-1], points[2:]
    excess[1:-1] = np.maximum(np.maximum(np.minimum(prev, nxt) - cur,
                                         cur - np.maximum(prev, nxt)), 0.0)
    if n >= 4:
        ends, inner1, inner2 = points[[0, -1]], points[[1, -2]], points[[2, -3]]
        trend = inner2 - inner1  # direction the series moves away from the end
        excess[[0, -1]] = np.where(np.abs(trend) > tolerance,
                                   np.maximum((ends - inner1) * np.sign(trend), 0.0), 0.0)
    votes = excess > tolerance
    return votes.sum(axis=1), np.where(votes, excess, 0.0).sum(axis=1)


def _badness(points: np.ndarray, tolerance: float) -> float:
    votes, excess = _votes(points, tolerance)
    return float(excess[votes > 1].sum())


def filter_anomalies(points: np.ndarray, tolerance: float = 0.0,
                     max_candidates: int = 8) -> np.ndarray:
    """Filter 1, the anomaly vote: drop points that break the trend on more than one axis.

    Each axis (x, y, z) votes for a point whose coordinate breaks the monotonic trend of
    its neighbours by more than `tolerance` (metres; noise below it casts no vote). While
    some point has more than one vote, one point is removed and the vote repeats. An
    outlier also makes its neighbours look out of trend, so of the points with more than
    one vote the one removed is the one whose removal leaves the profile cleanest (least
    remaining out-of-trend excess), tried among the `max_candidates` worst.
    """
    keep = np.arange(len(points))
    while len(keep) >= 3:
        pts = points[keep]
        votes, excess = _votes(pts, tolerance)
        flagged = np.flatnonzero(votes > 1)
        if len(flagged) == 0:
            break
        flagged = flagged[np.argsort(-excess[flagged], kind="stable")][:max_candidates]
        after = [_badness(np.delete(pts, i, axis=0), tolerance) for i in flagged]
        keep = np.delete(keep, flagged[int(np.argmin(after))])
    return keep


def filter_final_trim(points: np.ndarray, min_z: float) -> np.ndarray:
    """Filter 2, `tgt_final_trim`: drop points whose z is below `min_z` (near the ground)."""
    return np.flatnonzero(points[:, 2] >= min_z)


def filter_close(points: np.ndarray, min_distance: float) -> np.ndarray:
    """Filter 3: drop points closer than `min_distance` (2 x spacing) to the previous kept one.

    The loop runs once per kept target; each step finds the next far-enough point at once.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    kept = [0]
    current = 0
    while current < len(points) - 1:
        dist = np.linalg.norm(points[current + 1:] - points[current], axis=1)
        far = np.flatnonzero(dist >= min_distance)
        if len(far) == 0:
            break
        current = current + 1 + int(far[0])
        kept.append(current)
    return np.asarray(kept, dtype=int)


def skip_coords(n: int, coord_skip: int) -> np.ndarray:
    """`coord_skip`: keep every (coord_skip + 1)-th of n targets, starting with the first."""
    if coord_skip < 0:
        raise ValueError(f"coord_skip must be >= 0, got {coord_skip}")
    return np.arange(0, n, coord_skip + 1)
