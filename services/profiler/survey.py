"""A survey's fusion: the first capture's cloud, its surface replaced cube by cube by the
survey view that saw it with the least depth noise.

The first capture sees much of the object from half a metre or more and at grazing
incidence, where a D435's depth noise grows fastest (Ahn et al.: as theta / (pi/2 -
theta)^2; at 0.3 m 1.6 mm head-on, 15 mm at 60 deg, 38 mm at 70 deg); no normal
estimator recovers a surface from that noise. A survey moves the camera to views close
to and square to the surface (the views strategy at `survey.standoff`) and captures at
each. Fusion then takes, per cube of `CUBE_VOXELS` voxels a side holding some of the
capture's cleaned surface, the points of the one source (the capture or a view) whose
voxels there have the least expected noise: Ahn's model at the source's depth and at its
incidence on the capture's own normal nearby (the source's own normals are noisiest
exactly where it matters). One source per cube: mixing them would average their small
pose and calibration differences into the surface. Each source's points are tested for
line of sight from its own camera; the fused cloud is not tested again from the first
viewpoint, which sees the surveyed surface at grazing incidence. The survey sharpens the
surface the capture saw and does not extend it: a view that sees a neighbour, the floor
further out, the arm or the object's far side adds nothing there (measured: taking the
views' points in the neighbouring cubes too added the car's lower flanks, seen only
obliquely, at a p95 normal error of 27 deg against 10). The capture's points away from
its surface stay, and its points within a cube of a view's chosen surface go (its noise
scattered that surface over the neighbouring cubes).

The views are planned on the capture's own normals, which its grazing noise tilts toward
the camera (on a pipe's flanks by 10 to 19 deg), so the first round looks at the flanks
askew and sees them at incidences where the noise is still large. A second round
(`survey.passes`) plans its views on the first round's fused cloud, takes those that no
view already taken stands near (`new_views`), and fuses every view so far, ranked on the
fused cloud's normals.

Clouds are kept as voxel means with their counts (`SurveyCloud`): a view holds a few
thousand voxels where its frame held 300 000 points, so a survey of a hundred views
stays within a few megabytes. A view close in holds several times the capture's returns
per voxel; its counts are scaled to the capture's typical voxel, so the profiler's stray
test does not drop the capture's parts as sparse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from common.config import NoiseConfig
from services.camera.noise import depth_sigma_ahn
from services.profiler.stages import line_of_sight, voxel_downsample

CUBE_VOXELS = 2  # a source is chosen per cube of this many voxels a side
OFF_SURFACE_VOXELS = 0.5  # a voxel this near a surface point, along its normal and across
# it, lies on that surface though in a cube the surface does not pass through
REVISIT_M = 0.05  # a later pass's view this near an earlier one, looking the same way,
REVISIT_DEG = 10.0  # is not taken again
_BITS = 21  # per axis of a packed cube key: +-2^20 cubes, kilometres at centimetre cubes


@dataclass
class SurveyCloud:
    """A capture's cloud as voxel means, with the returns in each and where it was seen from."""

    points: np.ndarray  # (V, 3) voxel means, world frame
    weights: np.ndarray  # (V,) returns averaged into each
    viewpoint: np.ndarray  # (3,) camera position
    view_axis: np.ndarray  # (3,) unit optical axis

    @property
    def nbytes(self) -> int:
        return self.points.nbytes + self.weights.nbytes

    @classmethod
    def of(cls, points: np.ndarray, viewpoint: np.ndarray, view_axis: np.ndarray,
           spacing: float, weights: np.ndarray | None = None) -> SurveyCloud:
        voxels = voxel_downsample(points, spacing, weights=weights)
        axis = np.asarray(view_axis, dtype=float)
        return cls(voxels.points.astype(np.float32), voxels.counts.astype(np.float32),
                   np.asarray(viewpoint, dtype=float), axis / np.linalg.norm(axis))

    def expected_noise(self, normals: np.ndarray, noise: NoiseConfig) -> np.ndarray:
        """Per voxel, the depth noise (m) Ahn's D435 model gives at its depth and at the
        incidence of the surface `normals` there (NaN rows: unknown, infinite noise)."""
        ray = self.points - self.viewpoint
        cos = np.abs(np.einsum("ij,ij->i", normals, ray)) / np.maximum(
            np.linalg.norm(ray, axis=1), 1e-12)
        sigma = depth_sigma_ahn(ray @ self.view_axis, np.nan_to_num(cos), noise)
        return np.where(np.isnan(cos), np.inf, sigma)


def _keys(cells: np.ndarray) -> np.ndarray:
    shifted = cells.astype(np.int64) + (1 << (_BITS - 1))
    return (shifted[:, 0] << (2 * _BITS)) | (shifted[:, 1] << _BITS) | shifted[:, 2]


