"""The simulated D435 against analytic truth, and its noise model against the formulas."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from common.camera import hfov_deg, intrinsics
from common.config import CameraConfig, Config, NoiseConfig
from common.geometry import transform
from common.robot import CAMERA_FRAME, PandaModel
from common.scene import load_scene, parse_scene
from services.camera.noise import NoiseModel, depth_rms_m, discontinuities, strobe_lit
from services.camera.sim import SimulatedCamera
from services.evaluation.score import CameraModel

QUIET = NoiseConfig(enabled=False)
# looking straight down: camera z = world -z, camera x = world -y (as down_med)
R_DOWN = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _camera(scene, noise: NoiseConfig = QUIET, occlude_robot: bool = False,
            adaptive: bool = True, model: str = "d435", **camera) -> SimulatedCamera:
    config = Config()
    config.camera.noise = noise
    config.camera.model = model
    for name, value in camera.items():
        setattr(config.camera, name, value)
    return SimulatedCamera(scene, config.camera, occlude_robot=occlude_robot, adaptive=adaptive)


def _plane_scene(z: float = 0.0):
    return parse_scene({"objects": [{"primitive": "plane", "size": [6, 6],
                                     "pose": [0.5, 0, z, 0, 0, 0]}], "ground": False},
                       Path("plane.yaml"))


def _deproject(frame) -> np.ndarray:
    v, u = np.nonzero(frame.depth)
    z = frame.depth[v, u] * frame.depth_scale
    K = frame.K
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    T = frame.T_world_camera
    return pts @ T[:3, :3].T + T[:3, 3]


def test_camera_models_intrinsics():
    K, width, height = intrinsics(CameraConfig())  # the default: the real D435
    assert (width, height) == (640, 480) and K[0, 0] == K[1, 1]
    assert abs(K[0, 0] - 615.0) < 1.0 and hfov_deg(K, width) == pytest.approx(55.0, abs=0.5)
    assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(239.5)
    thesis, _, _ = intrinsics(CameraConfig(model="thesis"))
    assert hfov_deg(thesis, 640) == pytest.approx(69.4)
    # the D435's modes scale one sensor: 1280x720 keeps the 480-row fx times 1.5
    wide, _, _ = intrinsics(CameraConfig(width=1280, height=720))
    assert wide[0, 0] == pytest.approx(1.5 * K[0, 0])
    # every user takes the same intrinsics
    config = Config()
    camera = _camera(_plane_scene())
    np.testing.assert_array_equal(camera.K, K)
    np.testing.assert_array_equal(CameraModel.default(config.camera).K, K)
    np.testing.assert_array_equal(CameraModel.default().K, K)
    config.camera.model = "thesis"
    np.testing.assert_array_equal(SimulatedCamera(_plane_scene(), config.camera,
                                                  occlude_robot=False).K, thesis)


@pytest.mark.parametrize("adaptive", [True, False])
def test_tilted_plane_depth_within_1mm_on_every_pixel(adaptive):
    camera = _camera(_plane_scene(), adaptive=adaptive)
    # 0.6 m above the plane, tilted 20 degrees about the camera x axis
    tilt = np.array([[1, 0, 0], [0, math.cos(0.35), -math.sin(0.35)],
                     [0, math.sin(0.35), math.cos(0.35)]])
    T = transform(R_DOWN @ tilt, [0.5, 0.0, 0.6])
    frame = camera.render_at(T)
    assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.uint16
    assert np.all(frame.depth > 0)
    # analytic depth: the plane z=0 along each pixel's ray
    v, u = np.mgrid[0:480, 0:640]
    d = np.stack([(u - frame.K[0, 2]) / frame.K[0, 0], (v - frame.K[1, 2]) / frame.K[1, 1],
                  np.ones_like(u, dtype=float)], -1)
    d_world = d @ T[:3, :3].T
    truth_mm = -T[2, 3] / d_world[..., 2] * 1000.0
    assert np.abs(frame.depth - truth_mm).max() <= 1.0


def test_sphere_radius_recovered_within_2mm():
    scene = parse_scene({"objects": [{"primitive": "sphere", "radius": 0.1, "resolution": 200,
                                      "pose": [0.5, 0.0, 0.1, 0, 0, 0]}], "ground": False},
                        Path("sphere.yaml"))
    frame = _camera(scene).render_at(transform(R_DOWN, [0.5, 0.02, 0.55]))
    pts = _deproject(frame)
    assert len(pts) > 20000
    # linear least squares sphere fit: |p|^2 = 2 c.p + (r^2 - |c|^2)
    A = np.c_[2 * pts, np.ones(len(pts))]
    sol = np.linalg.lstsq(A, (pts**2).sum(1), rcond=None)[0]
    centre, radius = sol[:3], math.sqrt(sol[3] + sol[:3] @ sol[:3])
    assert radius == pytest.approx(0.1, abs=0.002)
    np.testing.assert_allclose(centre, [0.5, 0.0, 0.1], atol=0.003)


@pytest.mark.parametrize("scene_name", ["default", "sphere", "distractor"])
def test_adaptive_casting_matches_one_ray_per_pixel(scene_name):
    scene = load_scene(scene_name)
    q = np.array(Config().start_poses["down_med"].joints)
    fast = _camera(scene, occlude_robot=True).render(q)
    exact = _camera(scene, occlude_robot=True, adaptive=False).render(q)
    differ = np.abs(fast.depth.astype(int) - exact.depth.astype(int)) > 1
    assert differ.mean() < 1e-3
    assert np.abs(fast.color.astype(int) - exact.color.astype(int)).max(axis=2).mean() < 2


@pytest.mark.parametrize("distance", [0.5, 1.0])
def test_depth_noise_rms_follows_intel_formula(distance):
    noise = NoiseConfig(depth_model="intel", edge_dropout=False, grazing_dropout=False,
                        speckle_fraction=0.0, quantise_mm=0.0, seed=3)
    camera = _camera(_plane_scene(), noise)
    frame = camera.render_at(transform(R_DOWN, [0.5, 0.0, distance]))
    clean = _camera(_plane_scene()).render_at(transform(R_DOWN, [0.5, 0.0, distance]))
    err_mm = frame.depth.astype(float) - clean.depth.astype(float)
    # the uint16 millimetre output adds rounding: each image carries var 1/12 mm^2
    measured = math.sqrt(max(err_mm.var() - 2 / 12.0, 0.0)) / 1000.0
    expected = depth_rms_m(distance, camera.K[0, 0], noise.subpixel, noise.baseline_m)
    assert measured == pytest.approx(expected, rel=0.15)


def _ahn_sigma_m(z: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Ahn et al.'s D435 sigma, written out from the paper's fit."""
    return (0.001063 + 0.0007278 * z + 0.003949 * z**2
            + 0.022 * z**1.5 * theta / (np.pi / 2 - theta) ** 2)


