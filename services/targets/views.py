"""The `views` strategy: the fewest views that inspect the profiled surface, in a short tour.

The patches to inspect are the object's voxels the profiles were cut from (the
profiler sends them with the profiles; the coverage map's patches are the same voxels),
or else the profile points. Candidate views look along the inward normal from the
standoff, as Algorithm 2's targets do: at every profile target, and at one profile point
per cube of `views_grid` (so a candidate stands at every part of the profiled surface;
profile points, not voxels, because the profiler leaves the object's edge out of the
profiles: a view centred there looks past the silhouette). A candidate inspects a patch under the
coverage map's and the scorer's own tests (`in_image`, `within_limits` of
services/evaluation/score.py: the used image part, the incidence limit, the range window)
when nothing captured lies in front of it: the profiler's z-buffer (`line_of_sight`)
over every patch in the candidate's image.

Neighbouring shots keep `views_overlap` of their footprint in common: the cover credits
each candidate only with the (1 - overlap) core of what it inspects, so views whose
credited parts just meet overlap by that share of the whole. The core is the central
(1 - overlap) of the used image, the range window shrunk by as much, and the incidence
limit whose footprint on a plane is (1 - overlap) as wide (tan scaled): on a curved
surface the incidence limit bounds a view's footprint before the image does, and the
captured normals' error of a few degrees is then inside the shared part. With the IK's
free roll the credited image part is the disc of it that any roll keeps in the image.
A greedy set cover then takes, until every patch some candidate inspects is covered,
the candidate that adds the most uncovered patches (the greedy's ln(n) factor is the
best guarantee a polynomial algorithm has). The chosen views are ordered from the
capture's viewpoint by nearest neighbour, improved by 2-opt, in camera-pose space: the
distance between camera positions plus the arc the camera turns through at the standoff
(turning the wrist in place costs time too). The motion plan solves the IK in that order.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial.distance import cdist

from common.config import InspectionConfig
from common.geometry import matrix_to_pose7, pose7_to_matrix
from services.evaluation.score import CameraModel, in_image, within_limits
from services.profiler.stages import line_of_sight
from services.targets import filters
from services.targets.generate import (
    TargetParams,
    Targets,
    camera_transforms,
    check_profile_input,
    plan_targets,
    tcp_from_camera,
)


def grid_points(points: np.ndarray, size: float) -> np.ndarray:
    """Indices of one point per occupied cube of `size`: the one nearest the cube's mean."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    _, label = np.unique(np.floor(points / size).astype(np.int64), axis=0, return_inverse=True)
    label = label.ravel()
    count = np.bincount(label)
    mean = np.stack([np.bincount(label, points[:, k]) for k in range(3)], 1) / count[:, None]
    distance = np.linalg.norm(points - mean[label], axis=1)
    order = np.lexsort((distance, label))  # by cube, nearest its mean first
    return order[np.r_[0, np.flatnonzero(np.diff(label[order])) + 1]]


def core(criteria: InspectionConfig, overlap: float) -> InspectionConfig:
    """The limits of a view's credited core: each footprint (1 - overlap) as wide."""
    keep = 1.0 - overlap
    incidence = math.degrees(math.atan(keep * math.tan(math.radians(criteria.max_incidence_deg))))
    return dataclasses.replace(criteria, max_incidence_deg=incidence,
                               range_window_m=keep * criteria.range_window_m,
                               image_fraction=keep * criteria.image_fraction)


def inspected_matrix(T_world_camera: np.ndarray, points: np.ndarray, normals: np.ndarray,
                     camera: CameraModel, z_offset: float, criteria: InspectionConfig,
                     spacing: float, any_roll: bool) -> np.ndarray:
    """(views, patches) mask: which patches each view inspects within the limits, with
    nothing captured in front of them. With `any_roll` only in the disc of the used image
    part that the image covers at every roll about the optical axis: the IK's free roll
    (`motion.free_roll`) turns the image."""
    sees = np.zeros((len(T_world_camera), len(points)), dtype=bool)
    radius = criteria.image_fraction * min(camera.width, camera.height) / 2.0
    for k, T in enumerate(T_world_camera):  # one view at a time, vectorised over patches
        ok, local = in_image(T, points, camera, criteria.image_fraction)
        if any_roll:
            with np.errstate(divide="ignore", invalid="ignore"):
                off_axis = np.hypot(camera.K[0, 0] * local[:, 0] / local[:, 2],
                                    camera.K[1, 1] * local[:, 1] / local[:, 2])
            ok &= off_axis <= radius
        ok &= within_limits(T, points, normals, z_offset, criteria)
        if not ok.any():
            continue
        # whatever lies anywhere in the image can hide a patch, not only the used part
        imaged = np.flatnonzero(in_image(T, points, camera)[0])
        front = np.zeros(len(points), dtype=bool)
        front[imaged[line_of_sight(points[imaged], T[:3, 3], T[:3, 2], spacing)]] = True
        sees[k] = ok & front
    return sees


def greedy_cover(sees: np.ndarray) -> np.ndarray:
    """Rows of `sees` (candidates x patches) that together cover every patch some row
    covers: each next row is the one covering most of the patches still uncovered (the
    first such on ties)."""
    sees = np.asarray(sees, dtype=bool)
    weights = sees.astype(np.float32)
    left = sees.any(axis=0)
    chosen: list[int] = []
    while left.any():  # each step covers at least one patch: it ends
        k = int(np.argmax(weights @ left.astype(np.float32)))
        chosen.append(k)
        left &= ~sees[k]
    return np.asarray(chosen, dtype=np.int64)


