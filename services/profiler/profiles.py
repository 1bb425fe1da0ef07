"""Profiles of the object cluster: slices of width `spacing`, in the original's six modes + auto.

Vocabulary. A profile of axis "x" is the slice across x: the slab of points whose x lies in
`[x0 + i * spacing, x0 + (i + 1) * spacing)`, x0 the voxel-grid plane at or below the
object's smallest x, so a slab is one layer of the voxel grid; it runs along y (and z)
over the surface. Axis "y" likewise. Modes:

    centre-x, centre-y       the slice through the middle of the object's extent
    multi-x, multi-y         every slice along the axis (empty ones skipped)
    specific-x:I,J,...       the listed slice indices
    specific-y:I,J,...
    auto                     centre slice across the axis the thesis' rule picks (below)

Per slice: `cluster_trim` shrinks its extent at both ends along its running axis; a slice
with fewer than two points is replaced by the next one (then the previous ones, at the far
end); it is flattened on its thinnest axis, the slab axis, whose extent is `spacing` by
construction, onto the slab's mid-plane, each point moved along the surface (within its
tangent plane) so that it stays on it; ordered along the surface: by geodesic distance
along the minimum spanning tree of its points from one end of the tree's longest path,
which follows a curved or closed section around instead of sorting by one coordinate;
smoothed by a 3-point moving average along that order (noise doubles samples across the
surface; the ends stay), its normals by a 3-point running median (a single tilted normal
goes, a crease stays); and resampled every `spacing` of arc length. Profiles start at the
end of smaller running coordinate (smaller y for axis "x").

Auto (the thesis): the spread (standard deviation) of the normals' angles to the x axis and
to the y axis. A surface that curves along y tilts its normals towards y, so a larger spread
of the angles to y means the shape varies along y and the profile must run along y: slices
across x. Otherwise slices across y.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import dijkstra, minimum_spanning_tree
from scipy.spatial.distance import cdist

from common.pipeline import PerceptionError

AXES = {"x": 0, "y": 1}
MODES = ("centre-x", "centre-y", "multi-x", "multi-y", "specific-x:I,J,...",
         "specific-y:I,J,...", "auto")
SMOOTHING = 3  # points in the moving average along a section before resampling
_MODE = re.compile(r"^(centre|multi)-([xy])$|^specific-([xy]):(\d+(?:,\d+)*)$|^auto$")


class ProfileError(PerceptionError):
    """A mode that does not parse, a slice that does not exist, a profile too short."""


@dataclass(frozen=True)
class ProfileMode:
    kind: str  # centre, multi, specific, auto
    axis: str | None  # x, y; None for auto until resolved
    indices: tuple[int, ...] = ()


@dataclass
class Profile:
    axis: str
    slice_index: int
    points: np.ndarray  # (M, 3), ordered along the surface
    normals: np.ndarray  # (M, 3), unit


def parse_mode(mode: str) -> ProfileMode:
    match = _MODE.match(mode.strip().lower())
    if not match:
        raise ProfileError(f"profile mode {mode!r} is not one of {', '.join(MODES)}")
    kind, axis, spec_axis, indices = match.groups()
    if kind:
        return ProfileMode(kind, axis)
    if spec_axis:
        return ProfileMode("specific", spec_axis, tuple(int(i) for i in indices.split(",")))
    return ProfileMode("auto", None)


def auto_axis(normals: np.ndarray) -> str:
    """The slicing axis from the spread of normal angles (see the module docstring)."""
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    spread_x = np.std(np.arccos(np.clip(n[:, 0], -1.0, 1.0)))
    spread_y = np.std(np.arccos(np.clip(n[:, 1], -1.0, 1.0)))
    return "x" if spread_y >= spread_x else "y"


def slice_origin(points: np.ndarray, axis: str, spacing: float) -> float:
    """Where slice 0 starts: the voxel-grid plane at or below the object's smallest coordinate,
    so that each slice holds exactly one layer of the (world-anchored) voxel grid."""
    return math.floor(float(points[:, AXES[axis]].min()) / spacing) * spacing


def slice_indices(points: np.ndarray, axis: str, spacing: float) -> np.ndarray:
    """Each point's slice index along `axis`."""
    c = points[:, AXES[axis]]
    return np.floor((c - slice_origin(points, axis, spacing)) / spacing + 1e-9).astype(np.int64)


