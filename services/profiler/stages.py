"""The profiler's cloud stages (Alg. 1 steps 5 and 6): clean, downsample, normals, clusters.

    voxel_downsample -> hidden_point_removal -> estimate_normals -> cluster -> discard_small
    -> select_clusters

Flying pixels and hidden points, done cheaply. The thesis runs Open3D's hidden point
removal (HPR) on the full merged cloud: about 2.7 s on 300k points. On a cloud seen from
one viewpoint nearly every point is visible by construction; what HPR removes there is
mostly the "flying" points interpolated across occlusion edges. So surfpath does two cheap
things instead: (1) the sampler masks flying pixels per frame at depth discontinuities
(`services.sampler.stages.flying_pixel_mask`, a few ms per 640x480 frame), and (2) HPR runs
here on the voxelised cloud (a few thousand points, a few ms) instead of before the voxel
grid, removing what is still behind the visible surface as seen from the camera. Order of
voxel grid and HPR is swapped relative to Alg. 1 for that reason.

The voxel grid is anchored at the world origin (not at the cloud's minimum like Open3D's),
so downsampling is idempotent and the same surface gives the same voxels in every capture.
Cluster ids are assigned by size (largest first), so they do not depend on point order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

DENSE_VOXELS = 1 << 22  # bounding boxes of up to this many voxels are counted densely


def voxel_downsample(points: np.ndarray, spacing: float,
                     normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Average the points (and normals) in each cube of side `spacing` of a world-anchored grid.

    Returns points sorted by voxel; an average stays inside its voxel, so a second pass
    changes nothing.
    """
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return points.reshape(0, 3), None if normals is None else np.zeros((0, 3))
    # Row-wise (3, N) layout: reductions along contiguous rows are several times faster.
    rows = np.ascontiguousarray(points.T)
    cells = np.floor(rows / spacing).astype(np.int64)
    cells -= cells.min(axis=1, keepdims=True)
    dims = cells.max(axis=1) + 1
    flat = (cells[0] * dims[1] + cells[1]) * dims[2] + cells[2]
    size = int(dims.prod())
    if size <= DENSE_VOXELS:
        # A dense grid over the bounding box: counting by cell is O(N), no sort.
        counts = np.bincount(flat, minlength=size)
        occupied = np.flatnonzero(counts)
        lookup = np.zeros(size, dtype=np.int64)
        lookup[occupied] = np.arange(len(occupied))
        inverse, counts = lookup[flat], counts[occupied]
    else:
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = _sum_rows(inverse, rows, len(counts)) / counts[:, None]
    out_normals = None
    if normals is not None:
        out_normals = _sum_rows(inverse, np.ascontiguousarray(np.asarray(normals, float).T),
                                len(counts))
        norm = np.linalg.norm(out_normals, axis=1, keepdims=True)
        out_normals /= np.where(norm > 0, norm, 1.0)
    return out, out_normals