def two_opt(distance: np.ndarray, route: np.ndarray) -> np.ndarray:
    """An open route (its first node fixed, its end free) improved by 2-opt: the segment
    reversal that shortens it most, repeated until none does."""
    route = np.asarray(route).copy()
    n = len(route)
    i, j = np.triu_indices(n, k=1)
    keep = i >= 1  # the first node (the start) stays first
    i, j = i[keep], j[keep]
    inner = j < n - 1  # a segment ending at the route's end has no edge after it
    after_j = np.minimum(j + 1, n - 1)
    for _ in range(n * n):  # every reversal shortens the route: a bound, not a tuning
        a, b, c, d = route[i - 1], route[i], route[j], route[after_j]
        delta = distance[a, c] - distance[a, b] + np.where(
            inner, distance[b, d] - distance[c, d], 0.0)
        if len(delta) == 0 or delta.min() >= -1e-12:
            break
        k = int(np.argmin(delta))
        route[i[k]:j[k] + 1] = route[i[k]:j[k] + 1][::-1].copy()
    return route


def tour_order(positions: np.ndarray, axes: np.ndarray, start: np.ndarray,
               turn_length: float) -> np.ndarray:
    """The order to visit views from `start` (a camera position): nearest neighbour, then
    2-opt, over camera distance plus `turn_length` times the angle between optical axes."""
    n = len(positions)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    nodes = np.vstack([np.asarray(start, dtype=float).reshape(1, 3), positions])
    distance = cdist(nodes, nodes)
    turn = np.arccos(np.clip(axes @ axes.T, -1.0, 1.0))
    distance[1:, 1:] += turn_length * turn  # the start's orientation does not matter
    route = [0]
    unvisited = np.ones(n + 1, dtype=bool)
    unvisited[0] = False
    for _ in range(n):  # one step per view
        nearest = int(np.argmin(np.where(unvisited, distance[route[-1]], np.inf)))
        route.append(nearest)
        unvisited[nearest] = False
    return two_opt(distance, np.asarray(route))[1:] - 1


def plan_views(points: np.ndarray, normals: np.ndarray, profile_ids: np.ndarray,
               params: TargetParams, camera: CameraModel, criteria: InspectionConfig,
               start: np.ndarray, any_roll: bool = True,
               surface: tuple[np.ndarray, np.ndarray] | None = None) -> Targets:
    """The views covering `surface` (points, outward normals; None: the profile points),
    in tour order from `start` (see the module's docstring). Each view is a profile of
    its own (id = its index), so the motion plan treats every move as one between
    profiles. `tgt_final_trim` applies to the candidates as to Algorithm 2's targets;
    `tgt_reverse` and `order` do not (the tour sets the order)."""
    unit = check_profile_input(points, normals, profile_ids)
    points = np.asarray(points, dtype=float)
    profile = plan_targets(points, unit, profile_ids, params)
    grid = grid_points(points, params.views_grid)
    grid = grid[filters.filter_final_trim(points[grid], params.tgt_final_trim)]
    at = np.vstack([profile.surface_points, points[grid]])  # where the candidates look
    aim = np.vstack([profile.normals, unit[grid]])
    T = camera_transforms(at, aim, params.z_offset)
    patches, patch_normals = (points, unit) if surface is None else surface
    patches = np.asarray(patches, dtype=float).reshape(-1, 3)
    patch_normals = np.asarray(patch_normals, dtype=float).reshape(-1, 3)
    patch_normals = patch_normals / np.maximum(
        np.linalg.norm(patch_normals, axis=1, keepdims=True), 1e-12)
    sees = inspected_matrix(T, patches, patch_normals, camera, params.z_offset,
                            core(criteria, params.views_overlap), params.spacing, any_roll)
    chosen = greedy_cover(sees)
    order = chosen[tour_order(T[chosen, :3, 3], T[chosen, :3, 2], start, params.z_offset)]
    counts = {"profile_points": len(points), "profile_targets": len(profile),
              "candidates": len(T), "patches": len(patches),
              "coverable_patches": int(sees.any(axis=0).sum()), "targets": len(order)}
    return Targets(matrix_to_pose7(T[order]), matrix_to_pose7(tcp_from_camera(T[order])),
                   at[order], aim[order], np.arange(len(order), dtype=np.int32), counts)


def stitch_views(previous: Targets, new: Targets, turn_length: float) -> Targets:
    """Auto mode: a new capture's views appended, toured on from where the previous path
    ended. All of them: unlike a profile's targets (`stitch_targets`), a tour has no side
    that lies on the part already covered."""
    if len(previous) == 0:
        return new
    T = pose7_to_matrix(new.camera_poses)
    new = new.take(tour_order(T[:, :3, 3], T[:, :3, 2], previous.camera_poses[-1, :3],
                              turn_length))
    new.profile_ids = (np.arange(len(new)) + int(previous.profile_ids.max()) + 1).astype(np.int32)
    return previous.concat(new)


def make_targets(points: np.ndarray, normals: np.ndarray, profile_ids: np.ndarray,
                 params: TargetParams, camera: CameraModel, criteria: InspectionConfig,
                 start: np.ndarray, any_roll: bool = True,
                 surface: tuple[np.ndarray, np.ndarray] | None = None) -> Targets:
    """The targets of `params.strategy`: Algorithm 2's along the profiles, or the views
    covering `surface` (`any_roll`: the IK may turn them about the optical axis,
    `motion.free_roll`)."""
    if params.strategy == "views":
        return plan_views(points, normals, profile_ids, params, camera, criteria, start,
                          any_roll, surface)
    return plan_targets(points, normals, profile_ids, params)
