"""Profiler stages and profiles on synthetic clouds: invariants, every mode, every error."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

from common.config import PipelineConfig
from common.pipeline import PerceptionError
from services.profiler import stages
from services.profiler.pipeline import process_cloud, profile
from services.profiler.profiles import (
    ProfileError,
    auto_axis,
    make_profiles,
    median_along,
    parse_mode,
    slice_indices,
    smooth_along,
)

SPACING = 0.01
VIEW = np.array([0.4, 0.0, 0.8])


def sheet(nx: int = 30, ny: int = 40, z: float = 0.15, seed: int = 0) -> np.ndarray:
    """A horizontal sheet sampled at 5 mm under the camera, with 1 mm noise."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(nx * 2) * 0.005 + 0.25, np.arange(ny * 2) * 0.005 - 0.2)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    return pts + rng.normal(0, 0.001, pts.shape)


def cylinder_cap(radius: float = 0.1, length: float = 0.2, full: bool = False) -> np.ndarray:
    """A cylinder along x (its section curves in y-z); the upper half, or all of it."""
    a = np.linspace(0, 2 * np.pi if full else np.pi, 400 if full else 200, endpoint=not full)
    x = np.arange(0.3, 0.3 + length, 0.004)
    A, X = np.meshgrid(a, x)
    return np.stack([X.ravel(), radius * np.cos(A.ravel()), 0.2 + radius * np.sin(A.ravel())], 1)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 300), st.just(3)),
              elements=st.floats(-1.0, 1.0)), st.sampled_from([0.005, 0.01, 0.037]))
def test_voxel_downsampling_is_idempotent(points, spacing):
    once, _, counts = stages.voxel_downsample(points, spacing)
    twice, _, ones = stages.voxel_downsample(once, spacing)
    assert counts.sum() == len(points) and np.all(ones == 1)
    assert len(once) <= len(points)
    assert np.allclose(once, twice, atol=1e-12)
    # one point per voxel, every voxel of the input kept
    assert len(np.unique(np.floor(once / spacing), axis=0)) == len(once)
    assert len(np.unique(np.floor(points / spacing), axis=0)) == len(once)


def test_voxel_downsampling_dense_and_sparse_grids_agree():
    rng = np.random.default_rng(1)
    pts = rng.random((5000, 3)) * 0.5
    dense = stages.voxel_downsample(pts, 0.01).points
    far = np.vstack([pts, [[500.0, 500.0, 500.0]]])  # a huge bounding box: the sorting path
    sparse = stages.voxel_downsample(far, 0.01).points
    assert np.allclose(dense, sparse[:-1])
    with pytest.raises(ValueError, match="spacing"):
        stages.voxel_downsample(pts, 0.0)


def test_normals_are_unit_and_face_the_camera():
    pts = stages.voxel_downsample(cylinder_cap(), SPACING).points
    normals = stages.estimate_normals(pts, VIEW, 0.06, 30)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", normals, VIEW - pts) > 0).all()
    # on a cylinder the normal is radial
    radial = pts * [0.0, 1.0, 1.0] - [0.0, 0.0, 0.2]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    inner = (pts[:, 0] > 0.33) & (pts[:, 0] < 0.47) & (pts[:, 2] > 0.23)
    cos = np.einsum("ij,ij->i", normals[inner], radial[inner])
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 5.0


