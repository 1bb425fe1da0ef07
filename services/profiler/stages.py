"""The profiler's cloud stages (Alg. 1 steps 5 and 6): clean, downsample, normals, clusters.

    voxel_downsample -> line_of_sight (a z-buffer in place of hidden point removal)
    -> estimate_normals -> cluster -> select_clusters

Flying pixels and hidden points, done cheaply. The thesis runs Open3D's hidden point
removal (HPR, Katz et al.) on the full merged cloud: about 2.7 s on 300k points. On a cloud
seen from one viewpoint nearly every point is visible by construction; what is not are the
"flying" points interpolated across occlusion edges and the odd point seen through a gap
behind a surface. surfpath does two cheap things instead: (1) the sampler masks flying
pixels per frame at depth discontinuities (`services.sampler.stages.flying_pixel_mask`,
about 1 ms per 640x480 frame), and (2) `line_of_sight`, a z-buffer on the voxelised cloud
(a couple of thousand points, under 1 ms), drops points lying behind the surface nearest
the camera along their line of sight. HPR itself was measured on the voxelised clouds of
the shipped scenes and rejected: with its usual radius (100 x the cloud's diameter) it
removed 35 % of the visible points of the noisy inclined sheet (its flat-cloud weakness),
and with a larger radius nothing at all. The voxel grid runs first, so step 5's order is
voxel grid, then visibility.

The voxel grid is anchored at the world origin (not at the cloud's minimum like Open3D's),
so downsampling is idempotent and the same surface gives the same voxels in every capture.
Cluster ids are assigned by size (largest first), so they do not depend on point order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

DENSE_VOXELS = 1 << 22  # bounding boxes of up to this many voxels are counted densely


class Voxels(NamedTuple):
    points: np.ndarray  # (V, 3) mean of each occupied voxel, in voxel order
    normals: np.ndarray | None  # (V, 3) renormalised mean normal, when normals were given
    counts: np.ndarray  # (V,) points averaged into each voxel


def voxel_downsample(points: np.ndarray, spacing: float,
                     normals: np.ndarray | None = None,
                     weights: np.ndarray | None = None) -> Voxels:
    """Average the points (and normals) in each cube of side `spacing` of a world-anchored grid.

    An average stays inside its voxel, so a second pass changes nothing; with `weights`
    (the returns each point stands for: voxel means) the means are weighted and the
    counts are the weights' sums, so a second pass keeps the counts too.
    """
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return Voxels(points.reshape(0, 3), None if normals is None else np.zeros((0, 3)),
                      np.zeros(0, dtype=np.int64))
    # Row-wise (3, N) layout: reductions along contiguous rows are several times faster.
    rows = np.ascontiguousarray(points.T)
    cells = np.floor(rows / spacing).astype(np.int64)
    lowest = cells.min(axis=1, keepdims=True)
    cells -= lowest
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
        occupied, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        counts = np.bincount(inverse, w, minlength=len(counts))
        rows = rows * w
    out = _sum_rows(inverse, rows, len(counts)) / counts[:, None]
    # Rounding can push the mean of points lying on a voxel face just across it, which a
    # second pass would then put into the neighbour: such a coordinate takes a member's.
    voxel_cells = np.stack([occupied // (dims[1] * dims[2]), occupied // dims[2] % dims[1],
                            occupied % dims[2]], axis=1) + lowest.T
    drifted = np.floor(out / spacing).astype(np.int64) != voxel_cells
    if drifted.any():
        member = np.empty(len(counts), dtype=np.int64)
        member[inverse] = np.arange(len(points))
        out[drifted] = points[member][drifted]
    out_normals = None
    if normals is not None:
        out_normals = _sum_rows(inverse, np.ascontiguousarray(np.asarray(normals, float).T),
                                len(counts))
        norm = np.linalg.norm(out_normals, axis=1, keepdims=True)
        out_normals /= np.where(norm > 0, norm, 1.0)
    return Voxels(out, out_normals, counts)


def _sum_rows(index: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) sums of the columns of `rows` (3, N) grouped by `index`."""
    return np.stack([np.bincount(index, weights=r, minlength=n) for r in rows], axis=1)