def _sum_rows(index: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) sums of the columns of `rows` (3, N) grouped by `index`."""
    return np.stack([np.bincount(index, weights=r, minlength=n) for r in rows], axis=1)


def hidden_point_removal(points: np.ndarray, viewpoint: np.ndarray,
                         radius_factor: float = 100.0) -> np.ndarray:
    """Indices of the points visible from `viewpoint` (Katz et al., Open3D's HPR)."""
    if len(points) < 4:
        return np.arange(len(points))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    diameter = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    try:
        _, visible = pcd.hidden_point_removal(np.asarray(viewpoint, dtype=float),
                                              max(diameter, 1e-3) * radius_factor)
    except RuntimeError:  # a degenerate (coplanar) hull: nothing is hidden
        return np.arange(len(points))
    return np.sort(np.asarray(visible, dtype=np.int64))


def estimate_normals(points: np.ndarray, viewpoint: np.ndarray, radius: float,
                     max_nn: int) -> np.ndarray:
    """Unit normals (hybrid KD search: `radius`, at most `max_nn` neighbours) facing the camera."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    normals = np.asarray(pcd.normals)
    if len(normals) != len(points):  # no neighbours at all: Open3D leaves them out
        return np.tile([0.0, 0.0, 1.0], (len(points), 1))
    flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint) - points) < 0
    normals[flip] *= -1.0
    return normals


def cluster(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (-1: noise), renumbered by cluster size, largest first."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points), dtype=np.int64)
    return relabel_by_size(labels, points)


def relabel_by_size(labels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Renumber clusters 0..k-1 by size (ties: smaller centroid x, y, z); noise stays -1."""
    labels = np.asarray(labels, dtype=np.int64)
    member = labels >= 0
    if not member.any():
        return np.full(len(labels), -1, dtype=np.int32)
    n = int(labels.max()) + 1
    sizes = np.bincount(labels[member], minlength=n)
    sums = np.stack([np.bincount(labels[member], weights=points[member, k], minlength=n)
                     for k in range(3)], axis=1)
    ids = np.flatnonzero(sizes)
    centroids = sums[ids] / sizes[ids, None]
    order = np.lexsort((centroids[:, 2], centroids[:, 1], centroids[:, 0], -sizes[ids]))
    lookup = np.full(n + 1, -1, dtype=np.int32)  # the last entry maps noise (-1) to -1
    lookup[ids[order]] = np.arange(len(ids), dtype=np.int32)
    return lookup[labels]


def discard_small(labels: np.ndarray, cluster_discard: int, points: np.ndarray) -> np.ndarray:
    """Clusters of at most `cluster_discard` points become noise; the rest renumbered."""
    sizes = np.bincount(labels[labels >= 0], minlength=0)
    small = np.flatnonzero(sizes <= cluster_discard)
    out = labels.copy()
    out[np.isin(out, small)] = -1
    return relabel_by_size(out, points)


@dataclass
class ClusterSummary:
    ids: np.ndarray  # (k,) int32
    sizes: np.ndarray  # (k,) int32
    centroids: np.ndarray  # (k, 3)
    extents: np.ndarray  # (k, 3): bounding-box size


def summarise(points: np.ndarray, labels: np.ndarray) -> ClusterSummary:
    k = int(labels.max()) + 1 if len(labels) and labels.max() >= 0 else 0
    ids = np.arange(k, dtype=np.int32)
    sizes = np.bincount(labels[labels >= 0], minlength=k).astype(np.int32)
    centroids = np.array([points[labels == i].mean(axis=0) for i in ids]).reshape(k, 3)
    extents = np.array([np.ptp(points[labels == i], axis=0) for i in ids]).reshape(k, 3)
    return ClusterSummary(ids=ids, sizes=sizes, centroids=centroids, extents=extents)


def centred_cluster(centroids: np.ndarray, viewpoint: np.ndarray, view_axis: np.ndarray) -> int:
    """The cluster whose centroid is nearest the camera's optical axis (the view centre)."""
    axis = np.asarray(view_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    rel = centroids - viewpoint
    off_axis = rel - np.outer(rel @ axis, axis)
    return int(np.argmin(np.linalg.norm(off_axis, axis=1)))


def select_clusters(summary: ClusterSummary, viewpoint: np.ndarray, view_axis: np.ndarray,
                    centred: bool, cluster_idx: int, cluster_ids: list[int]) -> list[int]:
    """The object's clusters: explicit ids, else the centred cluster, else `cluster_idx`."""
    k = len(summary.ids)
    if k == 0:
        raise ValueError("no cluster left to select")
    if cluster_ids:
        unknown = sorted(set(cluster_ids) - set(range(k)))
        if unknown:
            raise ValueError(f"cluster ids {unknown} do not exist (there are {k}: 0..{k - 1})")
        return sorted(set(cluster_ids))
    if centred:
        return [centred_cluster(summary.centroids, viewpoint, view_axis)]
    if cluster_idx >= k:
        raise ValueError(f"cluster_idx {cluster_idx} does not exist (there are {k}: 0..{k - 1})")
    return [cluster_idx]