def two_objects_and_noise(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = sheet(20, 20)
    b = sheet(8, 8) + [0.0, 0.35, 0.0]  # 15 cm apart from a
    specks = rng.random((6, 3)) * 0.02 + [0.8, 0.8, 0.1]  # a few isolated points
    return np.vstack([a, b, specks])


def test_cluster_count_does_not_depend_on_point_order():
    pts = stages.voxel_downsample(two_objects_and_noise(), SPACING).points
    labels = stages.cluster(pts, eps=0.05, min_points=10)
    rng = np.random.default_rng(3)
    for _ in range(3):
        perm = rng.permutation(len(pts))
        shuffled = stages.cluster(pts[perm], eps=0.05, min_points=10)
        assert shuffled.max() == labels.max() == 1
        # same partition, same ids (ids go by size, largest first)
        assert np.array_equal(shuffled, labels[perm])


def test_small_clusters_are_discarded_and_ids_go_by_size():
    pts = stages.voxel_downsample(two_objects_and_noise(), SPACING).points
    labels = stages.cluster(pts, eps=0.05, min_points=3)
    summary = stages.summarise(pts, labels)
    assert summary.sizes[0] > summary.sizes[1]
    kept = stages.discard_small(labels, int(summary.sizes[1]), pts)
    assert kept.max() == 0 and np.count_nonzero(kept == 0) == summary.sizes[0]


def test_selection_centred_by_index_by_ids_and_unknown_ids():
    pts = stages.voxel_downsample(two_objects_and_noise(), SPACING).points
    labels = stages.discard_small(stages.cluster(pts, 0.05, 10), 5, pts)
    s = stages.summarise(pts, labels)
    above_small = np.array([0.33, 0.35 + 0.03, 0.8])
    assert stages.select_clusters(s, above_small, [0, 0, -1], True, 0, []) == [1]
    assert stages.select_clusters(s, VIEW, [0, 0, -1], True, 0, []) == [0]
    assert stages.select_clusters(s, above_small, [0, 0, -1], False, 0, []) == [0]
    assert stages.select_clusters(s, VIEW, [0, 0, -1], True, 0, [1, 0, 1]) == [0, 1]
    with pytest.raises(ValueError, match=r"cluster ids \[7\] do not exist"):
        stages.select_clusters(s, VIEW, [0, 0, -1], True, 0, [7])
    with pytest.raises(ValueError, match="cluster_idx 5"):
        stages.select_clusters(s, VIEW, [0, 0, -1], False, 5, [])


def flat_object():
    pts = stages.voxel_downsample(sheet(), SPACING).points
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1))


def test_modes_parse_and_bad_modes_name_the_choices():
    assert parse_mode("centre-x").kind == "centre"
    assert parse_mode("specific-y:3,1,4").indices == (3, 1, 4)
    assert parse_mode("auto").axis is None
    for bad in ("centre-z", "specific-x:", "specific-x:a", "diagonal"):
        with pytest.raises(ProfileError, match="multi-x"):
            parse_mode(bad)


def test_every_mode_returns_what_it_promises_on_a_sheet():
    pts, normals = flat_object()
    # slices are the layers of the world-anchored voxel grid
    cell = np.floor(pts / SPACING).astype(int)
    nx, ny = (len(np.unique(cell[:, k])) for k in (0, 1))
    assert 30 <= nx <= 31 and 40 <= ny <= 41  # 0.30 x 0.40 m at 1 cm (noise may straddle)
    mid = (pts[:, 0].min() + pts[:, 0].max()) / 2
    centre = make_profiles(pts, normals, "centre-x", SPACING)
    assert [(p.axis, p.slice_index) for p in centre] == [
        ("x", int(np.floor(mid / SPACING) - cell[:, 0].min()))]
    # the x profile runs along y over the sheet's width, a point every `spacing`
    p = centre[0]
    assert np.ptp(p.points[:, 0]) < 1e-9  # flattened on the slab axis
    assert np.all(np.diff(p.points[:, 1]) > 0)  # ordered, from smaller y
    assert np.linalg.norm(np.diff(p.points, axis=0), axis=1) == pytest.approx(SPACING, rel=0.15)
    assert make_profiles(pts, normals, "centre-y", SPACING)[0].axis == "y"
    multi_x = make_profiles(pts, normals, "multi-x", SPACING)
    assert [p.slice_index for p in multi_x] == list(range(nx))
    assert len(make_profiles(pts, normals, "multi-y", SPACING)) == ny
    spec = make_profiles(pts, normals, "specific-y:0,5,2", SPACING)
    assert [(p.axis, p.slice_index) for p in spec] == [("y", 0), ("y", 5), ("y", 2)]
    with pytest.raises(ProfileError, match="do not exist"):
        make_profiles(pts, normals, f"specific-x:{nx}", SPACING)


def test_an_empty_slice_is_replaced_by_the_next_one():
    pts, normals = flat_object()
    gap = np.isin(slice_indices(pts, "x", SPACING), [5, 6])
    pts, normals = pts[~gap], normals[~gap]
    got = make_profiles(pts, normals, "specific-x:5,6,3", SPACING)
    assert [p.slice_index for p in got] == [7, 7, 3]
    assert 5 not in [p.slice_index for p in make_profiles(pts, normals, "multi-x", SPACING)]