def line_of_sight(points: np.ndarray, viewpoint: np.ndarray, view_axis: np.ndarray,
                 spacing: float, depth_tolerance: float | None = None) -> np.ndarray:
    """Indices of the points not hidden behind others as seen from `viewpoint`.

    Points are projected through a pinhole on the optical axis, scaled to metres at the
    cloud's median depth. A point is hidden when one of its 16 nearest neighbours in that
    image, within `spacing`, is more than `depth_tolerance` (default 3 * spacing) nearer the
    camera: something lies on its line of sight. A surface up to about 70 deg from facing
    the camera stays whole (its neighbours a voxel apart differ by less in depth).
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    tol = 3.0 * spacing if depth_tolerance is None else depth_tolerance
    z_axis = np.asarray(view_axis, dtype=float)
    z_axis = z_axis / np.linalg.norm(z_axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z_axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_axis = np.cross(helper, z_axis)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    rel = np.asarray(points, dtype=float) - viewpoint
    depth = rel @ z_axis
    front = np.flatnonzero(depth > 1e-6)  # behind the camera: not seen at all
    if len(front) < 2:
        return front
    d = depth[front]
    image = np.stack([rel[front] @ x_axis, rel[front] @ y_axis], axis=1) / d[:, None]
    image *= float(np.median(d))
    k = min(16, len(front))
    dist, idx = cKDTree(image).query(image, k=k, distance_upper_bound=spacing)
    dist, idx = dist.reshape(len(front), k), idx.reshape(len(front), k)
    near = np.isfinite(dist)
    in_front = near & (d[np.where(near, idx, 0)] < d[:, None] - tol)
    return front[~in_front.any(axis=1)]


STRAY_RADIUS = 2.5  # spacings: the neighbourhood whose returns are counted
STRAY_SHARE = 0.25  # of the cloud's median count: less is a stray return, not a surface


def stray_mask(points: np.ndarray, counts: np.ndarray, spacing: float) -> np.ndarray:
    """Voxels that are stray returns: the returns (voxel counts) within `STRAY_RADIUS`
    spacings add up to less than `STRAY_SHARE` of the cloud's median. A surface seen at
    grazing incidence scatters its returns along the rays by centimetres (Ahn et al.'s
    noise grows as theta / (pi/2 - theta)^2), into sparse voxels in the air beside it
    that cluster with the object and would become targets looking past it. A surface
    keeps its count at an edge (half a disc) and along a thin sheet, where the median is
    low too."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    # k holds every voxel whose centre can lie within the radius
    k = min(len(points), (math.ceil(4.0 / 3.0 * math.pi * (STRAY_RADIUS + 0.5) ** 3)))
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=STRAY_RADIUS * spacing)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    found = np.isfinite(dist)
    returns = np.where(found, np.asarray(counts, float)[np.where(found, idx, 0)], 0.0).sum(axis=1)
    return returns < STRAY_SHARE * np.median(returns)


def estimate_normals(points: np.ndarray, viewpoint: np.ndarray, radius: float, max_nn: int,
                     weights: np.ndarray | None = None, fit: str = "plane") -> np.ndarray:
    """Unit normals facing the camera; see `fit_surface`."""
    return fit_surface(points, viewpoint, radius, max_nn, weights, fit).normals


class SurfaceFit(NamedTuple):
    points: np.ndarray  # (N, 3) each point moved onto its local fit
    normals: np.ndarray  # (N, 3) unit, facing the camera
    residual: np.ndarray  # (N,) RMS distance of the neighbours from the fit (m); NaN: none