def fuse_survey(capture: SurveyCloud, views: list[SurveyCloud], surface: np.ndarray,
                normals: np.ndarray, spacing: float, noise: NoiseConfig
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fused cloud (points, weights) and, per point, where it came from (-1: the
    capture, k: view k). `surface`, `normals`: the cleaned voxels the sources are ranked
    on, with their normals (the capture's own, or an earlier survey round's fused cloud).
    Per cube of `CUBE_VOXELS * spacing` holding some of the surface, the points of the
    source (the capture or a view) with the least expected noise there
    (`SurveyCloud.expected_noise` at the nearest surface normal); elsewhere the capture's.
    A source's voxel counts in the cube of the surface point nearest it, so the voxels on
    either side of a cube's face that one surface holds are chosen together."""
    if len(surface) == 0:  # nothing to rank the views on: the capture's own, as it saw it
        visible = line_of_sight(capture.points, capture.viewpoint, capture.view_axis, spacing)
        return capture.points[visible], capture.weights[visible], np.full(len(visible), -1)
    cube = CUBE_VOXELS * spacing
    surface_keys = _keys(np.floor(surface / cube).astype(np.int64))
    near = np.unique(surface_keys)
    tree = cKDTree(surface)
    sources = [capture, *views]
    rows, keys, sigmas, seen = [], [], [], []
    for cloud in sources:  # per source, vectorised over its voxels
        # what each source saw of the surface it saw, not what lies behind it
        visible = line_of_sight(cloud.points, cloud.viewpoint, cloud.view_axis, spacing)
        points = cloud.points[visible]
        distance, nearest = tree.query(points, distance_upper_bound=2.0 * cube)
        found = np.isfinite(distance)
        nearest = np.where(found, nearest, 0)
        offset = points - surface[nearest]
        along = np.einsum("ij,ij->i", offset, normals[nearest])
        across = np.linalg.norm(offset - along[:, None] * normals[nearest], axis=1)
        # a voxel in a cube the surface passes through, or just off a surface point: a
        # surface on a cube's face has its noise's two halves on either side (voxel means
        # about 0.8 sigma off it), and leaving one half out would shift the surface so much
        own_keys = _keys(np.floor(points / cube).astype(np.int64))
        off = OFF_SURFACE_VOXELS * spacing
        member = np.isin(own_keys, near) | (found & (np.abs(along) <= off) & (across <= off))
        away = np.zeros(len(cloud.points), dtype=bool)
        away[visible[~member]] = True
        seen.append(away)
        rows.append(visible[member])
        keys.append(np.where(found, surface_keys[nearest], own_keys)[member])
        normal = np.where(found[:, None], normals[nearest], np.nan)[member]
        sigmas.append(SurveyCloud(points[member], cloud.weights[visible[member]],
                                  cloud.viewpoint, cloud.view_axis).expected_noise(normal, noise))
    source = np.concatenate([np.full(len(r), k - 1) for k, r in enumerate(rows)])
    key, sigma = np.concatenate(keys), np.concatenate(sigmas)
    # mean expected noise per (cube, source), then per cube the quietest source
    pairs, pair_of = np.unique(np.stack([key, source], 1), axis=0, return_inverse=True)
    pair_of = pair_of.ravel()
    with np.errstate(invalid="ignore"):
        mean = np.bincount(pair_of, np.minimum(sigma, 1e3)) / np.bincount(pair_of)
    order = np.lexsort((pairs[:, 1], mean, pairs[:, 0]))
    chosen = np.zeros(len(pairs), dtype=bool)
    chosen[order[np.r_[True, pairs[order, 0][1:] != pairs[order, 0][:-1]]]] = True
    take = chosen[pair_of]
    start = np.cumsum([0, *(len(r) for r in rows)])
    picked = [r[take[start[k]:start[k + 1]]] for k, r in enumerate(rows)]
    # the capture's visible points away from the surface (the floor, the cloud's edge) stay
    picked[0] = np.sort(np.concatenate([picked[0], np.flatnonzero(seen[0])]))
    points = [c.points[r] for c, r in zip(sources, picked, strict=True)]
    # a view close in holds several times the capture's returns per voxel: scaled to the
    # capture's typical voxel, the profiler's stray test keeps the capture's parts
    typical = float(np.median(capture.weights))
    weights = [c.weights[r] * (typical / float(np.median(c.weights)))
               for c, r in zip(sources, picked, strict=True)]
    # the capture's noise scatters a surface over neighbouring cubes: its points within a
    # cube of a view's chosen surface are that surface, seen worse
    surveyed = np.concatenate(points[1:]) if views else np.zeros((0, 3))
    if len(surveyed) and len(points[0]):
        distance, _ = cKDTree(surveyed).query(points[0], distance_upper_bound=cube)
        apart = ~np.isfinite(distance)
        points[0], weights[0] = points[0][apart], weights[0][apart]
    origin = [np.full(len(p), k - 1) for k, p in enumerate(points)]
    return np.concatenate(points), np.concatenate(weights), np.concatenate(origin)


def new_views(views: np.ndarray, visited: np.ndarray) -> np.ndarray:
    """Indices of the `views` ((V, 6): camera position, unit optical axis) that no
    `visited` view ((M, 6)) already stands near: within `REVISIT_M` of it and looking
    within `REVISIT_DEG` of its axis. A later survey pass re-plans on a sharper cloud;
    where its view is one already taken, capturing again adds nothing."""
    if len(visited) == 0 or len(views) == 0:
        return np.arange(len(views))
    close = np.linalg.norm(views[:, None, :3] - visited[None, :, :3], axis=2) <= REVISIT_M
    aligned = views[:, 3:] @ visited[:, 3:].T >= np.cos(np.radians(REVISIT_DEG))
    return np.flatnonzero(~(close & aligned).any(axis=1))


def clusters_on(object_points: np.ndarray, points: np.ndarray, labels: np.ndarray,
                radius: float) -> list[int]:
    """The clusters (`labels` of `points`, -1 none) of which more than half the points lie
    within `radius` of `object_points`: the object chosen in the first capture, found
    again among the fused cloud's clusters."""
    if len(object_points) == 0 or len(points) == 0:
        return []
    distance, _ = cKDTree(object_points).query(points, distance_upper_bound=radius)
    clustered = labels >= 0
    ids, inverse = np.unique(labels[clustered], return_inverse=True)
    near = np.bincount(inverse, np.isfinite(distance[clustered]), minlength=len(ids))
    return ids[near > 0.5 * np.bincount(inverse, minlength=len(ids))].astype(int).tolist()