def test_cluster_trim_shrinks_both_ends():
    pts, normals = flat_object()
    full = make_profiles(pts, normals, "centre-x", SPACING)[0]
    trimmed = make_profiles(pts, normals, "centre-x", SPACING, cluster_trim=0.05)[0]
    assert np.ptp(trimmed.points[:, 1]) == pytest.approx(np.ptp(full.points[:, 1]) - 0.10,
                                                         abs=SPACING)
    with pytest.raises(ProfileError, match="at least 2"):
        make_profiles(pts, normals, "centre-x", SPACING, cluster_trim=0.3)


def test_multi_mode_with_no_slice_of_two_points_is_a_profile_error():
    # two points a slice apart across x: every slice holds one point, none makes a profile
    pts = np.array([[0.0, 0.0, 0.1], [3 * SPACING, 0.0, 0.1]])
    normals = np.tile([0.0, 0.0, 1.0], (2, 1))
    with pytest.raises(ProfileError, match="no slice across x has two points"):
        make_profiles(pts, normals, "multi-x", SPACING)


def test_a_curved_section_is_followed_around_not_sorted():
    pts = stages.voxel_downsample(cylinder_cap(full=True), SPACING).points
    normals = stages.estimate_normals(pts, np.array([0.4, 0.0, 0.2]), 0.06, 30)
    ring = make_profiles(pts, normals, "centre-x", SPACING)[0]
    steps = np.linalg.norm(np.diff(ring.points, axis=0), axis=1)
    # going around the circle: every step about `spacing`, the whole circumference covered
    assert steps.max() < 2.5 * SPACING
    assert steps.sum() == pytest.approx(2 * np.pi * 0.1, rel=0.1)
    # a sort by y would jump across the circle
    by_y = ring.points[np.argsort(ring.points[:, 1])]
    assert np.linalg.norm(np.diff(by_y, axis=0), axis=1).max() > 5 * SPACING


def test_smoothing_keeps_the_ends_of_a_profile_in_place():
    # a zig-zag section: the average moves every interior point, never the two ends
    t = np.arange(9) * SPACING
    zigzag = np.stack([t, np.zeros(9), 0.2 + 0.002 * (-1.0) ** np.arange(9)], axis=1)
    for window in (3, 5):
        smooth = smooth_along(zigzag, window)
        np.testing.assert_allclose(smooth[[0, -1]], zigzag[[0, -1]], rtol=0, atol=1e-12)
        half = window // 2
        inner = np.stack([zigzag[i - half:i + half + 1].mean(axis=0)
                          for i in range(half, 9 - half)])
        np.testing.assert_allclose(smooth[half:9 - half], inner)
        assert np.ptp(smooth[half:9 - half, 2]) < np.ptp(zigzag[:, 2])
    # near an end the window shrinks symmetrically, so the point is not pulled along
    np.testing.assert_allclose(smooth_along(zigzag, 5)[1], zigzag[:3].mean(axis=0))


def inclined_plane(slope_deg: float, roll_deg: float, noise: float, seed: int = 0):
    """A 0.30 x 0.30 m plane rising `slope_deg` along x and `roll_deg` along y, sampled every
    2 mm with `noise` (m) along its normal, voxelised and with normals as the profiler makes
    them; returns the points, normals, a point on the plane and its unit normal."""
    rng = np.random.default_rng(seed)
    gx, gy = np.tan(np.radians(slope_deg)), np.tan(np.radians(roll_deg))
    normal = np.array([-gx, -gy, 1.0]) / np.linalg.norm([-gx, -gy, 1.0])
    x, y = np.meshgrid(np.arange(0.30, 0.60, 0.002), np.arange(-0.15, 0.15, 0.002))
    x, y = x.ravel(), y.ravel()
    raw = np.stack([x, y, 0.15 + gx * (x - 0.30) + gy * y], axis=1)
    raw += rng.normal(0, noise, (len(raw), 1)) * normal
    vox = stages.voxel_downsample(raw, SPACING)
    normals = stages.estimate_normals(vox.points, VIEW, 0.06, 30, weights=vox.counts)
    return vox.points, normals, np.array([0.30, 0.0, 0.15]), normal


@pytest.mark.parametrize("slope_deg, roll_deg",
                         [(25.0, 0.0), (25.0, 15.0), (0.0, 25.0), (70.0, 0.0)])