def fit_surface(points: np.ndarray, viewpoint: np.ndarray, radius: float, max_nn: int,
                weights: np.ndarray | None = None, fit: str = "plane") -> SurfaceFit:
    """Each point moved onto the local surface fitted through its neighbourhood, the
    unit normal there facing the camera, and how far the neighbours scatter about the
    fit: a plane (PCA) or a quadric (`fit`) over a hybrid neighbourhood (at most
    `max_nn` neighbours within `radius`, as Open3D's KDTreeSearchParamHybrid), each
    neighbour weighted by `weights` (the voxel counts).
    Moving the point onto the fit averages the depth noise of its neighbours into it, as
    the normal does; a voxel mean alone keeps the correlated noise of a stereo camera.

    Weighting by count matters on the voxelised cloud: a voxel the surface only clips at a
    corner holds a few noisy samples whose mean is pulled off the surface by the voxel's
    walls; unweighted, those points tilt the normals by several degrees under sensor noise.

    The neighbourhood follows the shape: the fit is made at `radius` and at the smaller
    radii of `SCALES`, and each point keeps the largest whose residual is within
    `SCALE_RESIDUAL` of the smallest residual over the scales. On a surface the fit
    explains, every scale leaves only the noise and the largest averages most of it; where
    a larger neighbourhood reaches over a crease, a step or a ripple shorter than it, its
    residual grows and a smaller one, on one side of it, is kept.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    toward = np.asarray(viewpoint, dtype=float) - points
    if n < 3:
        return SurfaceFit(points.copy(), toward / np.maximum(np.linalg.norm(
            toward, axis=1, keepdims=True), 1e-12), np.full(n, np.nan))
    k = min(max_nn, n)
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius)
    dist, idx = dist.reshape(n, k), idx.reshape(n, k)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    idx = np.where(np.isfinite(dist), idx, 0)
    fitted = np.empty((len(SCALES), n, 3))
    fitted_normals = np.empty((len(SCALES), n, 3))
    residuals = np.empty((len(SCALES), n))  # NaN where too few points
    # in blocks of points: the per-neighbour arrays of all points at once were about
    # 100 MB of transient memory for a 10-frame capture
    for block in range(0, n, FIT_BLOCK):
        rows = slice(block, block + FIT_BLOCK)
        offsets = points[idx[rows]] - points[rows, None, :]  # (b, k, 3) about each point
        w_idx, block_dist = w[idx[rows]], dist[rows]
        for i, scale in enumerate(SCALES):
            inside = block_dist <= scale * radius
            # neighbours come nearest first: a smaller scale needs only the first columns
            width = max(int(inside.sum(axis=1).max()), 1)
            fitted[i, rows], fitted_normals[i, rows], residuals[i, rows] = _fit_at(
                points[rows], toward[rows], offsets[:, :width],
                np.where(inside[:, :width], w_idx[:, :width], 0.0), fit)
    floor = np.where(np.isnan(residuals), np.inf, residuals).min(axis=0)
    chosen = np.full(n, -1)
    for i, res in enumerate(residuals):  # SCALES run from the largest down
        ok = (chosen < 0) & np.isfinite(res) & (res <= SCALE_RESIDUAL * floor)
        chosen[ok] = i
    chosen[chosen < 0] = 0
    every = np.arange(n)
    return SurfaceFit(fitted[chosen, every], fitted_normals[chosen, every],
                      np.sqrt(residuals[chosen, every]))


SCALES = (1.0, 0.75, 0.55, 0.4)  # neighbourhood radii tried, as shares of normal_radius
SCALE_RESIDUAL = 2.0  # a scale is kept while its residual variance is within this factor
FIT_BLOCK = 256  # points fitted at once


def _fit_at(points: np.ndarray, toward: np.ndarray, offsets: np.ndarray, w_nb: np.ndarray,
            fit: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One scale of `fit_surface`: (points on the fit, unit normals facing the camera,
    residual variance of the fit per point, NaN where fewer than three neighbours), from
    the neighbours' `offsets` from each point and their weights `w_nb` (0: not in this
    scale's neighbourhood). Sums over neighbours are batched matrix products, which run
    in BLAS where einsum over three operands does not."""
    total = np.maximum(w_nb.sum(axis=1), 1e-30)
    centroid = (w_nb[:, None, :] @ offsets)[:, 0, :] / total[:, None]  # about the point
    weighted = offsets * w_nb[:, :, None]
    cov = weighted.transpose(0, 2, 1) @ offsets - total[:, None, None] * (
        centroid[:, :, None] * centroid[:, None, :])
    values, frames = np.linalg.eigh(cov)  # columns by ascending eigenvalue: flattest first
    normals = frames[:, :, 0].copy()
    # the plane through the weighted centroid: the point's height above it, along e0
    height = np.einsum("nj,nj->n", centroid, frames[:, :, 0])
    count = (w_nb > 0).sum(axis=1)
    rss = np.maximum(values[:, 0], 0.0)
    free = count - 3.0  # a plane has three parameters
    if fit == "quadric":
        normals, height, rss, quadric = _quadric_normals(offsets, w_nb, frames, height)
        free = np.where(quadric, count - 6.0, free)
    lonely = count < 3  # no plane through fewer than three points: face the camera
    normals[lonely] = toward[lonely]
    height[lonely] = 0.0
    on_surface = points + height[:, None] * frames[:, :, 0]
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    flip = np.einsum("ij,ij->i", normals, toward) < 0
    normals[flip] *= -1.0
    # the residual per degree of freedom left (weights are voxel counts, so per sample)
    variance = np.where(free > 0, rss / total * count / np.maximum(free, 1.0), np.nan)
    variance[lonely] = np.nan
    return on_surface, normals, variance