def test_ahn_sigma_is_the_papers_figures():
    assert _ahn_sigma_m(np.array(0.25), np.array(0.0)) == pytest.approx(0.0015, abs=1e-4)
    assert _ahn_sigma_m(np.array(0.25), np.array(np.pi / 4)) == pytest.approx(0.005, abs=3e-4)


def test_depth_noise_per_pixel_std_follows_ahn_over_depth_and_incidence():
    # a synthetic image: depth 0.3 .. 0.9 m down the rows, incidence 0 .. 65 deg across
    height, width = 240, 320
    z = np.repeat(np.linspace(0.3, 0.9, height, dtype=np.float32)[:, None], width, 1)
    theta = np.repeat(np.radians(np.linspace(0.0, 65.0, width))[None, :], height, 0)
    cos = np.cos(theta).astype(np.float32)
    noise = NoiseConfig(edge_dropout=False, grazing_dropout=False, speckle_fraction=0.0,
                        quantise_mm=0.0, flying_fraction=0.0, seed=5)
    model = NoiseModel(noise, width, height, 615.0)
    frames = np.stack([model.apply(z, cos, 0.0)[0] - z for _ in range(40)])
    ratio = frames.std(axis=0) / _ahn_sigma_m(z.astype(float), theta)
    # per 40 x 40 block of pixels (one depth band and incidence band each)
    blocks = np.median(ratio.reshape(6, 40, 8, 40), axis=(1, 3))
    assert np.all(np.abs(blocks - 1.0) < 0.1), blocks
    assert abs((frames / _ahn_sigma_m(z.astype(float), theta)).mean()) < 0.02
    # beyond sigma_max_incidence_deg the incidence term is held, not grown to infinity
    steep = np.full((height, width), math.cos(math.radians(85.0)), dtype=np.float32)
    held = np.cos(np.radians(noise.sigma_max_incidence_deg)) * np.ones_like(steep)
    np.testing.assert_allclose(model.sigma(z, steep), model.sigma(z, held), rtol=1e-5)