def slice_count(points: np.ndarray, axis: str, spacing: float) -> int:
    """Number of slices of width `spacing` across the points' extent along `axis`."""
    return int(slice_indices(points, axis, spacing).max()) + 1


def centre_index(points: np.ndarray, axis: str, spacing: float) -> int:
    """The slice holding the middle of the extent."""
    c = points[:, AXES[axis]]
    mid = (c.min() + c.max()) / 2.0
    return int(np.floor((mid - slice_origin(points, axis, spacing)) / spacing + 1e-9))


def order_along_surface(points: np.ndarray, running: int) -> np.ndarray:
    """Order of the points along the section.

    By geodesic distance along the points' minimum spanning tree from one end of the tree's
    longest path, so a curved or closed section is followed around and a point on a short
    side branch (noise) falls in place; the path starts at the end of smaller `running`
    coordinate.
    """
    if len(points) < 3:
        return np.argsort(points[:, running], kind="stable")
    tree = minimum_spanning_tree(cdist(points, points))
    from_any = dijkstra(tree, directed=False, indices=0)
    end_a = int(np.argmax(from_any))
    from_a = dijkstra(tree, directed=False, indices=end_a)
    end_b = int(np.argmax(from_a))
    if points[end_b, running] < points[end_a, running]:
        from_a = dijkstra(tree, directed=False, indices=end_b)
    return np.argsort(from_a, kind="stable")


