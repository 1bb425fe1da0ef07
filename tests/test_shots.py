"""Shots and coverage as plain functions: a shot's metadata, its folder, and what the
shots' depth says was inspected (no bus here; tests/test_shots_session.py runs them
through the services)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from common import messages as m
from common.config import InspectionConfig
from common.geometry import transform
from services.recorder.fixtures import camera_K
from services.session.coverage import (
    ShotDepth,
    coverage_map,
    find_gaps,
    gap_targets,
    inspected_by_shot,
    object_patches,
    seen_by_shot,
)
from services.session.shots import ShotFolder, depth_millimetres, make_shot, shot_geometry

W, H = 64, 48
K = camera_K(W, H)
STANDOFF = 0.25


def looking_down_at(x: float, y: float, height: float = STANDOFF) -> np.ndarray:
    """A camera `height` above the point (x, y, 0) of the floor, optical axis down."""
    return transform(R=np.diag([1.0, -1.0, -1.0]), t=[x, y, height])


def floor_depth(T: np.ndarray, z_floor: float = 0.0, scale: float = 1e-3) -> np.ndarray:
    """The depth image (device units) of the plane z = z_floor seen from camera T (looking
    straight down)."""
    return np.full((H, W), round((T[2, 3] - z_floor) / scale), np.uint16)


def frame_at(T: np.ndarray, depth: np.ndarray | None = None, seq: int = 0) -> m.RgbdFrame:
    v, u = np.mgrid[0:H, 0:W]
    color = np.stack([u * 4, v * 5, np.full_like(u, 90)], -1).astype(np.uint8)
    return m.RgbdFrame(camera_id="d435", seq=seq, width=W, height=H, K=K,
                       depth=floor_depth(T) if depth is None else depth, depth_scale=1e-3,
                       color=color, T_world_camera=T)


def shot_at(T: np.ndarray, target: int = 0, depth: np.ndarray | None = None) -> m.Shot:
    point = T[:3, 3] + STANDOFF * T[:3, 2]
    return make_shot(frame_at(T, depth, seq=target), session_id="s1", target=target,
                     profile_id=target // 2, attempt=1, T_world_camera_planned=T,
                     q=np.zeros(7), T_world_camera=T, surface_point=point,
                     normal=-T[:3, 2])


def floor_patches(half: float, spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    s = np.arange(-half, half + 1e-9, spacing)
    x, y = np.meshgrid(s, s, indexing="ij")
    points = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    return points, np.tile([0.0, 0.0, 1.0], (len(points), 1))


# -- a shot's metadata ---------------------------------------------------------------------


def test_head_on_shot_geometry_is_the_standoff_and_the_pinhole_footprint():
    T = looking_down_at(0.4, 0.1)
    standoff, incidence, mm_per_px = shot_geometry(T, K, np.array([0.4, 0.1, 0.0]),
                                                   np.array([0.0, 0.0, 1.0]))
    assert standoff == pytest.approx(STANDOFF)
    assert incidence == pytest.approx(0.0, abs=1e-6)
    assert mm_per_px == pytest.approx(1e3 * STANDOFF / K[0, 0])


def test_a_tilted_surface_stretches_the_footprint_by_one_over_cos_incidence():
    T = looking_down_at(0.0, 0.0)
    tilt = math.radians(60.0)
    normal = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    _, incidence, mm_per_px = shot_geometry(T, K, np.zeros(3), normal)
    assert incidence == pytest.approx(60.0)
    assert mm_per_px == pytest.approx(2e3 * STANDOFF / K[0, 0])
    # off the optical axis a pixel subtends less: cos^2 of the angle off the axis
    off = np.array([STANDOFF, 0.0, 0.0])  # 45 deg off the axis, seen along the normal
    _, _, oblique = shot_geometry(T, K, off, (T[:3, 3] - off) / np.linalg.norm(T[:3, 3] - off))
    assert oblique == pytest.approx(1e3 * STANDOFF * math.sqrt(2) * 0.5 / K[0, 0])


def test_a_camera_on_the_point_or_a_zero_normal_is_a_clear_error():
    T = looking_down_at(0.0, 0.0)
    with pytest.raises(ValueError, match="no standoff"):
        shot_geometry(T, K, T[:3, 3], np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="zero length"):
        shot_geometry(T, K, np.zeros(3), np.zeros(3))


def test_shot_carries_the_frame_and_its_metadata():
    T = looking_down_at(0.5, 0.0)
    shot = shot_at(T, target=7)
    assert shot.request_id == "s1-shot-7" and shot.target == 7 and shot.profile_id == 3
    assert shot.standoff_m == pytest.approx(STANDOFF) and shot.incidence_deg < 1e-6
    assert shot.exposure_us is None  # the simulated camera reports none
    back = m.Shot.decode(shot.encode())
    assert np.array_equal(back.depth, shot.depth) and np.array_equal(back.color, shot.color)
    assert np.array_equal(back.T_world_camera, T) and back.mm_per_px == shot.mm_per_px


@pytest.mark.parametrize("change, field", [
    ({"attempt": 3}, "attempt"), ({"target": -1}, "target"),
    ({"depth": np.zeros((5, 8), np.uint16)}, "depth"), ({"depth_scale": 0.0}, "depth_scale"),
    ({"T_world_camera": np.full((4, 4), np.nan)}, "T_world_camera"),
])
def test_a_malformed_shot_is_rejected_naming_the_field(change, field):
    wire = shot_at(looking_down_at(0.0, 0.0)).__dict__ | change
    with pytest.raises(m.MessageError) as info:
        m.Shot(**wire)
    assert info.value.field == field


def test_depth_goes_to_millimetres_whatever_the_device_unit():
    depth = np.array([[0, 1000, 4000]], np.uint16)
    assert depth_millimetres(depth, 1e-3) is depth
    assert depth_millimetres(depth, 1e-4).tolist() == [[0, 100, 400]]
    assert depth_millimetres(np.array([[60000]], np.uint16), 1e-2).tolist() == [[65535]]


# -- the folder ------------------------------------------------------------------------------


def test_folder_holds_the_images_and_an_index_any_tool_reads(tmp_path):
    folder = ShotFolder(tmp_path / "inspection", "s1")
    shots = [shot_at(looking_down_at(0.1 * k, 0.0), target=k) for k in (0, 2)]
    for shot in shots:
        folder.add(shot)
    folder.miss(1, 0, "no frame of the settled arm within 2.0 s")
    index_path = folder.write_index()
    assert index_path == tmp_path / "inspection" / "shots" / "index.json"
    assert sorted(p.name for p in (tmp_path / "inspection" / "shots").iterdir()) == [
        "0000_color.png", "0000_depth.png", "0002_color.png", "0002_depth.png", "index.json"]
    index = json.loads(index_path.read_text())  # plain JSON, nothing of surfpath needed
    assert index["session"] == "s1" and index["taken"] == 2 and index["missed_count"] == 1
    assert index["missed"] == [{"target": 1, "profile": 0,
                                "reason": "no frame of the settled arm within 2.0 s"}]
    entry = index["shots"][1]
    assert entry["target"] == 2 and entry["color"] == "0002_color.png"
    assert entry["depth"] == "0002_depth.png"
    assert np.allclose(entry["T_world_camera"], shots[1].T_world_camera)
    assert np.allclose(entry["K"], K) and entry["standoff_m"] == pytest.approx(STANDOFF)
    for key in ("T_world_camera_planned", "q", "surface_point", "normal", "incidence_deg",
                "mm_per_px", "exposure_us", "profile", "stamp", "attempt"):
        assert key in entry
    depth = np.asarray(Image.open(index_path.parent / entry["depth"]))
    assert depth.dtype == np.uint16 and depth.shape == (H, W) and depth[0, 0] == 250
    color = np.asarray(Image.open(index_path.parent / entry["color"]))
    assert np.array_equal(color, shots[1].color)


# -- coverage ---------------------------------------------------------------------------------


def test_a_floor_seen_head_on_everywhere_is_inspected_with_no_gaps():
    points, normals = floor_patches(0.05)
    shots = [ShotDepth.of(shot_at(looking_down_at(0.0, 0.0)))]
    msg, gaps = coverage_map("s1", points, normals, shots, 0.01, STANDOFF, InspectionConfig())
    assert msg.inspected_share == 1.0 and (msg.inspected_by == 1).all()
    assert len(gaps) == 0 and gaps.listing() == [] and len(msg.gap_patches) == 0


def test_what_the_image_misses_is_a_gap_where_and_as_large_as_it_is():
    points, normals = floor_patches(0.2)  # 0.4 m square: wider than one view at 0.25 m
    shots = [ShotDepth.of(shot_at(looking_down_at(-0.1, 0.0), target=0)),
             ShotDepth.of(shot_at(looking_down_at(0.1, 0.0), target=1))]
    msg, gaps = coverage_map("s1", points, normals, shots, 0.01, STANDOFF, InspectionConfig())
    half_w = 0.5 * W * STANDOFF / K[0, 0]  # the views' half footprints on the floor
    half_h = 0.5 * H * STANDOFF / K[1, 1]
    in_view = (np.abs(points[:, 1]) < half_h - 0.006) & (
        (np.abs(points[:, 0] + 0.1) < half_w - 0.006)
        | (np.abs(points[:, 0] - 0.1) < half_w - 0.006))
    assert (msg.inspected_by[in_view] > 0).all()
    assert 0.0 < msg.inspected_share < 1.0
    # the strips beyond the views' short sides (|y| > half_h) are two gaps, one each side
    assert len(gaps) == 2
    assert np.allclose(np.abs(gaps.centroids[:, 1]), np.mean([half_h, 0.2]), atol=0.01)
    assert np.allclose(gaps.extents[:, 0], 0.41, atol=1e-9)
    assert gaps.areas_m2.sum() == pytest.approx((msg.inspected_by == 0).sum() * 1e-4)
    assert gaps.listing()[0]["area_cm2"] == pytest.approx(gaps.areas_m2[0] * 1e4, abs=0.05)


def test_a_patch_hidden_from_the_shot_or_without_a_return_is_not_inspected():
    points, normals = floor_patches(0.02)
    T = looking_down_at(0.0, 0.0)
    depth = floor_depth(T)
    depth[: H // 2] = floor_depth(T, z_floor=0.1)[: H // 2]  # something 0.1 m above the floor
    depth[H // 2:, : W // 2] = 0  # no return there
    seen = inspected_by_shot(points, normals, ShotDepth.of(shot_at(T, depth=depth)), STANDOFF,
                             InspectionConfig(), 0.01)
    # image rows grow towards -y (the camera's y axis points along world -y)
    hidden = points[:, 1] > 0.002
    dropped = (points[:, 1] < -0.002) & (points[:, 0] < -0.002)
    assert not seen[hidden].any() and not seen[dropped].any()
    assert seen[(points[:, 1] < -0.002) & (points[:, 0] > 0.002)].all()


def test_the_inspection_limits_are_the_scorer_s():
    points, normals = floor_patches(0.05)
    T = looking_down_at(0.0, 0.0)
    shot = ShotDepth.of(shot_at(T))
    assert inspected_by_shot(points, normals, shot, STANDOFF, InspectionConfig(), 0.01).all()
    # out of the range window: the standoff asked for is 0.1 m longer than the camera's
    assert not inspected_by_shot(points, normals, shot, STANDOFF + 0.1,
                                 InspectionConfig(range_window_m=0.05), 0.01).any()
    # a normal tilted past the incidence limit
    tilted = np.tile([math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))],
                     (len(points), 1))
    assert not inspected_by_shot(points, tilted, shot, STANDOFF, InspectionConfig(), 0.01).any()
    # only the central half of the image counts
    centre = inspected_by_shot(points, normals, shot, STANDOFF,
                               InspectionConfig(image_fraction=0.5), 0.01)
    assert 0 < centre.sum() < len(points)
    assert (np.abs(points[centre, 1]) <= 0.25 * H * STANDOFF / K[1, 1] + 1e-9).all()


def test_gaps_need_a_positive_spacing_and_matching_masks():
    points, _ = floor_patches(0.02)
    with pytest.raises(ValueError, match="spacing"):
        find_gaps(points, np.zeros(len(points), bool), 0.0)
    with pytest.raises(ValueError, match="does not match"):
        find_gaps(points, np.zeros(3, bool), 0.01)


def test_object_patches_of_several_captures_keep_one_per_voxel():
    points, normals = floor_patches(0.03)
    shifted = points + [0.002, 0.0, 0.0]  # the same voxels, seen again
    beyond = points + [0.1, 0.0, 0.0]
    got, got_normals = object_patches([(points, normals), (shifted, normals),
                                       (beyond, normals)], 0.01)
    assert len(got) == 2 * len(points) and len(got_normals) == len(got)
    assert object_patches([], 0.01)[0].shape == (0, 3)


def test_a_full_resolution_shot_passes_the_bus_s_size_limit():
    """Every service refuses payloads larger than any real one of their type: a shot at
    the configured camera's full resolution must fit (and the recorder then keeps it)."""
    from common.admission import payload_limits
    from common.config import Config

    config = Config()
    w, h = config.camera.width, config.camera.height
    frame = m.RgbdFrame(camera_id="d435", seq=0, width=w, height=h, K=camera_K(w, h),
                        depth=np.full((h, w), 65535, np.uint16), depth_scale=1e-3,
                        color=np.full((h, w, 3), 255, np.uint8),
                        T_world_camera=looking_down_at(0.0, 0.0))
    T = looking_down_at(0.0, 0.0)
    shot = make_shot(frame, session_id="s" * 40, target=10_000, profile_id=500, attempt=2,
                     T_world_camera_planned=T, q=np.zeros(7), T_world_camera=T,
                     surface_point=np.array([0.0, 0.0, 0.0]), normal=np.array([0.0, 0.0, 1.0]))
    limits = payload_limits(config)
    assert len(shot.encode()) <= limits["Shot"] < 2 * len(shot.encode())
    points, normals = floor_patches(0.3)  # 3721 patches, none inspected: one gap
    msg, _ = coverage_map("s1", points, normals, [], 0.01, STANDOFF, InspectionConfig())
    assert len(msg.encode()) <= limits["CoverageMap"]


