"""Order profiles into one path, measure it, and stitch auto-mode iterations together."""

from __future__ import annotations

import numpy as np


def serpentine(profiles: list[np.ndarray], points: np.ndarray) -> list[np.ndarray]:
    """Orient each profile so the arm sweeps back and forth instead of returning to the start.

    `profiles` are index arrays into `points`, in sweep order. The first keeps its
    direction; each next one starts at whichever of its ends is nearer the previous
    profile's last point. For parallel profiles sorted the same way this alternates the
    direction per profile; profiles already alternated by the profiler stay as they are.
    """
    out: list[np.ndarray] = []
    for idx in profiles:
        if len(idx) == 0:
            continue
        if out:
            last = points[out[-1][-1]]
            if np.linalg.norm(points[idx[-1]] - last) < np.linalg.norm(points[idx[0]] - last):
                idx = idx[::-1]
        out.append(idx)
    return out


def path_length(positions: np.ndarray) -> float:
    """Total length (m) of the polyline through `positions` (N x 3) in order."""
    if len(positions) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def stitch_order(previous_last: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Indices of a new iteration's path that start at the target nearest `previous_last`.

    Auto mode moves along a large object, so consecutive captures overlap: the new path
    starts at its target closest to where the previous path ended and runs on towards the
    side with more targets (the unvisited part). Its targets on the other side lie on the
    part the previous path already covered and are left out.
    """
    if len(positions) == 0:
        return np.zeros(0, dtype=int)
    start = int(np.argmin(np.linalg.norm(positions - previous_last, axis=1)))
    forward = np.arange(start, len(positions))
    backward = np.arange(start, -1, -1)
    return forward if len(forward) >= len(backward) else backward
