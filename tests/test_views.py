"""The views strategy: a set cover under the scorer's criteria, judged by the scorer itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import pytest

from common.config import ConfigError, InspectionConfig, load_config
from common.geometry import pose7_to_matrix
from services.evaluation.score import CameraModel, SurfaceScorer
from services.targets.generate import (
    TargetParams,
    camera_transforms,
    plan_targets,
    stitch_targets,
)
from services.targets.views import (
    greedy_cover,
    grid_points,
    make_targets,
    plan_views,
    stitch_views,
    tour_order,
    two_opt,
)

SPACING = 0.01
CAMERA = CameraModel.default()
CRITERIA = InspectionConfig()
START = np.array([0.5, 0.0, 0.7])


def wave(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Height and slope of a corrugated sheet: flanks up to 43 deg, beyond the 30 deg
    incidence limit of a view from straight above."""
    k = 2 * np.pi / 0.2
    return 0.15 + 0.03 * np.sin(k * x), 0.03 * k * np.cos(k * x)


def wave_mesh(x0=0.3, x1=0.7, y0=-0.2, y1=0.2, step=0.005) -> o3d.geometry.TriangleMesh:
    xs, ys = np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.c_[gx.ravel(), gy.ravel(), wave(gx.ravel())[0]]
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a, b = (i * ny + j).ravel(), ((i + 1) * ny + j).ravel()
    c, d = (i * ny + j + 1).ravel(), ((i + 1) * ny + j + 1).ravel()
    # counter-clockwise seen from above: the outward side faces up
    triangles = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(triangles))


def wave_profiles(x0=0.3, x1=0.7, y0=-0.2, y1=0.2):
    """multi-y profiles: one per y slab, running along x over the corrugations."""
    xs = np.arange(x0, x1 + 1e-9, SPACING)
    pts, normals, ids = [], [], []
    for k, y in enumerate(np.arange(y0, y1 + 1e-9, SPACING)):
        z, slope = wave(xs)
        n = np.c_[-slope, np.zeros_like(xs), np.ones_like(xs)]
        pts.append(np.c_[xs, np.full_like(xs, y), z])
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
        ids.append(np.full(len(xs), k))
    return np.vstack(pts), np.vstack(normals), np.concatenate(ids).astype(np.int32)


def object_coverage(scorer: SurfaceScorer, camera_poses: np.ndarray) -> float:
    T_start = camera_transforms(np.array([[0.5, 0.0, 0.15]]), np.array([[0.0, 0.0, 1.0]]),
                                0.55)[0]
    return scorer.coverage(camera_poses, T_start, 0.25, CAMERA, CRITERIA, 20000).object_fraction


def test_views_inspect_what_the_profile_targets_do_with_far_fewer_stops():
    pts, normals, ids = wave_profiles()
    params = TargetParams(strategy="views")
    profiles = plan_targets(pts, normals, ids, params)
    views = plan_views(pts, normals, ids, params, CAMERA, CRITERIA, START)
    scorer = SurfaceScorer(wave_mesh())  # the truth, ray cast: not the views' own z-buffer
    by_profiles = object_coverage(scorer, profiles.camera_poses)
    by_views = object_coverage(scorer, views.camera_poses)
    assert by_profiles > 0.9
    assert by_views >= by_profiles - 0.01
    # the sheet is larger than one view, and its flanks need tilted ones
    assert 1 < len(views) * 10 <= len(profiles)
    T = pose7_to_matrix(views.camera_poses)
    assert np.allclose(np.linalg.norm(T[:, :3, 3] - views.surface_points, axis=1), 0.25)
    assert np.allclose(np.sum(T[:, :3, 2] * -views.normals, axis=1), 1.0)
    assert np.array_equal(views.profile_ids, np.arange(len(views)))
    assert views.counts["targets"] == len(views)
    assert views.counts["coverable_patches"] == len(pts)


def test_more_overlap_takes_more_views():
    pts, normals, ids = wave_profiles()
    counts = [len(plan_views(pts, normals, ids, TargetParams(strategy="views", views_overlap=o),
                             CAMERA, CRITERIA, START)) for o in (0.0, 0.5)]
    assert counts[0] < counts[1]