def test_profile_points_stay_on_a_sloped_surface(slope_deg, roll_deg):
    # flattening a slab onto its mid-plane along the slab axis would lift points off a
    # surface that slopes along that axis by up to spacing / 2 * sin(slope): 2.1 mm at 25 deg
    noise = 0.0002
    pts, normals, on_plane, normal = inclined_plane(slope_deg, roll_deg, noise)
    for mode in ("centre-x", "multi-x", "centre-y", "multi-y"):
        for p in make_profiles(pts, normals, mode, SPACING):
            off = np.abs((p.points - on_plane) @ normal)
            # a voxel at the plane's rim may hold a single sample: within 4 sigma of noise
            assert off.max() < 4 * noise, (mode, p.slice_index, off.max())
            # still one planar section where the surface allows (it faces away from the slab
            # axis by more than 30 deg): the slab coordinate is constant along the profile
            if p.axis == "y" or slope_deg < 60:
                assert np.ptp(p.points[:, "xy".index(p.axis)]) < 1e-6, (mode, p.slice_index)


def test_auto_picks_the_direction_the_normals_turn_in():
    pts = stages.voxel_downsample(cylinder_cap(), SPACING).points
    normals = stages.estimate_normals(pts, VIEW, 0.06, 30)
    assert auto_axis(normals) == "x"  # the section curves along y: slices across x
    turned = pts[:, [1, 0, 2]]
    assert auto_axis(normals[:, [1, 0, 2]]) == "y"
    got = make_profiles(turned, normals[:, [1, 0, 2]], "auto", SPACING)
    assert len(got) == 1 and got[0].axis == "y"


def test_pipeline_errors_are_perception_errors():
    params = PipelineConfig()
    with pytest.raises(PerceptionError, match="empty"):
        process_cloud(np.zeros((0, 3)), VIEW, None, params)
    sparse = np.random.default_rng(0).random((30, 3)) * 3.0  # nothing dense enough
    with pytest.raises(PerceptionError, match="no cluster"):
        process_cloud(sparse, VIEW, None, params)
    result = process_cloud(sheet(), VIEW, np.array([0, 0, -1.0]), params)
    with pytest.raises(PerceptionError, match="do not exist"):
        profile(result, "centre-x", [3], params)
    profiles, timings = profile(result, "multi-y", [0], params)
    # 40 or 41 slabs across y; the border slabs lie along the edge and are left out
    assert len(profiles) in (38, 39) and set(timings) == {"object", "slices", "profiles"}
    # a patch 1.5 cm square is all edge: no profile is left, and the error says why
    patch = process_cloud(sheet(nx=3, ny=3), VIEW, np.array([0, 0, -1.0]), params)
    with pytest.raises(PerceptionError, match="runs along the object's edge"):
        profile(patch, "centre-y", [0], params)


def test_points_behind_the_surface_are_hidden_and_visible_ones_kept():
    top = stages.voxel_downsample(sheet(), SPACING).points
    below = top[::3] - [0.0, 0.0, 0.08]  # seen "through" the sheet: hidden
    beside = np.array([[0.8, 0.5, 0.0]])  # lower, but nothing in front of it
    # a steep wall beside the sheet, its normal about 65 deg from the line of sight
    t = np.arange(0, 0.1, 0.004)
    a, b = np.meshgrid(t, t)
    wall = np.stack([0.35 + a.ravel() * np.cos(np.radians(65)), b.ravel() - 0.45,
                     0.05 + a.ravel() * np.sin(np.radians(65))], axis=1)
    wall = stages.voxel_downsample(wall, SPACING).points
    cloud = np.vstack([top, below, beside, wall])
    kept = stages.line_of_sight(cloud, VIEW, np.array([0.0, 0.0, -1.0]), SPACING)
    n_top, n_below = len(top), len(below)
    assert set(range(n_top)) <= set(kept.tolist())
    assert not set(range(n_top, n_top + n_below)) & set(kept.tolist())
    assert n_top + n_below in kept
    assert set(range(n_top + n_below + 1, len(cloud))) <= set(kept.tolist())
    # shuffling the points changes nothing
    perm = np.random.default_rng(0).permutation(len(cloud))
    assert sorted(perm[stages.line_of_sight(cloud[perm], VIEW, [0, 0, -1.0], SPACING)]) == \
        sorted(kept.tolist())


