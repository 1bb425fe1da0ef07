"""Shots through the services on a real bus: the session moves the (simulated) arm
target by target, waits for it to settle, takes a frame from the camera service and
writes the inspection folder; a shot that fails is reported, retried once and counted."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import numpy as np
import pytest

from common import messages as m
from common.config import load_config
from common.geometry import matrix_to_pose7
from common.robot import CAMERA_FRAME, PandaModel
from common.scene import load_scene
from conftest import bus_overrides, wait_until
from services.camera.service import CameraService
from services.camera.sim import SimulatedCamera
from services.motion.service import MotionService
from services.session.controller import InspectionSession
from services.session.requests import Inbox

SMALL = ["camera.width=64", "camera.height=48", "motion.sim_speed=20"]


def targets_along_y(config, count: int, standoff: float) -> m.InspectionTargets:
    """`count` camera poses 4 cm apart along y from the start pose's camera, each looking
    at the point `standoff` ahead of it (the test needs no real surface there)."""
    T = PandaModel().fk(np.array(config.start_poses[config.session.start_pose].joints),
                        CAMERA_FRAME)
    poses = []
    for _ in range(count):
        T[1, 3] += 0.04
        poses.append(matrix_to_pose7(T))
    from test_motion import make_targets

    targets = make_targets(np.array(poses))
    return m.InspectionTargets(
        request_id=targets.request_id, camera_poses=targets.camera_poses,
        tcp_poses=targets.tcp_poses,
        surface_points=targets.camera_poses[:, :3] + standoff * (-targets.normals),
        normals=targets.normals, profile_ids=np.array([0] * (count - 1) + [1], np.int32))


def make_session(make_bus, config, name: str) -> InspectionSession:
    bus = make_bus(name, config)
    bus.track_alive()
    inbox = Inbox(bus)
    inbox.expect("shots")
    return InspectionSession(bus, config, inbox, "shots", lambda s: None, lambda *a: "yes",
                             threading.Event())


@pytest.fixture
def cell(make_bus, port, tmp_path):
    """An in-process motion service (no scene obstacles), optionally a simulated camera
    on the default scene at 64 x 48, and a session on the test's bus."""
    made = []

    def _start(camera: bool, *extra: str):
        config = load_config(overrides=bus_overrides(port) + SMALL + [
            f"shots.directory={json.dumps(str(tmp_path))}", *extra], env={})
        motion = MotionService(make_bus("motion", config), config, scene="")
        motion.start()
        made.append(motion)
        if camera:
            cam = CameraService(make_bus("camera", config), config,
                                SimulatedCamera(load_scene("default"), config.camera),
                                np.array(config.start_poses[config.session.start_pose].joints))
            cam.start()
            made.append(cam)
        session = make_session(make_bus, config, "session")
        client = make_bus("client", config)
        got: dict[str, list] = {"shots": [], "errors": [], "coverage": []}
        client.subscribe(client.keys.shot, m.Shot, got["shots"].append, queue_size=64)
        client.subscribe(client.keys.error, m.ErrorReport, got["errors"].append, queue_size=64)
        client.subscribe(client.keys.coverage, m.CoverageMap, got["coverage"].append)
        time.sleep(0.5)  # the buses see each other
        return config, motion, session, got

    yield _start
    for service in reversed(made):
        service.stop()