def test_a_gap_is_filled_by_looking_at_its_middle_along_its_normal():
    points, normals = floor_patches(0.1)
    tilt = np.array([0.0, math.sin(0.3), math.cos(0.3)])
    strip = (points[:, 0] > 0.035) & (points[:, 0] < 0.065)  # 3 patches wide, 21 long
    normals[strip] = tilt
    corner = (points[:, 0] < -0.085) & (points[:, 1] < -0.085)  # a 2 x 2 corner
    aims, aim_normals = gap_targets(points, normals, ~(strip | corner), 0.01)
    assert len(aims) == 2  # largest first: the strip, then the corner
    assert np.allclose(aims[0], [0.05, 0.0, 0.0]) and np.allclose(aim_normals[0], tilt)
    assert np.isin(aims[1][:2].round(3), [-0.1, -0.09]).all() and aims[1][2] == 0.0
    assert np.allclose(aim_normals[1], [0.0, 0.0, 1.0])
    assert gap_targets(points, normals, np.ones(len(points), bool), 0.01)[0].shape == (0, 3)


def test_a_patch_at_the_silhouette_counts_when_its_surface_is_within_half_a_patch():
    """A voxel's centroid at an object's edge can project just beyond it, onto the
    background: the shot still saw the patch if its surface lies within half a patch."""
    w, h = 640, 480
    K_full = camera_K(w, h)
    T = looking_down_at(0.0, 0.0)
    depth = np.full((h, w), 750, np.uint16)  # the floor, 0.5 m below the object's top
    depth[:, : w // 2] = 250  # the object's top face ends at the middle column
    shot = ShotDepth(T, K_full, w, h, depth[::4, ::4].astype(np.float32) * 1e-3, 4)
    edge_x = (w // 2 - K_full[0, 2]) * STANDOFF / K_full[0, 0]
    points = np.array([[edge_x - 0.01, 0.0, 0.0], [edge_x + 0.003, 0.0, 0.0],
                       [edge_x + 0.008, 0.0, 0.0]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    seen = inspected_by_shot(points, normals, shot, STANDOFF, InspectionConfig(), 0.01)
    assert seen.tolist() == [True, True, False]  # on it; 3 mm off; 8 mm off (> 5 mm)


@pytest.mark.parametrize("k1", [0.12, -0.12], ids=["pincushion", "barrel"])
def test_a_patch_counts_where_the_lens_puts_it_in_the_image(k1: float):
    """Through a distorted lens the image's edge is not where a pinhole puts it: a patch
    counts when the lens shows it, whichever way the lens bends."""
    from common.camera import distort

    w, h = 640, 480
    K = camera_K(w, h)
    depth = np.full((h // 4, w // 4), STANDOFF, np.float32)  # a floor facing the camera
    coeffs = np.array([k1, 0.0, 0.0, 0.0, 0.0])
    lens = ShotDepth(looking_down_at(0.0, 0.0), K, w, h, depth, 4, "brown_conrady", coeffs)
    pinhole = ShotDepth(looking_down_at(0.0, 0.0), K, w, h, depth, 4)
    # patches along the image's x axis, out to beyond its edge by a pinhole and a lens
    x = np.linspace(0.0, 1.4 * (w / 2) * STANDOFF / K[0, 0], 400)
    points = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    up = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    criteria = InspectionConfig(max_incidence_deg=89.0)
    u = K[0, 0] * distort(x / STANDOFF, np.zeros_like(x), "brown_conrady", coeffs)[0] + K[0, 2]
    shown = np.abs(u - (w - 1) / 2.0) <= w / 2.0
    seen = inspected_by_shot(points, up, lens, STANDOFF, criteria, 0.01)
    assert seen.tolist() == shown.tolist()
    # the edge moves by about 10 px: some 9 of the patches 0.45 mm apart
    assert (seen != inspected_by_shot(points, up, pinhole, STANDOFF, criteria, 0.01)).sum() > 5


def test_a_patch_the_shots_see_through_is_no_surface_and_no_gap():
    """A capture's flying pixels at an object's edge make voxels in mid-air: a shot that
    looks at one sees the surface beyond it, so it is left out of the share and the gaps
    (hidden patches, whose depth lies in front of them, stay gaps)."""
    points, _ = floor_patches(0.05)
    mid_air = points[:3] + [0.0, 0.0, 0.05]  # 5 cm above the floor, nearer the camera
    buried = points[3:5] - [0.0, 0.0, 0.05]  # 5 cm below it: hidden by the floor
    shot = ShotDepth.of(shot_at(looking_down_at(0.0, 0.0)))
    patches = np.vstack([points, mid_air, buried])
    up = np.tile([0.0, 0.0, 1.0], (len(patches), 1))
    inspected, through = seen_by_shot(patches, up, shot, STANDOFF, InspectionConfig(), 0.01)
    n = len(points)
    assert inspected[:n].all() and not inspected[n:].any()
    assert through[n:n + 3].all() and not through[:n].any() and not through[n + 3:].any()
    msg, gaps = coverage_map("s1", patches, up, [shot], 0.01, STANDOFF, InspectionConfig())
    assert (msg.seen_through[n:n + 3] == 1).all()
    assert msg.inspected_share == pytest.approx(n / (n + 2))  # mid-air patches left out
    assert len(gaps) == 1 and gaps.patches[0] == 2  # the buried pair