def test_support_plane_is_the_floor_under_the_object_not_a_seat_or_the_object():
    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(0.2, 0.8, 3000), rng.uniform(-0.3, 0.3, 3000),
                  rng.normal(0.0, 0.002, 3000)]
    seat = np.c_[rng.uniform(0.4, 0.6, 800), rng.uniform(-0.1, 0.1, 800),
                 np.full(800, 0.15) + rng.normal(0.0, 0.002, 800)]
    legs = np.c_[np.full(200, 0.41), np.full(200, -0.09), rng.uniform(0.0, 0.15, 200)]
    normal, d = stages.support_plane(np.vstack([seat, floor, legs]), 0.01, 0.05)
    assert normal[2] > 0.999 and abs(d) < 0.003  # the floor z = 0, not the seat z = 0.15
    # the seat alone is the object, not its own support
    assert stages.support_plane(seat, 0.01, 0.05) is None
    # the seat on its legs without a floor: points below it, so it is no support either
    assert stages.support_plane(np.vstack([seat, legs]), 0.01, 0.05) is None
    # deterministic: the same cloud gives the same plane
    again = stages.support_plane(np.vstack([seat, floor, legs]), 0.01, 0.05)
    assert np.array_equal(again[0], normal) and again[1] == d


def test_a_small_part_on_a_large_floor_stands_on_it_and_strays_do_not():
    """A part holding 1 % of the cloud makes the floor its support (it used to need 5 %,
    and a ball 6 cm high on the floor was planned as the floor); a handful of stray
    returns above a lone sheet leave the sheet the object."""
    rng = np.random.default_rng(4)
    floor = np.c_[rng.uniform(0.2, 0.8, 6000), rng.uniform(-0.3, 0.3, 6000),
                  rng.normal(0.0, 0.003, 6000)]
    part = np.c_[rng.uniform(0.44, 0.50, 60), rng.uniform(-0.03, 0.03, 60),
                 rng.uniform(0.03, 0.06, 60)]
    normal, d = stages.support_plane(np.vstack([floor, part]), 0.01, 0.02)
    assert normal[2] > 0.999 and abs(d) < 0.003
    strays = np.c_[rng.uniform(0.2, 0.8, stages.SUPPORT_MIN_STANDING - 1),
                   rng.uniform(-0.3, 0.3, stages.SUPPORT_MIN_STANDING - 1),
                   rng.uniform(0.03, 0.1, stages.SUPPORT_MIN_STANDING - 1)]
    assert stages.support_plane(np.vstack([floor, strays]), 0.01, 0.02) is None


def test_edge_points_are_those_with_one_sided_neighbourhoods():
    pts = sheet()
    normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    edge = stages.boundary_mask(pts, normals, 0.01)
    x, y = pts[:, 0], pts[:, 1]
    inner = (x > x.min() + 0.03) & (x < x.max() - 0.03) & (y > y.min() + 0.03) & \
        (y < y.max() - 0.03)
    rim = (x < x.min() + 0.004) | (x > x.max() - 0.004) | (y < y.min() + 0.004) | \
        (y > y.max() - 0.004)
    assert not edge[inner].any() and edge[rim].mean() > 0.95


