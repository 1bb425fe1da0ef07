"""Coverage from what was seen: which patches of the object a session's shots inspected.

The map is the captured object cloud: the selected clusters' voxels (one patch per
voxel of `spacing`, about spacing^2 of surface each) with their outward normals. Each
shot's depth is fused into it: a shot inspects a patch when the patch lies in the used
central part of its image, within the `[inspection]` incidence limit and range window
(`in_image` and `within_limits`, the scorer's own tests, services/evaluation/score.py),
and the shot's depth lies within `spacing` of the patch's depth at a pixel within half a
patch of where the patch projects, so the shot really saw it (not hidden behind
something, not a dropout; a voxel's centroid at the object's silhouette may project just
beyond it, onto the background). A patch no shot inspected but some shot saw through
(every depth around its pixel beyond it: free space) is no surface, a voxel of the
capture's flying pixels at the object's edges; it counts neither in the inspected share
nor as a gap. The gaps are the other patches no shot inspected, grouped into connected
pieces (neighbours closer than 1.5 spacing), with centroid, extent and area.

Every function is vectorised over the patches; one shot at a time, so a session holds
only each shot's pose and a subsampled depth image (`ShotDepth`), not its images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from common import messages as m
from common.camera import distort
from common.config import InspectionConfig
from services.evaluation.score import CameraModel, in_image, within_limits

DEPTH_STRIDE = 4  # a shot's depth kept every 4th pixel: 0.4 mm x 4 at the 0.25 m standoff
NEIGHBOUR_FACTOR = 1.5  # patches closer than this many spacings belong to the same gap
MAX_REACH_PX = 3  # the depth pixels (of the subsampled image) searched around a patch
LENS_MARGIN = 0.2  # of the image: how far beyond it a pinhole may put a point a lens shows


@dataclass(frozen=True)
class ShotDepth:
    """What coverage needs of a shot: its measured pose, intrinsics and depth (metres,
    0: no return), the depth subsampled by `stride`."""

    T_world_camera: np.ndarray
    K: np.ndarray
    width: int
    height: int
    depth_m: np.ndarray  # (ceil(height / stride), ceil(width / stride)) float32
    stride: int
    distortion_model: str = "none"  # the shot's lens (common.camera.distort)
    distortion: np.ndarray | None = None

    @classmethod
    def of(cls, shot: m.Shot, stride: int = DEPTH_STRIDE) -> ShotDepth:
        depth = shot.depth[::stride, ::stride].astype(np.float32) * np.float32(shot.depth_scale)
        return cls(shot.T_world_camera, shot.K, shot.width, shot.height, depth, stride,
                   shot.distortion_model, shot.distortion)


def inspected_by_shot(points: np.ndarray, normals: np.ndarray, shot: ShotDepth,
                      z_offset: float, criteria: InspectionConfig,
                      tolerance_m: float) -> np.ndarray:
    """Mask of the patches this shot inspected (see the module's docstring)."""
    return seen_by_shot(points, normals, shot, z_offset, criteria, tolerance_m)[0]


def seen_by_shot(points: np.ndarray, normals: np.ndarray, shot: ShotDepth, z_offset: float,
                 criteria: InspectionConfig, tolerance_m: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the patches this shot inspected, and of those it saw through: in view
    within the limits, every depth around the patch's pixel lies beyond it, so the
    camera saw free space where the patch should be."""
    camera = CameraModel(shot.K, shot.width, shot.height)
    lens = shot.distortion_model != "none"
    # through a lens, a point in the image may project beyond it by a pinhole: a wider
    # first pass, then the test on where the lens really puts it
    inside, local = in_image(shot.T_world_camera, points, camera,
                             criteria.image_fraction + (LENS_MARGIN if lens else 0.0))
    ok = inside & within_limits(shot.T_world_camera, points, normals, z_offset, criteria)
    through = np.zeros(len(points), dtype=bool)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return ok, through
    z = local[idx, 2]
    x, y = distort(local[idx, 0] / z, local[idx, 1] / z, shot.distortion_model,
                   shot.distortion)
    u, v = shot.K[0, 0] * x + shot.K[0, 2], shot.K[1, 1] * y + shot.K[1, 2]
    if lens:
        half_u = criteria.image_fraction * shot.width / 2.0
        half_v = criteria.image_fraction * shot.height / 2.0
        framed = ((np.abs(u - (shot.width - 1) / 2.0) <= half_u)
                  & (np.abs(v - (shot.height - 1) / 2.0) <= half_v))
        ok[idx[~framed]] = False
        idx, z, u, v = idx[framed], z[framed], u[framed], v[framed]
    row = np.rint(v / shot.stride).astype(np.int64)
    col = np.rint(u / shot.stride).astype(np.int64)
    # any depth pixel within the patch's own half size (a voxel centroid at the object's
    # silhouette projects onto the background behind it, its surface a few pixels away)
    reach = np.floor(0.5 * tolerance_m * shot.K[0, 0] / (z * shot.stride)).astype(np.int64)
    reach = np.minimum(reach, MAX_REACH_PX)
    rows, cols = shot.depth_m.shape
    seen = np.zeros(len(idx), dtype=bool)
    nearest = np.full(len(idx), np.inf)  # the nearest return around the pixel
    for dr in range(-MAX_REACH_PX, MAX_REACH_PX + 1):  # a few offsets, each over all patches
        for dc in range(-MAX_REACH_PX, MAX_REACH_PX + 1):
            near = (np.abs(dr) <= reach) & (np.abs(dc) <= reach)
            depth = shot.depth_m[np.clip(row + dr, 0, rows - 1), np.clip(col + dc, 0, cols - 1)]
            returned = near & (depth > 0)
            seen |= returned & (np.abs(depth - z) <= tolerance_m)
            nearest = np.where(returned, np.minimum(nearest, depth), nearest)
    ok[idx] = seen
    through[idx] = ~seen & np.isfinite(nearest) & (nearest > z + tolerance_m)
    return ok, through


def inspection_counts(points: np.ndarray, normals: np.ndarray, shots: list[ShotDepth],
                      z_offset: float, criteria: InspectionConfig,
                      tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per patch, how many shots inspected it and how many saw through it (int32)."""
    counts = np.zeros(len(points), dtype=np.int32)
    through = np.zeros(len(points), dtype=np.int32)
    for shot in shots:
        inspected, passed = seen_by_shot(points, normals, shot, z_offset, criteria, tolerance_m)
        counts += inspected
        through += passed
    return counts, through


@dataclass(frozen=True)
class Gaps:
    """Connected pieces of uninspected patches, largest first."""

    centroids: np.ndarray  # (G, 3)
    extents: np.ndarray  # (G, 3): axis-aligned size
    areas_m2: np.ndarray  # (G,)
    patches: np.ndarray  # (G,) int32

    def __len__(self) -> int:
        return len(self.patches)

    def listing(self, limit: int = 10) -> list[dict[str, object]]:
        """The largest `limit` gaps as plain JSON: where (centroid), how large."""
        return [{"centroid_m": [round(float(c), 3) for c in self.centroids[i]],
                 "size_m": [round(float(e), 3) for e in self.extents[i]],
                 "area_cm2": round(float(self.areas_m2[i]) * 1e4, 1),
                 "patches": int(self.patches[i])}
                for i in range(min(limit, len(self)))]


def _gap_labels(points: np.ndarray, inspected: np.ndarray, spacing: float
                ) -> tuple[np.ndarray, np.ndarray, int]:
    """The uninspected patches' indices, their gap label (0: the largest gap) and the
    number of gaps."""
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    inspected = np.asarray(inspected, dtype=bool)
    if inspected.shape != (len(points),):
        raise ValueError(f"inspected: {inspected.shape} does not match {len(points)} patches")
    left = np.flatnonzero(~inspected)
    if len(left) == 0:
        return left, np.zeros(0, np.int64), 0
    pairs = cKDTree(points[left]).query_pairs(NEIGHBOUR_FACTOR * spacing, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(left), len(left)))
    count, labels = connected_components(graph, directed=False)
    rank = np.argsort(-np.bincount(labels, minlength=count), kind="stable")
    largest_first = np.empty(count, np.int64)
    largest_first[rank] = np.arange(count)
    return left, largest_first[labels], count


def _centroids(points: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    sizes = np.bincount(labels, minlength=count)
    return np.stack([np.bincount(labels, points[:, k], count) for k in range(3)], 1) \
        / sizes[:, None]


def find_gaps(points: np.ndarray, inspected: np.ndarray, spacing: float) -> Gaps:
    """Group the uninspected patches into connected gaps; a patch stands for spacing^2 of
    surface, and a lone patch's extent is one spacing."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    idx, labels, count = _gap_labels(points, inspected, spacing)
    if count == 0:
        return Gaps(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int32))
    left = points[idx]
    sizes = np.bincount(labels, minlength=count)
    centroids = _centroids(left, labels, count)
    order = np.argsort(labels, kind="stable")
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    extents = (np.maximum.reduceat(left[order], starts, axis=0)
               - np.minimum.reduceat(left[order], starts, axis=0)) + spacing
    return Gaps(centroids, extents, sizes * spacing ** 2, sizes.astype(np.int32))


def gap_targets(points: np.ndarray, normals: np.ndarray, inspected: np.ndarray,
                spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Where to look to fill each gap, largest first as `find_gaps` lists them: the
    gap's patch nearest its centroid (on the surface, even for a curved gap), and the
    gap's mean outward normal."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    idx, labels, count = _gap_labels(points, inspected, spacing)
    if count == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    left, left_normals = points[idx], np.asarray(normals, dtype=float)[idx]
    distance = np.linalg.norm(left - _centroids(left, labels, count)[labels], axis=1)
    order = np.lexsort((distance, labels))  # by gap, nearest the centroid first
    nearest = order[np.r_[0, np.flatnonzero(np.diff(labels[order])) + 1]]
    mean = _centroids(left_normals, labels, count)
    length = np.linalg.norm(mean, axis=1, keepdims=True)
    # opposite normals cancelling out (a gap over a sharp edge): the nearest patch's own
    aim = np.where(length > 1e-6, mean / np.maximum(length, 1e-12), left_normals[nearest])
    return left[nearest], aim


def object_patches(parts: list[tuple[np.ndarray, np.ndarray]], spacing: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The object's patches from one or more captures (auto mode): points and outward
    normals, one per voxel of `spacing` (the first capture's where they overlap)."""
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    points = np.vstack([np.asarray(p, dtype=float).reshape(-1, 3) for p, _ in parts])
    normals = np.vstack([np.asarray(n, dtype=float).reshape(-1, 3) for _, n in parts])
    _, first = np.unique(np.floor(points / spacing).astype(np.int64), axis=0, return_index=True)
    first.sort()
    return points[first], normals[first]


def coverage_map(request_id: str, points: np.ndarray, normals: np.ndarray,
                 shots: list[ShotDepth], spacing: float, z_offset: float,
                 criteria: InspectionConfig) -> tuple[m.CoverageMap, Gaps]:
    """Fuse the shots into the object's patches: the map and its gaps. The depth
    tolerance is one spacing: a patch is a voxel's mean, within half a spacing of the
    surface, and the D435's noise at the standoff is a few millimetres. A patch that no
    shot inspected and some shot saw through is no surface (the capture's flying pixels
    at the object's edges make such voxels): it counts neither in the share nor as a gap."""
    counts, through = inspection_counts(points, normals, shots, z_offset, criteria, spacing)
    free = (counts == 0) & (through > 0)  # not the surface: neither inspected nor a gap
    surface = ~free
    gaps = find_gaps(points[surface], counts[surface] > 0, spacing)
    share = float((counts[surface] > 0).mean()) if surface.any() else 0.0
    msg = m.CoverageMap(
        request_id=request_id, spacing_m=spacing, points=points, normals=normals,
        inspected_by=counts, seen_through=through, shots=len(shots), inspected_share=share,
        gap_centroids=gaps.centroids, gap_extents=gaps.extents, gap_areas_m2=gaps.areas_m2,
        gap_patches=gaps.patches)
    return msg, gaps
