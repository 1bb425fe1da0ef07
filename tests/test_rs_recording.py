"""RealSense recordings: simulated frames written through pyrealsense2's software device
play back through the `bag` backend bit for bit, and an inspection from a recording
plans what the simulated camera's frames plan."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common import messages as m
from common.bus import Bus
from common.config import Config, load_config
from common.scene import load_scene
from conftest import ROOT, bus_overrides
from services.camera.realsense import RealSenseCamera, RealSenseError
from services.camera.rs_recording import write_recording
from services.camera.service import CameraService
from services.camera.sim import SimulatedCamera
from services.motion.service import MotionService
from services.profiler.service import ProfilerService
from services.sampler.service import SamplerService
from services.session.client import run_session
from services.session.service import SessionService
from services.targets.service import TargetsService

SMALL = ["camera.width=320", "camera.height=240"]


def _frames(config: Config, n: int) -> tuple[list[m.RgbdFrame], np.ndarray]:
    scene = load_scene("default")
    camera = SimulatedCamera(scene, config.camera)
    q = np.array(config.start_poses[scene.start_pose].joints)
    return [camera.render(q, seq=k, stamp=time.time() + k / 30) for k in range(n)], q


def test_a_recording_plays_back_every_frame_bit_for_bit(tmp_path: Path):
    config = load_config(overrides=SMALL, env={})  # noise on: every frame differs
    frames, q = _frames(config, 4)
    path = tmp_path / "default.db3"
    assert write_recording(path, frames, config.camera.fps) == 4
    camera = RealSenseCamera(config.camera, bag_file=path)
    try:
        assert camera.model_name == "surfpath simulated D435"
        played = [camera.render(q, seq=k) for k in range(6)]
    finally:
        camera.close()
    for frame in played:
        match = [k for k, f in enumerate(frames) if np.array_equal(f.depth, frame.depth)]
        assert len(match) == 1, "a played frame is none of the recorded ones"
        original = frames[match[0]]
        assert np.array_equal(frame.color, original.color)
        np.testing.assert_allclose(frame.K, original.K)
        assert frame.depth_scale == pytest.approx(original.depth_scale)  # float32 option
        np.testing.assert_allclose(frame.T_world_camera, original.T_world_camera)
    assert len({f.depth.tobytes() for f in played}) >= 3  # it plays on, not one frame


def test_a_short_recording_plays_on_in_a_loop(tmp_path: Path):
    # librealsense's own repeat left a two-frame recording stopped in about one run in ten
    config = load_config(overrides=SMALL, env={})
    frames, q = _frames(config, 2)
    path = tmp_path / "short.db3"
    write_recording(path, frames, config.camera.fps)
    camera = RealSenseCamera(config.camera, bag_file=path)
    try:
        played = [camera.render(q, seq=k) for k in range(24)]
    finally:
        camera.close()
    recorded = {f.depth.tobytes() for f in frames}
    assert {f.depth.tobytes() for f in played} == recorded


def test_a_recording_holds_one_format_and_a_known_suffix(tmp_path: Path):
    config = load_config(overrides=SMALL, env={})
    frames, _ = _frames(config, 1)
    with pytest.raises(RealSenseError, match=r"\.db3 or \.bag"):
        write_recording(tmp_path / "frames.mp4", frames, 30.0)
    with pytest.raises(RealSenseError, match="no frames"):
        write_recording(tmp_path / "none.db3", [], 30.0)
    bigger = load_config(env={})
    mixed = frames + _frames(bigger, 1)[0]
    with pytest.raises(RealSenseError, match="one recording holds one format"):
        write_recording(tmp_path / "mixed.db3", mixed, 30.0)
    out = subprocess.run([sys.executable, "-m", "common.cli", "camera", "record", "--out",
                          str(tmp_path / "missing" / "x.db3"), "--frames", "1"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "does not exist" in out.stderr, out.stderr


def _targets_of_an_inspection(config: Config, backend) -> m.InspectionTargets:
    """The camera (on `backend`), sampler, profiler, targets, motion and session services
    in this process on the real bus; the targets of one planned inspection."""
    buses: list[Bus] = []

    def bus(name: str) -> Bus:
        buses.append(Bus(config, name))
        return buses[-1]

    start_q = np.array(config.start_poses[config.session.start_pose].joints)
    services = [CameraService(bus("camera"), config, backend, start_q),
                SamplerService(bus("sampler"), config), ProfilerService(bus("profiler"), config),
                TargetsService(bus("targets"), config), MotionService(bus("motion"), config),
                SessionService(bus("session"), config)]
    planned: list[m.InspectionTargets] = []
    try:
        for service in services:
            service.start()
            service.bus.announce()
        client = bus("inspect")
        client.subscribe(client.keys.targets, m.InspectionTargets, planned.append)
        assert not client.wait_for_services(
            ["camera", "sampler", "profiler", "targets", "motion", "session"], 20)
        time.sleep(0.3)
        status = run_session(client, "inspect", {"yes": True, "mode": "centre-x",
                                                 "execute": False}, timeout=60,
                             echo=lambda line: None)
        assert status.state == "done", status.message
    finally:
        for service in reversed(services):
            service.stop()
        for b in buses:
            b.close()
    assert len(planned) == 1
    return planned[0]


def test_an_inspection_from_a_recording_plans_the_simulated_camera_s_targets(
        port, router, tmp_path: Path):
    # the recording holds the start pose's frames only: no survey, whose views it lacks
    config = load_config(overrides=[*bus_overrides(port), *SMALL, "camera.noise.enabled=false",
                                    f'session.paths_directory="{tmp_path}"',
                                    "survey.enabled=false"], env={})
    frames, _ = _frames(config, 3)
    path = tmp_path / "default.db3"
    write_recording(path, frames, config.camera.fps)
    simulated = _targets_of_an_inspection(
        config, SimulatedCamera(load_scene("default"), config.camera))
    recorded = _targets_of_an_inspection(config, RealSenseCamera(config.camera, bag_file=path))
    assert len(recorded.surface_points) == len(simulated.surface_points) > 5
    # noise off, the same depth bit for bit: the same cloud, so the same targets
    np.testing.assert_allclose(recorded.surface_points, simulated.surface_points, atol=1e-9)
    np.testing.assert_allclose(recorded.camera_poses, simulated.camera_poses, atol=1e-9)


def test_a_live_frame_is_stamped_by_its_device_clock_only_on_the_host_clock():
    import pyrealsense2 as rs

    from services.camera.realsense import MAX_STAMP_OFFSET_S, device_stamp

    arrival = 1000.0
    taken_ms = (arrival - 0.04) * 1e3  # exposed 40 ms before it arrived
    for domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
        assert device_stamp(taken_ms, domain, arrival, rs) == pytest.approx(arrival - 0.04)
    # a hardware clock counts from the device's start, a stale clock is far off
    assert device_stamp(taken_ms, rs.timestamp_domain.hardware_clock, arrival, rs) == arrival
    far = (arrival - 2 * MAX_STAMP_OFFSET_S) * 1e3
    assert device_stamp(far, rs.timestamp_domain.global_time, arrival, rs) == arrival


def test_a_played_frame_is_posed_by_the_joints_at_its_stamp(tmp_path: Path):
    from common.robot import CAMERA_FRAME, PandaModel

    config = load_config(overrides=SMALL, env={})
    frames, q = _frames(config, 2)
    path = tmp_path / "default.db3"
    write_recording(path, frames, config.camera.fps)
    asked: list[float] = []

    def joints_at(stamp: float) -> np.ndarray:
        asked.append(stamp)
        return q + 0.1

    camera = RealSenseCamera(config.camera, bag_file=path)
    try:
        before = time.time()
        frame = camera.render(q, joints_at=joints_at)
    finally:
        camera.close()
    # a recording's timestamps are from when it was recorded: stamped on arrival
    assert asked == [frame.stamp] and before <= frame.stamp <= time.time()
    np.testing.assert_allclose(frame.T_world_camera, PandaModel().fk(q + 0.1, CAMERA_FRAME))


LENS = ["camera.sim_distortion_model=inverse_brown_conrady",
        "camera.sim_distortion=[0.12, -0.21, 0.0015, -0.0009, 0.08]"]


def test_a_recording_keeps_the_lens_distortion_of_its_frames(tmp_path: Path):
    config = load_config(overrides=[*SMALL, *LENS], env={})
    frames, q = _frames(config, 2)
    path = tmp_path / "lens.db3"
    write_recording(path, frames, config.camera.fps)
    camera = RealSenseCamera(config.camera, bag_file=path)
    try:
        frame = camera.render(q)
    finally:
        camera.close()
    assert frame.distortion_model == "inverse_brown_conrady"
    np.testing.assert_allclose(frame.distortion, frames[0].distortion, rtol=1e-6)  # float32


@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady"])
def test_pixels_deproject_and_project_as_librealsense_does(model: str):
    from common.camera import distort, undistort

    rs = pytest.importorskip("pyrealsense2")
    coeffs = np.array([0.12, -0.21, 0.0015, -0.0009, 0.08])
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 640, 480, 615, 612, 321, 238
    intr.model, intr.coeffs = getattr(rs.distortion, model), list(coeffs)
    pixels = np.random.default_rng(0).uniform([0, 0], [639, 479], (100, 2))
    rays = np.array([rs.rs2_deproject_pixel_to_point(intr, list(p), 1.0) for p in pixels])
    x, y = undistort((pixels[:, 0] - 321) / 615, (pixels[:, 1] - 238) / 612, model, coeffs)
    np.testing.assert_allclose(np.stack([x, y], 1), rays[:, :2], atol=1e-6)
    back = np.array([rs.rs2_project_point_to_pixel(intr, list(r)) for r in rays])
    u, v = distort(rays[:, 0], rays[:, 1], model, coeffs)
    np.testing.assert_allclose(np.stack([615 * u + 321, 612 * v + 238], 1), back, atol=1e-3)


def test_a_distorted_lens_gives_the_true_surface_only_when_its_distortion_is_applied():
    import open3d as o3d

    from services.sampler.stages import depth_to_points

    config = load_config(overrides=[*LENS, "camera.noise.enabled=false"], env={})
    scene = load_scene("sphere")
    camera = SimulatedCamera(scene, config.camera)
    # the sphere near the image's corner, where the lens bends rays the most
    T = camera.camera_pose(np.array(config.start_poses[scene.start_pose].joints))
    T[:3, 3] -= T[:3, :3] @ np.array([0.15, 0.10, 0.0])
    frame = camera.render_at(T)
    assert frame.distortion_model == "inverse_brown_conrady"
    surface = o3d.t.geometry.RaycastingScene()
    surface.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(scene.object_mesh()))

    def centre_error_mm(model: str, coeffs: np.ndarray | None) -> float:
        """How far the centre of a sphere fitted to the sphere's points lies from the true
        one: a lens ignored moves points sideways, along the surface as much as off it."""
        cloud = depth_to_points(frame.depth, frame.K, frame.depth_scale, frame.T_world_camera,
                                1.0, distortion_model=model, distortion=coeffs)
        d = surface.compute_distance(o3d.core.Tensor(cloud.points)).numpy()
        p = cloud.points[d < 0.03].astype(float)  # the sphere's, not the ground's
        # |p|^2 = 2 c . p + (r^2 - |c|^2): linear in c and the constant
        A = np.column_stack([2.0 * p, np.ones(len(p))])
        centre = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)[0][:3]
        return 1e3 * float(np.linalg.norm(centre - truth))

    truth = np.asarray(scene.object_mesh().get_axis_aligned_bounding_box().get_center())
    applied = centre_error_mm(frame.distortion_model, frame.distortion)
    ignored = centre_error_mm("none", None)
    assert applied < 1.0
    assert ignored > 1.5 and ignored > 3 * applied


def test_a_lens_surfpath_cannot_apply_is_refused_naming_it():
    from services.camera.realsense import lens_of

    rs = pytest.importorskip("pyrealsense2")
    intr = rs.intrinsics()
    intr.model, intr.coeffs = rs.distortion.ftheta, [0.1, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(RealSenseError, match="distortion model .*ftheta.* not one surfpath"):
        lens_of(intr, rs)
    intr.model = rs.distortion.inverse_brown_conrady
    model, coeffs = lens_of(intr, rs)
    assert model == "inverse_brown_conrady" and coeffs[0] == pytest.approx(0.1)
    frame = dict(camera_id="d", seq=0, width=2, height=2, K=np.eye(3),
                 depth=np.zeros((2, 2), np.uint16), depth_scale=1e-3,
                 color=np.zeros((2, 2, 3), np.uint8), T_world_camera=np.eye(4))
    with pytest.raises(m.MessageError, match="distortion.*'ftheta' is not one of"):
        m.RgbdFrame(**frame, distortion_model="ftheta")
    with pytest.raises(m.MessageError, match="needs 5 coefficients"):
        m.RgbdFrame(**frame, distortion_model="brown_conrady")