def _plane_noise(noise: NoiseConfig, distance: float = 0.5) -> np.ndarray:
    """A head-on plane's depth error over the model's sigma at each pixel (the incidence
    grows to 35 deg at the image corners)."""
    T = transform(R_DOWN, [0.5, 0.0, distance])
    camera = _camera(_plane_scene(), noise)
    frame = camera.render_at(T)
    clean = _camera(_plane_scene()).render_at(T)
    err = (frame.depth.astype(float) - clean.depth.astype(float)) * 1e-3
    v, u = np.mgrid[0:480, 0:640]
    K = camera.K
    theta = np.arctan(np.hypot((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]))
    return err / _ahn_sigma_m(np.full(err.shape, distance), theta)


def _voxel_means(normalised: np.ndarray, n: int) -> np.ndarray:
    h, w = normalised.shape[0] // n * n, normalised.shape[1] // n * n
    return normalised[:h, :w].reshape(h // n, n, w // n, n).mean(axis=(1, 3))


def test_depth_noise_is_correlated_and_survives_a_voxel_mean():
    quiet = dict(edge_dropout=False, grazing_dropout=False, speckle_fraction=0.0,
                 quantise_mm=0.0, seed=2)
    err = _plane_noise(NoiseConfig(**quiet))
    assert err.std() == pytest.approx(1.0, abs=0.1)
    # neighbours err together: exp(-1 / (4 L^2)) = 0.94 at the default L = 2 px
    rho = np.corrcoef(err[:, :-1].ravel(), err[:, 1:].ravel())[0, 1]
    assert rho > 0.8
    # a 1 cm voxel at 0.5 m is 12 x 12 pixels: its mean keeps far more than sigma / 12
    assert _voxel_means(err, 12).std() > 4 / 12
    # white noise (correlation_px 0) does average away: the contrast the model adds
    white = _plane_noise(NoiseConfig(**quiet, correlation_px=0.0))
    assert white.std() == pytest.approx(1.0, abs=0.1)
    assert abs(np.corrcoef(white[:, :-1].ravel(), white[:, 1:].ravel())[0, 1]) < 0.05
    assert _voxel_means(white, 12).std() < 1.5 / 12


def test_flying_pixels_lie_between_the_sides_of_a_step_and_only_on_it():
    height, width = 120, 160
    depth = np.full((height, width), 0.4, dtype=np.float32)
    depth[:, 80:] = 0.6  # a step from 0.4 to 0.6 m between columns 79 and 80
    depth[:10] = 0.0  # and a silhouette against no return along row 10
    for edge_dropout in (True, False):
        noise = NoiseConfig(depth_noise=False, grazing_dropout=False, speckle_fraction=0.0,
                            flying_fraction=0.5, edge_dropout=edge_dropout, seed=4)
        out, report = NoiseModel(noise, width, height, 615.0).apply(depth, None, 0.0)
        flying = (out > 0) & (np.abs(out - 0.4) > 1e-6) & (np.abs(out - 0.6) > 1e-6)
        assert np.all((out[flying] > 0.4 + 1e-3) & (out[flying] < 0.6 - 1e-3))
        rows, cols = np.nonzero(flying)
        assert set(cols) <= {79, 80} and rows.min() >= 10
        step = 2 * (height - 10)  # the pixels either side of the step
        assert report.flying == flying.sum()
        assert 0.35 * step < flying.sum() < 0.65 * step
        others = np.zeros_like(flying)
        others[10:, 79:81] = True
        others &= ~flying
        if edge_dropout:
            assert np.all(out[others] == 0) and np.all(out[10, :79] == 0)
        else:
            np.testing.assert_allclose(out[others], depth[others], atol=1e-3)
    # off: no flying pixels
    noise = NoiseConfig(depth_noise=False, grazing_dropout=False, speckle_fraction=0.0,
                        flying_fraction=0.0)
    out, report = NoiseModel(noise, width, height, 615.0).apply(depth, None, 0.0)
    assert report.flying == 0 and set(np.unique(out)) <= {0.0, np.float32(0.4), np.float32(0.6)}


def test_the_default_sensor_has_flying_pixels_at_the_scene_edges():
    scene = load_scene("default")
    q = np.array(Config().start_poses["down_med"].joints)
    camera = _camera(scene, Config().camera.noise)
    camera.render(q)
    assert camera.stats.noise.flying > 0.3 * camera.stats.noise.edge > 100


def test_strobe_drops_its_fraction_while_lit_and_nothing_while_dark():
    noise = NoiseConfig(strobe=True, strobe_drop_fraction=0.3, strobe_lit_fraction=0.5,
                        depth_noise=False, edge_dropout=False, grazing_dropout=False,
                        speckle_fraction=0.0)
    camera = _camera(_plane_scene(), noise)
    T = transform(R_DOWN, [0.5, 0.0, 0.6])
    lit_frame = camera.render_at(T, stamp=0.05 / 3.0)  # early in a 3 Hz period: lit
    report = camera.stats.noise
    assert report.strobe_lit and report.strobe_pixels == pytest.approx(0.5 * 640 * 480, rel=0.01)
    lit = camera.noise.lit
    dropped = (lit_frame.depth[lit] == 0).mean()
    assert dropped == pytest.approx(0.3, abs=0.01)
    assert np.all(lit_frame.depth[~lit] > 0)
    dark_frame = camera.render_at(T, stamp=0.75 / 3.0)  # late in the period: dark
    assert not camera.stats.noise.strobe_lit
    assert np.all(dark_frame.depth > 0)
    assert lit_frame.color[lit].mean() > dark_frame.color[lit].mean() + 30


def test_strobe_phase_over_consecutive_frames_at_30fps():
    states = [strobe_lit(100.0 + k / 30.0, 3.0, 0.5) for k in range(30)]
    assert sum(states) == 15  # 50 % duty over one second
    changes = sum(a != b for a, b in zip(states, states[1:]))
    assert 5 <= changes <= 6  # 3 Hz: on/off every 5 frames


def test_speckle_grazing_and_edge_dropouts():
    scene = load_scene("default")
    q = np.array(Config().start_poses["down_med"].joints)
    base = NoiseConfig(depth_noise=False, edge_dropout=False, grazing_dropout=False,
                       speckle_fraction=0.0, flying_fraction=0.0)
    clean = _camera(scene, base).render(q)
    speckled = _camera(scene, replace(base, speckle_fraction=0.02)).render(q)
    lost = (clean.depth > 0) & (speckled.depth == 0)
    assert lost.mean() / (clean.depth > 0).mean() == pytest.approx(0.02, rel=0.1)
    edges = _camera(scene, replace(base, edge_dropout=True)).render(q)
    jumps = discontinuities(clean.depth.astype(np.float32) / 1000.0, 0.03)
    assert jumps.sum() > 500 and np.all(edges.depth[jumps] == 0)
    # a plane seen at 85 degrees from its normal returns nothing with the grazing cut at 80
    plane = _plane_scene()
    steep = transform(R_DOWN @ np.array([[1, 0, 0], [0, math.cos(1.35), -math.sin(1.35)],
                                         [0, math.sin(1.35), math.cos(1.35)]]), [0.5, 0, 0.05])
    graze = _camera(plane, replace(base, grazing_dropout=True)).render_at(steep)
    keep = _camera(plane, base).render_at(steep)
    assert (keep.depth > 0).sum() > 1000 and (graze.depth > 0).sum() < 0.5 * (keep.depth > 0).sum()


def test_noise_is_seeded():
    scene = load_scene("default")
    q = np.array(Config().start_poses["down_med"].joints)
    a = _camera(scene, NoiseConfig(seed=7)).render(q, stamp=1.0)
    b = _camera(scene, NoiseConfig(seed=7)).render(q, stamp=1.0)
    c = _camera(scene, NoiseConfig(seed=8)).render(q, stamp=1.0)
    assert np.array_equal(a.depth, b.depth) and not np.array_equal(a.depth, c.depth)


def test_a_still_arm_reuses_its_render_and_draws_fresh_noise():
    scene = load_scene("default")
    q = np.array(Config().start_poses["down_med"].joints)
    camera = _camera(scene, NoiseConfig(seed=3), occlude_robot=True)
    first = camera.render(q, stamp=1.0)
    assert not camera.stats.reused and camera.stats.cast_ms > 0
    again = camera.render(q, stamp=1.0 + 1 / 30)
    assert camera.stats.reused and camera.stats.cast_ms == 0
    both = (first.depth > 0) & (again.depth > 0)
    assert both.sum() > 100000 and (first.depth[both] != again.depth[both]).mean() > 0.3
    assert not np.shares_memory(first.color, again.color)
    expected = again.color.copy()
    again.color[:] = 0  # a reader's change to its frame does not reach the next
    assert np.array_equal(camera.render(q, stamp=1.1).color, expected)
    moved = q + [0, 0, 0, 0, 0, 0, 1e-6]
    camera.render(moved, stamp=1.2)
    assert not camera.stats.reused
    camera.noise = camera.noise  # a new noise model is rendered anew
    camera.render(moved, stamp=1.3)
    assert not camera.stats.reused


def test_a_reused_render_gives_the_frames_a_fresh_render_gives_with_the_same_noise():
    # strobe lit and dark, noise on: camera b renders every frame anew
    noise = NoiseConfig(seed=5, strobe=True)
    scene = load_scene("default")
    q = np.array(Config().start_poses["down_med"].joints)
    a, b = _camera(scene, noise, occlude_robot=True), _camera(scene, noise, occlude_robot=True)
    lit = [a.noise.is_lit(stamp) for stamp in (0.0, 0.05, 0.2, 0.25)]
    assert True in lit and False in lit
    for k, stamp in enumerate((0.0, 0.05, 0.2, 0.25)):
        kept = a.render(q, seq=k, stamp=stamp)
        assert a.stats.reused == (k > 0)
        b._clean = None
        fresh = b.render(q, seq=k, stamp=stamp)
        assert not b.stats.reused
        assert np.array_equal(kept.depth, fresh.depth) and np.array_equal(kept.color,
                                                                           fresh.color)


def test_pose_by_forward_kinematics_and_robot_occlusion():
    scene = load_scene("default")
    config = Config()
    q = np.array(config.start_poses["down_med"].joints)
    # the thesis' wider camera sees the hand; the D435's 42 deg vertical view does not
    with_robot = _camera(scene, occlude_robot=True, model="thesis")
    frame = with_robot.render(q)
    np.testing.assert_allclose(frame.T_world_camera, PandaModel().fk(q, CAMERA_FRAME), atol=1e-9)
    np.testing.assert_allclose(frame.T_world_camera[:3, 3], [0.365, 0.033, 0.62], atol=0.01)
    without = _camera(scene, model="thesis").render(q)
    # the hand sits in the lower image rows, closer than the D435's minimum range
    hidden = (without.depth > 0) & (frame.depth == 0)
    assert hidden[400:].sum() > 1000 and hidden[:200].sum() == 0
    assert with_robot.info().K.tolist() == frame.K.tolist()
    d435 = _camera(scene, occlude_robot=True)
    assert np.array_equal(d435.render(q).depth, _camera(scene).render(q).depth)
    # the aerofoil is fully in view: its silhouette does not touch the image border
    pts = _deproject(without)
    on_object = (pts[:, 2] > 0.108) & (np.abs(pts[:, 1]) < 0.21)
    assert on_object.sum() > 50000


def test_a_link_nearer_than_depth_min_occludes_with_no_return():
    # wrist bent so that the camera looks back at the arm: links 0..2 in view at 0.28 to
    # 0.46 m, the scene behind them farther
    scene = load_scene("default")
    q = np.array(Config().start_poses["down_med"].joints) + [0, 0, 0, 0, 0, -0.8, 0]
    near = _camera(scene, occlude_robot=True, depth_min_m=0.0).render(q)
    T = near.T_world_camera
    behind = _camera(scene, occlude_robot=True, depth_min_m=0.0).render_at(T)  # no links
    link = (near.depth != behind.depth) & (near.depth > 0) & (near.depth < 500)
    link &= behind.depth > 500  # where the scene would show through
    assert link.sum() > 20000
    # with depth_min beyond the links, they give no return instead of showing the scene
    camera = _camera(scene, occlude_robot=True, depth_min_m=0.5)
    frame = camera.render(q)
    assert np.all(frame.depth[link] == 0)
    assert {"panda_link0", "panda_link1", "panda_link2"} <= set(camera.stats.links_cast)


def test_render_cli_writes_depth_color_and_metadata(tmp_path):
    from PIL import Image

    from services.camera.cli import main

    assert main(["render", "--scene", "default", "--out", str(tmp_path), "--frames", "2",
                 "--noise", "off"]) == 0
    depth = np.array(Image.open(tmp_path / "depth_0001.png"))
    color = np.array(Image.open(tmp_path / "color_0000.png"))
    meta = json.loads((tmp_path / "frame_0000.json").read_text())
    assert depth.dtype == np.uint16 and depth.shape == (480, 640) and depth.max() > 400
    assert color.shape == (480, 640, 3)
    assert meta["width"] == 640 and meta["depth_scale"] == 0.001
    assert np.array(meta["T_world_camera"]).shape == (4, 4) and len(meta["K"]) == 3
    assert main(["render", "--scene", "nonesuch", "--out", str(tmp_path)]) == 2
    assert main(["render", "--out", str(tmp_path), "--start-pose", "upside_down"]) == 2