QUADRIC_MIN_NEIGHBOURS = 10  # six coefficients: fewer points leave the fit loose
QUADRIC_GAIN = 0.5  # the quadric must halve the plane's residual to count as curvature


def _quadric_normals(offsets: np.ndarray, w_nb: np.ndarray, frames: np.ndarray,
                     plane_height: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Normals of a weighted local quadric h = a u^2 + b uv + c v^2 + d u + e v + f, fitted
    in each point's PCA frame (h along the plane normal) and differentiated at the point
    itself, the fit's height at the point, its weighted residual sum of squares, and
    whether the quadric was kept. A plane fit gives the normal at the neighbourhood's
    centroid: on a curved surface, and wherever the neighbourhood is one-sided (an edge
    of the object), that is not the normal at the point."""
    local = offsets @ frames  # (n, k, 3): h along e0, v along e1, u along e2
    h, v, u = local[:, :, 0], local[:, :, 1], local[:, :, 2]
    A = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=2)
    AtW = (A * w_nb[:, :, None]).transpose(0, 2, 1)
    M = AtW @ A
    rhs = AtW @ h[:, :, None]
    scale = np.trace(M, axis1=1, axis2=2)[:, None, None] / 6.0
    M += 1e-9 * np.maximum(scale, 1e-30) * np.eye(6)  # keeps a degenerate fit solvable
    coef = np.linalg.solve(M, rhs)[:, :, 0]
    normals = frames[:, :, 0] - coef[:, 3:4] * frames[:, :, 2] - coef[:, 4:5] * frames[:, :, 1]
    # keep the plane where the curvature terms explain little more than noise does: on a
    # flat patch the three extra coefficients only fit the noise and tilt the normal
    total = np.maximum(w_nb.sum(axis=1), 1e-30)
    h0 = h - np.einsum("nk,nk->n", w_nb, h)[:, None] / total[:, None]
    plane_rss = np.einsum("nk,nk->n", w_nb, h0 * h0)
    residual = h - (A @ coef[:, :, None])[:, :, 0]
    quadric_rss = np.einsum("nk,nk->n", w_nb, residual * residual)
    flat = quadric_rss > QUADRIC_GAIN * plane_rss
    loose = (w_nb > 0).sum(axis=1) < QUADRIC_MIN_NEIGHBOURS
    keep = flat | loose
    normals[keep] = frames[keep, :, 0]
    height = np.where(keep, plane_height, coef[:, 5])  # the fit's value at the point
    return normals, height, np.where(keep, plane_rss, quadric_rss), ~keep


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


BOUNDARY_RADIUS = 2.5  # spacings: the neighbourhood a boundary point sees one-sided
BOUNDARY_SHIFT = 0.25  # tangential centroid offset, in radii: a half disk gives 0.42


def boundary_mask(points: np.ndarray, normals: np.ndarray, spacing: float) -> np.ndarray:
    """Points on the edge of the surface (the cluster's silhouette, a hole's rim): their
    neighbours lie to one side, so the neighbours' centroid, projected onto the tangent
    plane, is off the point by more than `BOUNDARY_SHIFT` of the radius. A camera aimed at
    such a point from the standoff looks past the object as much as at it."""
    if len(points) < 4:
        return np.ones(len(points), dtype=bool)
    radius = BOUNDARY_RADIUS * spacing
    tree = cKDTree(points)
    k = min(len(points), 32)
    dist, idx = tree.query(points, k=k, distance_upper_bound=radius)
    found = np.isfinite(dist)
    idx = np.where(found, idx, 0)
    offset = points[idx] - points[:, None, :]
    centroid = (offset * found[:, :, None]).sum(axis=1) / np.maximum(found.sum(axis=1), 1)[:, None]
    tangential = centroid - np.einsum("nj,nj->n", centroid, normals)[:, None] * normals
    return np.linalg.norm(tangential, axis=1) > BOUNDARY_SHIFT * radius


SUPPORT_TILT_DEG = 10.0  # a support surface is horizontal within this
SUPPORT_ATTEMPTS = 3  # planes tried, lowest first wins; a shelf or seat top is not support
SUPPORT_ABOVE = 0.9  # share of the other points that must lie above a support plane
SUPPORT_MIN_SHARE = 0.05  # of the cloud's points, for a plane to count as support
# Points clearly off a plane that make it a support: a small part on a large floor holds
# far fewer than SUPPORT_MIN_SHARE of the cloud (a ball 6 cm high at 0.5 m: about 1 %),
# and the floor was then taken for the object. Fewer than a cluster that is kept
# (`cluster_discard`'s default) are strays, and the plane is the object itself.
SUPPORT_MIN_STANDING = 20


def support_plane(points: np.ndarray, spacing: float, band: float, seed: int = 0
                  ) -> tuple[np.ndarray, float] | None:
    """The support surface under the object (the floor, a table), by RANSAC: a plane
    horizontal within `SUPPORT_TILT_DEG`, holding a fair share of the points, with nearly
    all others above it, and something standing on it (a lone flat sheet is the object,
    not its support). Returns (unit normal pointing up, offset d: n.p + d = 0) or None.
    A horizontal plane with points below it (a seat, a shelf) is not support: its points
    are set aside and the next plane is tried. Points within `band` of a plane (its own
    noisy returns) count neither as standing on it nor as below it."""
    if len(points) < 50:
        return None
    rng = np.random.default_rng(seed)  # the same cloud gives the same plane
    remaining = np.arange(len(points))
    for _ in range(SUPPORT_ATTEMPTS):
        if len(remaining) < 50:
            return None
        fit = _ransac_plane(points[remaining], spacing, rng)
        if fit is None:
            return None
        normal, d, inliers = fit
        if normal[2] < 0:
            normal, d = -normal, -d
        if len(inliers) < SUPPORT_MIN_SHARE * len(points):
            return None
        horizontal = normal[2] >= math.cos(math.radians(SUPPORT_TILT_DEG))
        height = points @ normal + d
        others = np.abs(height) > band
        if others.sum() < SUPPORT_MIN_STANDING:
            return None  # nothing stands on it: the plane is the object itself
        above = (height[others] > 0).mean()
        if horizontal and above >= SUPPORT_ABOVE:
            return normal, d
        remaining = np.delete(remaining, inliers)
    return None


def grown_from(points: np.ndarray, seeds: np.ndarray, candidates: np.ndarray,
               radius: float) -> np.ndarray:
    """The `candidates` (mask) joined to a seed (mask) through a chain of candidates, each
    within `radius` of the next: the connected components of the radius graph over seeds
    and candidates that hold a seed."""
    nodes = np.flatnonzero(seeds | candidates)
    out = np.zeros(len(points), dtype=bool)
    if not seeds.any() or not candidates.any():
        return out
    # only the edges that touch a candidate: how the seeds join one another does not matter
    local = np.flatnonzero(candidates[nodes])
    pairs = cKDTree(points[nodes]).sparse_distance_matrix(
        cKDTree(points[nodes[local]]), radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs["i"], local[pairs["j"]])),
                       shape=(len(nodes), len(nodes)))
    _, component = connected_components(graph, directed=False)
    seeded = np.zeros(component.max() + 1, dtype=bool)
    seeded[component[seeds[nodes]]] = True
    out[nodes] = seeded[component] & candidates[nodes]
    return out


RANSAC_ITERATIONS = 256


def _ransac_plane(points: np.ndarray, threshold: float, rng: np.random.Generator
                  ) -> tuple[np.ndarray, float, np.ndarray] | None:
    """The plane through three points that most points lie within `threshold` of, refitted
    to its inliers by least squares: (unit normal, d, inlier indices), or None when the
    points span no plane. Vectorised over the candidates; deterministic for a generator."""
    triples = points[rng.integers(0, len(points), size=(RANSAC_ITERATIONS, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = np.linalg.norm(normals, axis=1)
    valid = length > 1e-12
    if not valid.any():
        return None
    normals = normals[valid] / length[valid, None]
    ds = -np.einsum("ij,ij->i", normals, triples[valid, 0])
    counts = (np.abs(points @ normals.T + ds) <= threshold).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = np.flatnonzero(np.abs(points @ normals[best] + ds[best]) <= threshold)
    centre = points[inliers].mean(axis=0)
    normal = np.linalg.eigh(np.cov((points[inliers] - centre).T))[1][:, 0]
    return normal, float(-normal @ centre), inliers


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