def test_a_shot_at_every_target_on_the_bus_and_in_the_folder(cell, tmp_path):
    # the test's views look at whatever lies ahead (the default scene's floor, about 0.5 m
    # off): a range window that takes it in; the frame timeout allows a loaded machine
    config, motion, session, got = cell(True, "inspection.range_window_m=0.5",
                                        "inspection.max_incidence_deg=60",
                                        "shots.frame_timeout_s=10")
    targets = targets_along_y(config, 3, 0.25)
    plan = motion.plan(targets).message
    assert plan.reachable.all()
    result = session.execute("shots-0", plan, interactive=False, targets=targets)
    assert result.status == "completed" and result.executed_targets == 3
    summary = session.summary
    assert summary["shots_taken"] == 3 and summary["shots_missed"] == 0
    assert wait_until(lambda: len(got["shots"]) == 3, 10)
    panda = PandaModel()
    for k, shot in enumerate(sorted(got["shots"], key=lambda s: s.target)):
        assert shot.target == k and shot.session_id == "shots" and shot.attempt == 1
        assert shot.profile_id == (1 if k == 2 else 0)
        assert (shot.width, shot.height) == (64, 48) and shot.depth.shape == (48, 64)
        # measured: the forward kinematics of the settled joints, within IK's tolerance
        # of the plan, which is the target's pose
        assert np.allclose(shot.T_world_camera, panda.fk(shot.q, CAMERA_FRAME), atol=1e-9)
        assert np.abs(shot.T_world_camera[:3, 3]
                      - shot.T_world_camera_planned[:3, 3]).max() < 1.5e-3
        assert shot.standoff_m == pytest.approx(0.25, abs=2e-3) and shot.incidence_deg < 1.0
        assert shot.mm_per_px == pytest.approx(1e3 * 0.25 / shot.K[0, 0], rel=0.02)
    shots_dir = tmp_path / session.inspection_name / "shots"
    assert summary["inspection_folder"] == str(shots_dir.parent)
    assert sorted(p.name for p in shots_dir.iterdir()) == sorted(
        [f"{k:04d}_{kind}.png" for k in range(3) for kind in ("color", "depth")]
        + ["index.json"])
    index = json.loads((shots_dir / "index.json").read_text())
    assert index["taken"] == 3 and index["missed"] == [] and index["session"] == "shots"
    assert [e["target"] for e in index["shots"]] == [0, 1, 2]

    # the object: what the first shot saw around its centre, back-projected; inspected
    first = min(got["shots"], key=lambda s: s.target)
    v, u = np.mgrid[21:27, 29:35]  # about 5 cm square at 64 x 48
    z = first.depth[v, u].astype(float) * first.depth_scale
    ok = z > 0
    local = np.column_stack([(u[ok] - first.K[0, 2]) * z[ok] / first.K[0, 0],
                             (v[ok] - first.K[1, 2]) * z[ok] / first.K[1, 1], z[ok]])
    T = first.T_world_camera
    points = local @ T[:3, :3].T + T[:3, 3]
    up = np.tile(-T[:3, 2], (len(points), 1))
    # and a piece 5 cm below the surface the shots see: hidden from them, a gap
    session._object_parts += [(points, up), (points + 0.05 * T[:3, 2], up)]
    session.map_coverage()
    assert wait_until(lambda: got["coverage"], 10)
    coverage = got["coverage"][0]
    assert coverage.shots == 3
    seen = coverage.inspected_by > 0
    hidden = coverage.points @ T[:3, 2] > points.mean(0) @ T[:3, 2] + 0.03
    assert hidden.any() and not seen[hidden].any() and seen[~hidden].mean() > 0.9
    assert not coverage.seen_through[hidden].any()
    assert len(coverage.gap_patches) >= 1
    assert session.summary["inspected_share"] == round(coverage.inspected_share, 3) > 0
    written = json.loads((shots_dir.parent / "coverage.json").read_text())
    assert written["inspected_share"] == coverage.inspected_share
    assert len(written["gaps"]) == len(coverage.gap_patches)
    assert written["criteria"]["max_incidence_deg"] == config.inspection.max_incidence_deg

    # --fill-gaps: a target looking at the gap from the standoff, its shot, a new map
    session.fill_gaps(offset=3)
    gaps = len(coverage.gap_patches)
    assert session.summary["gap_targets"] == gaps == session.summary["gap_targets_reachable"]
    assert wait_until(lambda: len(got["shots"]) == 3 + gaps and len(got["coverage"]) == 2, 10)
    for gap_shot in sorted(got["shots"], key=lambda s: s.target)[3:]:
        assert gap_shot.target >= 3 and gap_shot.profile_id == -1
        assert np.linalg.norm(gap_shot.T_world_camera[:3, 3] - gap_shot.surface_point) == \
            pytest.approx(config.pipeline.z_offset, abs=2e-3)
    assert got["coverage"][1].shots == 3 + gaps == session.summary["shots_taken"]
    # the hidden piece stays a gap: the surface above it hides it from every view
    assert not (got["coverage"][1].inspected_by[hidden] > 0).any()


def test_a_missed_shot_is_reported_retried_once_and_counted(cell, tmp_path):
    """No camera answers: each shot fails for want of a frame, is reported naming its
    target, taken once more, reported again and counted missed; the arm goes on."""
    config, motion, session, got = cell(False, "shots.frame_timeout_s=0.2")
    targets = targets_along_y(config, 2, 0.25)
    plan = motion.plan(targets).message
    result = session.execute("shots-0", plan, interactive=False, targets=targets)
    assert result.status == "completed" and result.executed_targets == 2
    assert session.summary["shots_taken"] == 0 and session.summary["shots_missed"] == 2
    assert wait_until(lambda: len(got["errors"]) >= 4, 10)
    shot_errors = [e for e in got["errors"] if e.key.endswith("session/shot")]
    assert len(shot_errors) == 4  # two attempts per target, no third
    for target in (0, 1):
        mine = [e for e in shot_errors if f"shot at target {target} " in e.reason]
        assert [("attempt 1 of 2" in e.reason, e.reason.endswith("retried")) for e in mine[:1]] \
            == [(True, True)]
        assert "attempt 2 of 2" in mine[1].reason and mine[1].reason.endswith("missed")
        assert "no frame of the settled arm within 0.2 s" in mine[1].reason
        assert all(e.service == "session" and e.request_id == f"shots-shot-{target}"
                   for e in mine)
    assert got["shots"] == []
    index = json.loads((tmp_path / session.inspection_name / "shots" / "index.json").read_text())
    assert index["taken"] == 0 and [e["target"] for e in index["missed"]] == [0, 1]
    assert all("no frame" in e["reason"] for e in index["missed"])
    # the command names the folder (the demo's --out): one plain name, never a path
    from services.session.requests import StepFailed

    for bad in ("../elsewhere", "a/b", "", "..", 3):
        with pytest.raises(StepFailed, match="not a plain folder name"):
            session.name_inspection({"inspection": bad})
    session.name_inspection({"inspection": "demo-1"})
    assert session.inspection_name == "demo-1"