def roof(noise: float = 0.0015, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A ridge of two faces at +-40 deg meeting along y (a pyramid's or a stepped part's
    crease), sampled at 5 mm with depth noise; the points and each one's true normal."""
    rng = np.random.default_rng(seed)
    u, y = np.meshgrid(np.arange(-0.08, 0.08, 0.005), np.arange(-0.1, 0.1, 0.005))
    u, y = u.ravel(), y.ravel()
    slope = np.tan(np.radians(40.0))
    pts = np.stack([0.4 + u, y, 0.2 - slope * np.abs(u)], axis=1)
    side = np.sign(u + 1e-9)
    true = np.stack([side * np.sin(np.radians(40.0)), np.zeros_like(u),
                     np.full(len(u), np.cos(np.radians(40.0)))], axis=1)
    return pts + rng.normal(0.0, noise, pts.shape) * [0.0, 0.0, 1.0], true


@pytest.mark.parametrize("fit", ["plane", "quadric"])
def test_normals_near_a_crease_are_those_of_their_own_face(fit):
    pts, true = roof()
    vox = stages.voxel_downsample(pts, SPACING)
    truth = true[cKDTree(pts).query(vox.points)[1]]
    fitted = stages.fit_surface(vox.points, VIEW, 0.06, 100, weights=vox.counts, fit=fit)
    error = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", fitted.normals, truth), -1, 1)))
    # 2 to 4 cm from the ridge a 6 cm neighbourhood straddles it and averages the faces
    # (tilting the normal by tens of degrees); a smaller one lies on the point's own face
    near = (np.abs(vox.points[:, 0] - 0.4) > 0.02) & (np.abs(vox.points[:, 0] - 0.4) < 0.04) \
        & (np.abs(vox.points[:, 1]) < 0.06)
    assert near.sum() > 20
    assert np.median(error[near]) < 3.0 and np.percentile(error[near], 90) < 6.0
    # a flat face far from the ridge keeps the largest neighbourhood: noise averaged away
    assert np.all(np.isfinite(fitted.residual)) and fitted.residual.max() < 0.01


def test_stray_returns_beside_a_surface_are_told_from_its_edges():
    """Returns scattered centimetres into the air (a face seen at grazing incidence) are
    strays; the sheet's own rim and corners, with half and a quarter of the neighbours,
    are not."""
    rng = np.random.default_rng(4)
    surface = sheet()
    strays = np.stack([rng.uniform(0.25, 0.55, 60), rng.uniform(-0.2, 0.2, 60),
                       rng.uniform(0.2, 0.35, 60)], axis=1)
    vox = stages.voxel_downsample(np.vstack([surface, strays]), SPACING)
    stray = stages.stray_mask(vox.points, vox.counts, SPACING)
    in_air = vox.points[:, 2] > 0.18
    assert in_air.sum() > 40 and stray[in_air].mean() > 0.95
    assert not stray[~in_air].any()
    assert not stages.stray_mask(np.zeros((0, 3)), np.zeros(0), SPACING).any()


def test_a_single_tilted_normal_along_a_profile_goes_and_a_crease_stays():
    up, side = np.array([0.0, 0.0, 1.0]), np.array([0.7071, 0.0, 0.7071])
    normals = np.array([up] * 6 + [side] * 6)  # a 45 deg crease between points 5 and 6
    normals[2] = [0.6, 0.0, 0.8]  # one neighbourhood's noise tilted this one by 37 deg
    out = median_along(normals)
    assert np.allclose(out[:6], up) and np.allclose(out[6:], side / np.linalg.norm(side))
    assert np.allclose(median_along(normals[:2]), normals[:2])  # too short to filter


def test_an_object_s_foot_below_trim_base_stays_and_the_floor_s_noise_goes():
    """A 3 cm high block on a noisy floor (5 mm): below trim_base (5 cm) it is kept, as it
    joins the post on it that rises above trim_base; floor returns as high as the block,
    away from it, go."""
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(0.2, 0.7, 0.005), np.arange(-0.25, 0.25, 0.005))
    floor = np.stack([x.ravel(), y.ravel(), rng.normal(0.0, 0.005, x.size)], axis=1)
    floor = floor[(np.abs(floor[:, 0] - 0.45) > 0.12) | (np.abs(floor[:, 1]) > 0.12)]
    outliers = floor[rng.choice(len(floor), 20, replace=False)] * [1, 1, 0] + [0, 0, 0.03]
    a, b = np.meshgrid(np.arange(-0.1, 0.1, 0.005), np.arange(-0.1, 0.1, 0.005))
    block = np.stack([a.ravel() + 0.45, b.ravel(), np.full(a.size, 0.03)], axis=1)
    disc = block[np.linalg.norm(block[:, :2] - [0.45, 0.0], axis=1) < 0.03]
    post = np.concatenate([disc + [0, 0, dz] for dz in np.arange(0.01, 0.07, 0.01)])
    cloud = np.concatenate([floor, outliers, block, post])
    result = process_cloud(cloud, VIEW, np.array([0, 0, -1.0]), PipelineConfig())
    kept = result.points
    on_block = (np.abs(kept[:, 0] - 0.45) < 0.1) & (np.abs(kept[:, 1]) < 0.1)
    assert np.isclose(kept[on_block, 2], 0.03, atol=0.005).sum() > 300  # the block's top
    assert on_block.all()  # none of the floor's outliers at the block's height


def test_grown_from_follows_chains_of_candidates_only():
    points = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.05, 0, 0], [0.06, 0, 0]])
    seeds = np.array([True, False, False, False, False])
    candidates = ~seeds
    assert stages.grown_from(points, seeds, candidates, 0.015).tolist() == \
        [False, True, True, False, False]
    assert not stages.grown_from(points, seeds, np.zeros(5, bool), 0.015).any()