def test_greedy_cover_takes_the_largest_gain_first_and_covers_every_coverable_patch():
    sees = np.array([[1, 1, 0, 0, 0, 0],
                     [0, 0, 1, 1, 0, 0],
                     [1, 1, 1, 1, 1, 0],
                     [0, 0, 0, 0, 1, 0]], dtype=bool)
    chosen = greedy_cover(sees)
    assert chosen.tolist() == [2]  # patch 5 is seen by none: it does not ask for a view
    sees[3, 5] = True
    assert greedy_cover(sees).tolist() == [2, 3]
    assert len(greedy_cover(np.zeros((3, 4), dtype=bool))) == 0


def test_the_tour_starts_nearest_the_start_and_does_not_cross_itself():
    # a square's corners, listed crosswise: 2-opt uncrosses the route
    square = np.array([[0.0, 0, 0], [1, 1, 0], [1, 0, 0], [0, 1, 0]])
    route = two_opt(np.linalg.norm(square[:, None] - square[None], axis=2), np.arange(4))
    assert route[0] == 0
    assert np.linalg.norm(np.diff(square[route], axis=0), axis=1).sum() == pytest.approx(3.0)
    positions = np.c_[np.linspace(0, 1, 6), np.zeros(6), np.zeros(6)][[3, 0, 5, 1, 4, 2]]
    axes = np.tile([0.0, 0.0, -1.0], (6, 1))
    order = tour_order(positions, axes, np.array([1.2, 0.0, 0.0]), 0.25)
    assert np.allclose(positions[order, 0], np.linspace(1, 0, 6))


def test_grid_points_keep_one_point_per_cube():
    pts = wave_profiles()[0]
    idx = grid_points(pts, 0.05)
    cubes = np.floor(pts / 0.05).astype(np.int64)
    assert len(idx) == len(np.unique(cubes, axis=0)) == len(np.unique(cubes[idx], axis=0))


def test_profiles_stay_algorithm_2():
    pts, normals, ids = wave_profiles()
    params = TargetParams()
    assert params.strategy == "profiles"
    a = make_targets(pts, normals, ids, params, CAMERA, CRITERIA, START)
    b = plan_targets(pts, normals, ids, params)
    assert np.array_equal(a.camera_poses, b.camera_poses)


def test_a_bad_strategy_or_overlap_is_refused_naming_it():
    with pytest.raises(ConfigError, match="pipeline.strategy") as info:
        load_config(None, ["pipeline.strategy=fewest"], env={})
    assert "profiles, views" in str(info.value)
    with pytest.raises(ConfigError, match="pipeline.views_overlap"):
        load_config(None, ["pipeline.views_overlap=1.0"], env={})
    config = load_config(None, ["pipeline.strategy=views"], env={})
    assert TargetParams.from_config(config.pipeline).strategy == "views"
    with pytest.raises(ValueError, match="strategy"):
        dataclasses.replace(TargetParams(), strategy="fewest")


def test_auto_mode_keeps_every_view_of_the_next_capture_and_tours_on_from_the_last_one():
    pts, normals, ids = wave_profiles()
    params = TargetParams(strategy="views")
    first = plan_views(pts, normals, ids, params, CAMERA, CRITERIA, START)
    moved = pts + np.array([0.3, 0.0, 0.0])
    second = plan_views(moved, normals, ids, params, CAMERA, CRITERIA, START)
    joined = stitch_views(first, second, 0.25)
    assert len(joined) == len(first) + len(second)
    assert np.array_equal(joined.camera_poses[:len(first)], first.camera_poses)
    assert sorted(map(tuple, joined.camera_poses[len(first):])) == \
        sorted(map(tuple, second.camera_poses))
    # toured on from the last view: no longer than the new capture's own tour from its start
    on = joined.take(np.arange(len(first) - 1, len(joined)))
    assert on.path_length_m <= second.path_length_m + np.linalg.norm(
        second.camera_poses[0, :3] - first.camera_poses[-1, :3]) + 1e-9
    assert len(np.unique(joined.profile_ids)) == len(joined)
    # the profiles' stitching would have dropped the views on one side of the start
    assert len(stitch_targets(first, second)) < len(joined)