def test_a_sweep_shoots_every_target_on_its_way_and_beats_stopping_at_each(cell, make_bus,
                                                                           tmp_path):
    """shots.execution sweep: the first profile's seven targets are one continuous motion,
    each shot the camera frame nearest its passing, posed by the joints at the frame's
    stamp; the profile of one target is a stop. The same plan executed with stops (a
    session on the same services) takes longer."""
    config, motion, session, got = cell(True, "shots.execution=sweep", "motion.sim_speed=1",
                                        "inspection.range_window_m=0.5",
                                        "inspection.max_incidence_deg=60",
                                        "shots.frame_timeout_s=10")
    targets = targets_along_y(config, 8, 0.25)
    planned = motion.plan(targets)
    plan = planned.message
    assert plan.reachable.all()
    # the plan's cycle is the sweep's: shorter than its stops
    assert plan.cycle_time_s < planned.trajectory.cycle_time_s
    t0 = time.perf_counter()
    result = session.execute("shots-sweep", plan, interactive=False, targets=targets)
    swept_s = time.perf_counter() - t0
    assert result.status == "completed" and result.executed_targets == 8
    summary = session.summary
    assert summary["shots_taken"] == 8 and summary["shots_missed"] == 0
    assert 0 < summary["max_blur_px"] <= config.shots.max_blur_px * 1.1
    assert wait_until(lambda: len(got["shots"]) == 8, 10)
    panda = PandaModel()
    for k, shot in enumerate(sorted(got["shots"], key=lambda s: s.target)):
        assert shot.target == k and shot.profile_id == (1 if k == 7 else 0)
        assert np.allclose(shot.T_world_camera, panda.fk(shot.q, CAMERA_FRAME), atol=1e-9)
        # within half a frame period of its passing: at 64 x 48 (fx about 46 px) the blur
        # cap lets the camera pass at up to 1 m/s, 17 ms of which are 1.7 cm
        assert np.abs(shot.T_world_camera[:3, 3]
                      - shot.T_world_camera_planned[:3, 3]).max() < 1.7e-2
    index = json.loads((tmp_path / session.inspection_name / "shots" / "index.json")
                       .read_text())
    assert index["taken"] == 8 and [e["target"] for e in index["shots"]] == list(range(8))
    assert all(0 <= e["blur_px"] <= config.shots.max_blur_px * 1.1 for e in index["shots"][:7])

    stops_config = dataclasses.replace(config, shots=dataclasses.replace(config.shots,
                                                                         execution="stops"))
    stops = make_session(make_bus, stops_config, "session-stops")
    time.sleep(0.5)  # the bus sees it
    t0 = time.perf_counter()
    result = stops.execute("shots-stops", plan, interactive=False, targets=targets)
    stopped_s = time.perf_counter() - t0
    assert result.status == "completed" and stops.summary["shots_taken"] == 8
    assert swept_s < stopped_s, (swept_s, stopped_s)


def test_a_sweep_the_motion_service_refuses_is_taken_as_stops(cell):
    """A sweep whose spline would collide (here the collision check's answer is given) is
    refused before the arm moves; the session reports it and takes its targets as stops,
    a shot at each, instead of failing the inspection."""
    config, motion, session, got = cell(True, "shots.execution=sweep",
                                        "inspection.range_window_m=0.5",
                                        "inspection.max_incidence_deg=60")
    motion.sweep_reason = lambda trajectory: "self-collision: panda_link2 touches panda_link6"
    targets = targets_along_y(config, 5, 0.25)
    plan = motion.plan(targets).message
    result = session.execute("shots-refused-sweep", plan, interactive=False, targets=targets)
    assert result.status == "completed" and result.executed_targets == 5
    summary = session.summary
    assert summary["shots_taken"] == 5 and summary["shots_missed"] == 0
    assert summary["sweeps_refused"] == 1
    assert wait_until(lambda: any("the sweep of targets 0..3 was refused" in e.reason
                                  and "panda_link6" in e.reason for e in got["errors"]), 5)
    assert wait_until(lambda: len(got["shots"]) == 5, 10)
    np.testing.assert_allclose(motion.arm.state().q, plan.q[-1], atol=1e-9)


def test_a_sweep_command_is_refused_unless_the_services_sweep(cell):
    config, motion, session, got = cell(False)
    plan = motion.plan(targets_along_y(config, 3, 0.25)).message
    command = m.MotionCommand(request_id="shots-refused", command="execute",
                              plan_request_id=plan.request_id, target=1, sweep_from=0)
    result = session.requests.call("execute", "motion", m.MotionResult, command.request_id,
                                   lambda: session._motion.put(command), resend=False,
                                   timeout=10)
    assert result.status == "refused" and result.reason == "a sweep needs shots.execution sweep"