def smooth_along(ordered: np.ndarray, window: int = SMOOTHING) -> np.ndarray:
    """Moving average of ordered points, ends kept in place: samples doubled across the
    surface's thickness (noise straddling a voxel layer) would otherwise zig-zag.

    Near an end the window shrinks symmetrically (to the end point alone at the end), so a
    point is averaged only with as many neighbours on each side and the profile keeps its
    measured extent instead of being pulled inwards.
    """
    n = len(ordered)
    if n == 0:
        return ordered
    i = np.arange(n)
    half = np.minimum(window // 2, np.minimum(i, n - 1 - i))
    sums = np.concatenate([np.zeros((1, ordered.shape[1])), np.cumsum(ordered, axis=0)])
    return (sums[i + half + 1] - sums[i - half]) / (2 * half + 1)[:, None]


def median_along(normals: np.ndarray, window: int = SMOOTHING) -> np.ndarray:
    """Component-wise running median of ordered unit normals, renormalised, ends kept: a
    normal that one noisy neighbourhood tilted (a single target looking tens of degrees
    off) takes its neighbours', while a crease, a step change along the profile, stays
    where it is (a moving average would round it off)."""
    n, half = len(normals), window // 2
    if n < window:
        return normals
    shifted = np.stack([normals[k:n - 2 * half + k] for k in range(window)])
    out = normals.copy()
    out[half:n - half] = np.median(shifted, axis=0)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def onto_mid_plane(points: np.ndarray, normals: np.ndarray, k: int, plane: float) -> np.ndarray:
    """Move a slab's points onto its mid-plane `coordinate k = plane` along the surface.

    Each point moves within its tangent plane (normal `normals`), in the direction that
    changes coordinate k fastest, so it stays on the measured surface; moving straight
    along axis k would lift it off a surface that slopes along k by up to
    spacing / 2 * sin(slope). Where the surface nearly faces along k (normal within 30 deg
    of it) the tangent move would run far, so no point moves more than twice its distance
    to the plane, at most `spacing` in a slab; such a point stops short of the plane.
    """
    # a zero normal (none estimated) leaves the straight move along k
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    tangent = -n[:, k:k + 1] * n
    tangent[:, k] += 1.0  # e_k minus its normal part; its k component is 1 - n_k^2
    along_k = tangent[:, k]
    step = (plane - points[:, k]) / np.maximum(along_k, 0.25)
    return points + step[:, None] * tangent


def build_profile(points: np.ndarray, normals: np.ndarray, axis: str, index: int,
                  slice_lo: float, spacing: float, cluster_trim: float) -> Profile:
    """One slice -> a flattened, resampled, ordered profile (fewer than 2 points: error)."""
    k = AXES[axis]
    running = 1 - k
    if cluster_trim > 0 and len(points):
        r = points[:, running]
        keep = (r >= r.min() + cluster_trim) & (r <= r.max() - cluster_trim)
        points, normals = points[keep], normals[keep]
    flat = onto_mid_plane(points, normals, k, slice_lo + (index + 0.5) * spacing)
    if len(flat) < 2:
        raise ProfileError(f"profile {axis}{index} has {len(flat)} point(s) after trimming; "
                           f"need at least 2")
    order = order_along_surface(flat, running)
    flat, flat_normals = resample_along(smooth_along(flat[order]), median_along(normals[order]),
                                        spacing)
    return Profile(axis=axis, slice_index=index, points=flat, normals=flat_normals)


def resample_along(points: np.ndarray, normals: np.ndarray,
                   spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `spacing` of arc length along an ordered polyline (both ends kept),
    normals interpolated and renormalised."""
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(gaps)])
    count = max(2, round(along[-1] / spacing) + 1)
    at = np.linspace(0.0, along[-1], count)
    out = np.stack([np.interp(at, along, points[:, j]) for j in range(3)], axis=1)
    n = np.stack([np.interp(at, along, normals[:, j]) for j in range(3)], axis=1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return out, n / np.where(norm > 0, norm, 1.0)


def make_profiles(points: np.ndarray, normals: np.ndarray, mode: str | ProfileMode,
                  spacing: float, cluster_trim: float = 0.0) -> list[Profile]:
    """The profiles a mode asks for, from the object's points and normals."""
    parsed = parse_mode(mode) if isinstance(mode, str) else mode
    if len(points) < 2:
        raise ProfileError(f"the object has {len(points)} point(s); need at least 2")
    axis = parsed.axis or auto_axis(normals)
    n = slice_count(points, axis, spacing)
    which = slice_indices(points, axis, spacing)
    lo = slice_origin(points, axis, spacing)
    occupied = np.bincount(which, minlength=n) >= 2
    if parsed.kind in ("centre", "auto"):
        wanted = [centre_index(points, axis, spacing)]
    elif parsed.kind == "multi":
        wanted = [int(i) for i in np.flatnonzero(occupied)]
        if not wanted:
            raise ProfileError(f"no slice across {axis} has two points")
    else:
        bad = [i for i in parsed.indices if i >= n]
        if bad:
            raise ProfileError(f"slice indices {bad} across {axis} do not exist "
                               f"(the object has {n} slices: 0..{n - 1})")
        wanted = list(parsed.indices)
    profiles = []
    for index in wanted:
        used = _next_occupied(occupied, index)
        if used is None:
            raise ProfileError(f"no slice across {axis} has two points")
        mask = which == used
        profiles.append(build_profile(points[mask], normals[mask], axis, used, lo, spacing,
                                      cluster_trim))
    return profiles


def _next_occupied(occupied: np.ndarray, index: int) -> int | None:
    """`index` if its slice has points, else the next one, else the nearest previous one."""
    after = np.flatnonzero(occupied[index:])
    if len(after):
        return index + int(after[0])
    before = np.flatnonzero(occupied[:index])
    return int(before[-1]) if len(before) else None
