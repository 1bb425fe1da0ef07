"""The motion service on a real Zenoh bus: IK query, execution, joint-state stream, commands."""

from __future__ import annotations

import json
import threading
import time
import uuid

import numpy as np
import pytest

from common import messages as m
from common.config import load_config
from common.geometry import matrix_to_pose7, pose7_to_matrix
from common.robot import tcp_camera
from services.motion.cli import ik_main
from services.motion.executor import SETTLE_TAIL_S, SimulatedArm
from services.motion.fixtures import wave_sheet_path
from services.motion.service import MotionService
from services.motion.trajectory import Limits, move_trajectory
from tests.conftest import bus_overrides, start_service, stop_service, wait_until

FAR_POSE = [1.5, 0.0, 0.333, 1.0, 0.0, 0.0, 0.0]


class Inbox:
    """Messages received on a real subscription, with their arrival times."""

    def __init__(self) -> None:
        self.items: list[tuple[float, m.Message]] = []
        self._lock = threading.Lock()

    def __call__(self, msg: m.Message) -> None:
        with self._lock:
            self.items.append((time.monotonic(), msg))

    def messages(self) -> list:
        with self._lock:
            return [msg for _, msg in self.items]

    def find(self, request_id: str) -> list:
        return [x for x in self.messages() if getattr(x, "request_id", None) == request_id]


def motion_config(port: int, *extra: str):
    return load_config(overrides=bus_overrides(port) + list(extra), env={})


def make_targets(poses: np.ndarray) -> m.InspectionTargets:
    T_cam = pose7_to_matrix(poses)
    tcp = matrix_to_pose7(T_cam @ np.linalg.inv(tcp_camera()))
    n = len(poses)
    return m.InspectionTargets(request_id=uuid.uuid4().hex, camera_poses=poses, tcp_poses=tcp,
                               surface_points=poses[:, :3] - 0.25 * T_cam[:, :3, 2],
                               normals=-T_cam[:, :3, 2], profile_ids=np.zeros(n, np.int32))


@pytest.fixture
def service(router, make_bus, port):
    """An in-process motion service (no scene obstacles) and a client bus."""
    made = []

    def _start(*extra: str):
        cfg = motion_config(port, *extra)
        svc = MotionService(make_bus("motion", cfg), cfg, scene="")
        svc.start()
        made.append(svc)
        client = make_bus("client", cfg)
        inbox = Inbox()
        client.subscribe(client.keys.motion_result, m.MotionResult, inbox)
        client.subscribe(client.keys.motion_plan, m.MotionPlan, inbox)
        client.subscribe(client.keys.error, m.ErrorReport, inbox)
        states = Inbox()
        client.subscribe(client.keys.joint_state, m.JointState, states, stream=True,
                         queue_size=256)
        cmd = client.publisher(client.keys.motion_command, m.MotionCommand)
        assert wait_until(lambda: len(states.messages()) >= 2, 5.0), "no joint state stream"
        assert wait_until(lambda: cmd.has_subscribers, 5.0)
        return svc, client, cmd, inbox, states

    yield _start
    for svc in made:
        svc.stop()


def command(pub, **kwargs) -> str:
    request_id = uuid.uuid4().hex
    pub.put(m.MotionCommand(request_id=request_id, **kwargs))
    return request_id


def result_of(inbox: Inbox, request_id: str, timeout: float = 20.0) -> m.MotionResult:
    assert wait_until(lambda: any(isinstance(x, m.MotionResult) for x in inbox.find(request_id)),
                      timeout), f"no MotionResult for {request_id}"
    return next(x for x in inbox.find(request_id) if isinstance(x, m.MotionResult))


def test_joint_state_stream_is_100_hz_while_moving_and_reaches_the_start_pose(service) -> None:
    svc, client, cmd, inbox, states = service()
    time.sleep(1.0)
    idle = [t for t, s in states.items if not s.moving]
    idle_rate = (len(idle) - 1) / (idle[-1] - idle[0])
    assert 8.0 <= idle_rate <= 12.0
    goal = np.array(svc.config.start_poses["down_high"].joints)
    rid = command(cmd, command="move_to", start_pose="down_high")
    result = result_of(inbox, rid)
    assert result.status == "completed", result.reason
    moving = np.array([t for t, s in states.items if s.moving])
    assert result.duration_s > 1.0 and len(moving) > 100
    rate = (len(moving) - 1) / (moving[-1] - moving[0])
    assert 90.0 <= rate <= 110.0, f"{rate:.1f} Hz"
    seqs = [s.seq for _, s in states.items]
    assert seqs == sorted(seqs)
    assert wait_until(lambda: not states.messages()[-1].moving, 2.0)
    np.testing.assert_allclose(states.messages()[-1].position, goal, atol=1e-9)


def test_the_simulated_arm_streams_at_the_moving_rate_while_it_comes_to_rest() -> None:
    # a settle check needs the rest positions at the moving rate, not the idle one
    config = load_config(env={})
    limits = Limits.scaled(config.motion.velocity_scale, config.motion.acceleration_scale)
    states: list[tuple[float, bool]] = []
    q0 = np.array(config.start_poses[config.session.start_pose].joints)
    arm = SimulatedArm(q0, publish=lambda js: states.append((time.monotonic(), js.moving)))
    try:
        assert arm.follow(move_trajectory(q0, q0 + 0.05, limits)).status == "completed"
        time.sleep(SETTLE_TAIL_S + 0.6)
        began = next(k for k, (_, moving) in enumerate(states) if moving)
        done = next(t for t, moving in states[began:] if not moving)
        tail = [t for t, _ in states if done <= t < done + SETTLE_TAIL_S - 0.05]
        idle = [t for t, _ in states if t > done + SETTLE_TAIL_S + 0.05]
        assert len(tail) >= 0.5 * (SETTLE_TAIL_S - 0.05) * arm.rate_hz, len(tail)
        assert 3 <= len(idle) <= 0.55 * arm.idle_hz + 1, len(idle)
    finally:
        arm.close()


def test_every_named_start_pose_is_reached() -> None:
    config = load_config(env={})
    limits = Limits.scaled(config.motion.velocity_scale, config.motion.acceleration_scale)
    arm = SimulatedArm(np.array(config.start_poses[config.session.start_pose].joints),
                       sim_speed=100.0)
    try:
        for name, pose in config.start_poses.items():
            goal = np.array(pose.joints)
            outcome = arm.follow(move_trajectory(arm.state().q, goal, limits))
            assert outcome.status == "completed", name
            np.testing.assert_allclose(arm.state().q, goal, atol=1e-12, err_msg=name)
    finally:
        arm.close()


def test_ik_query_plans_and_execute_skips_the_unreachable_target(service) -> None:
    svc, client, cmd, inbox, states = service("motion.sim_speed=20.0",
                                              "pipeline.tgt_motion_delay=0.1")
    poses = np.vstack([wave_sheet_path(12)[:5], [FAR_POSE], wave_sheet_path(12)[5:]])
    targets = make_targets(poses)
    [plan] = client.query(client.keys.ik_query, targets, m.MotionPlan, timeout=20.0)
    assert plan.request_id == targets.request_id and plan.frame == "camera"
    assert plan.reachable.tolist() == [True] * 5 + [False] + [True] * 7
    assert "out of reach" in plan.reasons[5] and plan.reasons[0] == ""
    assert len(plan.target_times) == 12 and plan.cycle_time_s > 12 * 0.1
    reached = plan.q[plan.reachable]
    assert plan.max_joint_jump_rad == pytest.approx(np.abs(np.diff(reached, axis=0)).max())
    assert len(plan.times) == len(plan.trajectory) > 10
    assert wait_until(lambda: any(isinstance(x, m.MotionPlan) for x in inbox.find(plan.request_id)))
    before = len(states.messages())
    rid = command(cmd, command="execute", plan_request_id=plan.request_id)
    result = result_of(inbox, rid)
    assert result.status == "completed", result.reason
    assert (result.executed_targets, result.total_targets) == (12, 13)
    assert "skipped 1 of 13" in result.reason and "#5" in result.reason
    wait_until(lambda: not states.messages()[-1].moving, 2.0)
    np.testing.assert_allclose(svc.arm.state().q, plan.q[-1], atol=1e-9)
    # No joint state of the execution left the joint box of the reachable solutions.
    visited = np.array([s.position for s in states.messages()[before:]])
    lo = np.minimum(plan.q[plan.reachable].min(0), plan.trajectory[0])
    hi = np.maximum(plan.q[plan.reachable].max(0), plan.trajectory[0])
    assert ((visited >= lo - 1e-9) & (visited <= hi + 1e-9)).all()


def test_abort_policy_refuses_to_move(service) -> None:
    svc, client, cmd, inbox, states = service("motion.unreachable_policy=\"abort\"")
    targets = make_targets(np.vstack([wave_sheet_path(4), [FAR_POSE]]))
    [plan] = client.query(client.keys.ik_query, targets, m.MotionPlan, timeout=20.0)
    assert plan.policy == "abort" and len(plan.trajectory) == 0 and not plan.reachable[-1]
    q_before = svc.arm.state().q
    rid = command(cmd, command="execute", plan_request_id=plan.request_id)
    result = result_of(inbox, rid)
    assert result.status == "aborted" and result.executed_targets == 0
    assert "1 of 5 targets unreachable" in result.reason
    time.sleep(0.2)
    np.testing.assert_array_equal(svc.arm.state().q, q_before)
    assert not any(s.moving for s in states.messages())


def test_pause_resume_and_stop_on_the_bus(service) -> None:
    svc, client, cmd, inbox, states = service()
    rid = command(cmd, command="move_to", start_pose="front_med")  # a long move (~6 s)
    assert wait_until(lambda: svc.arm.state().moving, 3.0)
    time.sleep(0.3)
    assert result_of(inbox, command(cmd, command="pause")).status == "completed"
    time.sleep(1.0)  # braking takes < 0.3 s
    q_paused = svc.arm.state().q
    time.sleep(0.3)
    np.testing.assert_array_equal(svc.arm.state().q, q_paused)
    assert states.messages()[-1].moving  # paused, still on its trajectory
    assert result_of(inbox, command(cmd, command="resume")).status == "completed"
    assert wait_until(lambda: np.abs(svc.arm.state().q - q_paused).max() > 0.01, 2.0)
    assert result_of(inbox, command(cmd, command="stop")).status == "completed"
    move = result_of(inbox, rid)
    assert move.status == "stopped"
    goal = np.array(svc.config.start_poses["front_med"].joints)
    assert np.abs(svc.arm.state().q - goal).max() > 0.1
    again = result_of(inbox, command(cmd, command="resume"))
    assert again.status == "refused" and "not paused" in again.reason


def test_a_motion_command_sent_again_is_never_run_twice(service) -> None:
    svc, client, cmd, inbox, states = service()
    repeat = m.MotionCommand(request_id="again-1", command="move_to", start_pose="down_high")
    cmd.put(repeat)
    assert wait_until(lambda: svc.arm.state().moving, 3.0)
    cmd.put(repeat)  # while under way: ignored
    first = result_of(inbox, "again-1")
    assert first.status == "completed"
    moved = sum(1 for s in states.messages() if s.moving)
    cmd.put(repeat)  # after: the same result once more, and no motion
    assert wait_until(lambda: sum(isinstance(x, m.MotionResult)
                                  for x in inbox.find("again-1")) == 2, 5.0)
    time.sleep(0.3)
    results = [x for x in inbox.find("again-1") if isinstance(x, m.MotionResult)]
    assert results[1] == first and len(results) == 2
    assert sum(1 for s in states.messages() if s.moving) == moved


def test_bad_commands_are_answered_and_reported(service) -> None:
    svc, client, cmd, inbox, states = service()
    r = result_of(inbox, command(cmd, command="execute", plan_request_id="nope"))
    assert r.status == "refused" and "no plan for request 'nope'" in r.reason
    r = result_of(inbox, command(cmd, command="move_to", start_pose="upside_down"))
    assert r.status == "refused" and "unknown start pose" in r.reason and "down_med" in r.reason
    r = result_of(inbox, command(cmd, command="move_to", q=[0, 0, 0, 0.5, 0, 1.5, 0]))
    assert r.status == "refused" and "q[3]" in r.reason and "outside the limits" in r.reason
    raw = client.session.declare_publisher(client.keys.motion_command)
    raw.put(b"\x93not a command")
    assert wait_until(lambda: any(isinstance(x, m.ErrorReport) and x.service == "motion"
                                  for x in inbox.messages()), 5.0)
    r = result_of(inbox, command(cmd, command="move_to", start_pose="down_high"))
    assert r.status == "completed"  # still serving


def test_service_process_answers_the_ik_query_and_executes(router, make_bus, port) -> None:
    proc = start_service("motion", port, "--scene", "", "--set", "motion.sim_speed=20.0")
    try:
        client = make_bus("client")
        assert not client.wait_for_services(["motion"], timeout=60.0), stop_service(proc)
        inbox = Inbox()
        client.subscribe(client.keys.motion_result, m.MotionResult, inbox)
        cmd = client.publisher(client.keys.motion_command, m.MotionCommand)
        targets = make_targets(wave_sheet_path(8))
        [plan] = client.query(client.keys.ik_query, targets, m.MotionPlan, timeout=20.0)
        assert plan.reachable.all() and plan.position_error_mm.max() <= 1.0
        assert wait_until(lambda: cmd.has_subscribers, 5.0)
        result = result_of(inbox, command(cmd, command="execute",
                                          plan_request_id=plan.request_id))
        assert result.status == "completed" and result.executed_targets == 8
    finally:
        log = stop_service(proc)
    assert "ready" in log


def test_ik_cli_writes_per_pose_results_and_totals(tmp_path) -> None:
    poses = np.vstack([wave_sheet_path(6), [FAR_POSE]])
    src = tmp_path / "poses.json"
    src.write_text(json.dumps({"poses": poses.tolist()}))
    out = tmp_path / "ik.json"
    assert ik_main(["--poses", str(src), "--frame", "camera", "--free-roll",
                    "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["totals"]["poses"] == 7 and data["totals"]["reachable"] == 6
    assert data["totals"]["free_roll"] is True
    first, last = data["poses"][0], data["poses"][-1]
    assert set(first) >= {"reachable", "position_error_mm", "orientation_error_deg", "q",
                          "iterations", "reason"}
    assert first["reachable"] and len(first["q"]) == 7 and first["reason"] == ""
    assert not last["reachable"] and "out of reach" in last["reason"]
    np.save(tmp_path / "poses.npy", poses[:, :6])
    assert ik_main(["--poses", str(tmp_path / "poses.npy"), "--json", str(out)]) == 2
    assert ik_main(["--poses", str(tmp_path / "missing.json"), "--json", str(out)]) == 2


def test_a_move_through_an_obstacle_is_never_planned() -> None:
    """A post where the hand passes between two targets: the plan goes round it via
    retreat poses, every segment free; with a roof over the targets that blocks the
    retreats too, the second target is unreachable, with the reason."""
    import open3d as o3d

    from services.motion.collision import CollisionChecker, obstacles_from_meshes
    from services.motion.ik import IkSolver
    from services.motion.plan import plan_path

    config = load_config(env={})
    seed = np.array(config.start_poses["down_med"].joints)
    solver = IkSolver()
    path = wave_sheet_path(40)
    ends = solver.solve_path(path[[0, -1]], "camera", seed)
    assert ends.reachable.all()
    hand_mid = solver.model.fk(ends.q.mean(axis=0), "panda_hand")[:3, 3]
    box = o3d.geometry.TriangleMesh.create_box(0.06, 0.06, 0.06)
    box.translate(hand_mid - 0.03)
    checker = CollisionChecker(obstacles_from_meshes([box], prefix="post"))
    assert checker.reason(ends.q[0]) == "" and checker.reason(ends.q[1]) == ""
    assert "post0" in checker.segment_reason(ends.q[0], ends.q[1])
    solver.collision = checker
    limits = Limits.scaled(0.5, 0.5)
    planned = plan_path(solver, "r1", path[[0, -1]], ends.q[0], limits)
    assert planned.message.reachable.tolist() == [True, True]
    ids = planned.trajectory.target_indices.tolist()
    assert ids[0] == 0 and ids[-1] == 1 and set(ids[1:-1]) == {-1}
    waypoints = planned.trajectory.waypoints
    assert not any(checker.segment_reason(a, b) for a, b in zip(waypoints, waypoints[1:]))
    links = ("panda_link4", "panda_link5", "panda_link6", "panda_link7", "panda_hand")
    top = max(solver.model.fk(q, f)[2, 3] for q in ends.q for f in links)
    roof = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.02).translate(
        [hand_mid[0] - 0.5, hand_mid[1] - 0.5, top + 0.08])
    solver.collision = CollisionChecker(obstacles_from_meshes([box, roof], prefix="post"))
    assert solver.collision.reason(ends.q[0]) == "" and solver.collision.reason(ends.q[1]) == ""
    blocked = plan_path(solver, "r2", path[[0, -1]], ends.q[0], limits)
    assert blocked.message.reachable.tolist() == [True, False]
    assert blocked.message.reasons[1].startswith(
        "move from the previous target collides, also via retreat poses")
    assert blocked.trajectory.target_indices.tolist() == [0]
    aborted = plan_path(solver, "r3", path[[0, -1]], ends.q[0], limits, policy="abort")
    assert aborted.trajectory is None and len(aborted.message.trajectory) == 0


def test_a_tall_obstacle_is_cleared_by_the_farther_retreat() -> None:
    """A column 0.25 m tall where the hand passes between two targets: the move between
    the nearer retreat poses still hits it, the farther retreat passes over it."""
    from itertools import pairwise

    import open3d as o3d

    from services.motion import plan
    from services.motion.collision import CollisionChecker, obstacles_from_meshes
    from services.motion.ik import IkSolver

    seed = np.array(load_config(env={}).start_poses["down_med"].joints)
    solver = IkSolver()
    q0, q1 = solver.solve_path(wave_sheet_path(40)[[0, -1]], "camera", seed).q
    hand_mid = solver.model.fk((q0 + q1) / 2, "panda_hand")[:3, 3]
    column = o3d.geometry.TriangleMesh.create_box(0.04, 0.04, 0.27).translate(
        hand_mid - [0.02, 0.02, 0.02])
    checker = CollisionChecker(obstacles_from_meshes([column], prefix="column"))
    near = plan.RETREATS[0]
    for via in ([plan.retreat(solver, q0, *near)], [plan.retreat(solver, q1, *near)],
                [plan.retreat(solver, q0, *near), plan.retreat(solver, q1, *near)]):
        chain = [q0, *via, q1]
        assert any(checker.segment_reason(a, b) for a, b in pairwise(chain))
    waypoints, reason = plan.route(solver, checker, q0, q1)
    assert reason == "" and np.array_equal(waypoints[-1], q1)
    chain = [q0, *waypoints]
    assert not any(checker.segment_reason(a, b) for a, b in pairwise(chain))


def test_route_goes_around_an_obstacle_via_retreat_poses() -> None:
    import open3d as o3d

    from services.motion.collision import CollisionChecker, obstacles_from_meshes
    from services.motion.ik import IkSolver
    from services.motion.plan import route

    config = load_config(env={})
    seed = np.array(config.start_poses["down_med"].joints)
    solver = IkSolver()
    path = wave_sheet_path(40)
    ends = solver.solve_path(path[[0, -1]], "camera", seed)
    q0, q1 = ends.q
    assert route(solver, CollisionChecker([]), q0, q1)[0].tolist() == [q1.tolist()]
    # a small post where the hand passes half way: the direct move hits it
    hand_mid = solver.model.fk((q0 + q1) / 2, "panda_hand")[:3, 3]
    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.04, 0.04)
    box.translate(hand_mid - 0.02)
    checker = CollisionChecker(obstacles_from_meshes([box], prefix="post"))
    assert "post0" in checker.segment_reason(q0, q1)
    waypoints, reason = route(solver, checker, q0, q1)
    assert reason == "" and len(waypoints) > 1 and np.array_equal(waypoints[-1], q1)
    chain = [q0, *waypoints]
    assert not any(checker.segment_reason(a, b) for a, b in zip(chain, chain[1:]))
    # nothing gets round a goal inside the obstacle: the reason names it
    inside = CollisionChecker(obstacles_from_meshes(
        [o3d.geometry.TriangleMesh.create_box(2.0, 2.0, 0.9).translate([-1.0, -1.0, 0.0])],
        prefix="block"))
    waypoints, reason = route(solver, inside, q0, q1)
    assert len(waypoints) == 0 and "block0" in reason


def test_a_move_is_swept_so_a_thin_pin_cannot_slip_between_checks() -> None:
    import open3d as o3d
    import pinocchio as pin

    from services.motion.collision import CollisionChecker, aabb_corners, obstacles_from_meshes

    config = load_config(env={})
    q0 = np.array(config.start_poses["right_extended_med"].joints)
    q1 = q0 + np.array([0.6, -0.2, 0.1, 0.2, 0.0, 0.1, 0.3])
    clear = CollisionChecker([])

    def corners(q: np.ndarray) -> np.ndarray:
        """World corners of every moving body's bounding box at q."""
        full = clear._q.copy()
        full[clear._arm_index] = q
        pin.framesForwardKinematics(clear.model, clear.data, full)
        pin.updateGeometryPlacements(clear.model, clear.data, clear.geom, clear.geom_data)
        out = []
        for gid, obj in enumerate(clear.geom.geometryObjects):
            if obj.parentJoint == 0:
                continue
            local = aabb_corners(obj.geometry.aabb_local)
            placement = clear.geom_data.oMg[gid]
            out.append(local @ placement.rotation.T + placement.translation)
        return np.vstack(out)

    # The bound holds: no body corner moves farther than sweep_m on the move, or on a piece.
    path = [corners(q0 + f * (q1 - q0)) for f in np.linspace(0, 1, 201)]
    moved = np.linalg.norm(np.diff(path, axis=0), axis=2).sum(axis=0)
    assert moved.max() <= clear.sweep_m(q0, q1)
    assert clear.sweep_m(q0, q1) < 2.5 * moved.max()  # conservative, not wildly so

    # A 2 mm pin where the fingertip passes, 30 % along. With joint steps of 1 rad alone
    # nothing between the ends would be checked; the sweep finds it all the same.
    fingertip = clear.geom.getGeometryId("panda_leftfinger_2")
    corners(q0 + 0.3 * (q1 - q0))
    pin_mesh = o3d.geometry.TriangleMesh.create_box(0.002, 0.002, 0.01)
    pin_mesh.translate(clear.geom_data.oMg[fingertip].translation - [0.001, 0.001, 0.005])
    checker = CollisionChecker(obstacles_from_meshes([pin_mesh], prefix="pin"))
    assert checker.reason(q0) == "" and checker.reason(q1) == ""
    assert "pin0" in checker.segment_reason(q0, q1, step_rad=1.0)


def test_an_arm_resting_close_to_the_scene_can_move_away(tmp_path) -> None:
    from services.motion.collision import CollisionChecker, load_scene_obstacles

    config = load_config(env={})
    poses = {name: np.array(p.joints) for name, p in config.start_poses.items()}
    # the shipped bench's shape, 0.45 m out: the arm's front_low pose rests just above it
    scene = tmp_path / "bench.yaml"
    scene.write_text("objects:\n  - primitive: bench\n    name: bench\n"
                     "    size: [0.30, 0.45, 0.15]\n    seat_thickness: 0.025\n"
                     "    leg_width: 0.035\n    pose: [0.45, 0.0, 0.0, 0, 0, 0]\n")
    bench = CollisionChecker(load_scene_obstacles(str(scene)))
    clearance, _ = bench._clearance(poses["front_low"], 0.01)
    assert 0 < clearance < 0.01  # link 7 rests a few mm above the bench
    assert bench.reason(poses["front_low"]) == ""
    assert bench.segment_reason(poses["front_low"], poses["down_med"]) == ""
    # ... but not through it: the straight move to front_med goes through the bench
    assert "touches scene object 'bench'" in bench.segment_reason(poses["front_low"],
                                                                 poses["front_med"])


def test_targets_and_moves_share_one_clearance_floor() -> None:
    import open3d as o3d
    import pinocchio as pin

    from services.motion.collision import MIN_CLEARANCE_M, CollisionChecker, obstacles_from_meshes
    from services.motion.ik import IkSolver

    config = load_config(env={})
    q = np.array(config.start_poses["front_med"].joints)
    clear = CollisionChecker([])
    full = clear._q.copy()
    full[clear._arm_index] = q
    pin.framesForwardKinematics(clear.model, clear.data, full)
    pin.updateGeometryPlacements(clear.model, clear.data, clear.geom, clear.geom_data)
    pad = clear.geom.getGeometryId("panda_leftfinger_2")
    placement = clear.geom_data.oMg[pad]
    half = clear.geom.geometryObjects[pad].geometry.halfSide
    below = placement.rotation[:, int(np.argmax(np.abs(placement.rotation[2])))]
    below = below if below[2] < 0 else -below  # the pad's face that looks down
    k = int(np.argmax(np.abs(placement.rotation.T @ below)))
    away = q + np.array([0.0, 0.1, 0, 0, 0, 0, 0])  # the shoulder lifts the pad 36 mm
    tcp = IkSolver().model
    assert tcp.fk(away, "panda_hand_tcp")[2, 3] - tcp.fk(q, "panda_hand_tcp")[2, 3] > 0.03
    for gap, near in ((0.2 * MIN_CLEARANCE_M, True), (3 * MIN_CLEARANCE_M, False)):
        # a 1 mm cube `gap` under the pad's lower face (its centre 0.5 mm further down)
        centre = placement.translation + below * (half[k] + gap + 0.0005)
        cube = o3d.geometry.TriangleMesh.create_box(0.001, 0.001, 0.001)
        cube.translate(centre - 0.0005)
        checker = CollisionChecker(obstacles_from_meshes([cube], prefix="cube"))
        at_target, on_move = checker.reason(q), checker.segment_reason(q, away)
        if near:  # too close for a target, and so for the move that starts there
            assert "comes within 1.0 mm of scene object 'cube0'" in at_target
            assert "cube0" in on_move
        else:  # a valid target is a valid start: the arm can leave it
            assert at_target == "" and on_move == "", (at_target, on_move)


def test_a_client_asking_for_plans_in_a_loop_drops_its_own_not_another_clients(
        service, make_bus) -> None:
    from services.motion.service import PLANS_KEPT

    svc, client, cmd, inbox, states = service("motion.sim_speed=20.0")
    mine = make_targets(wave_sheet_path(12)[:3])
    [plan] = client.query(client.keys.ik_query, mine, m.MotionPlan, timeout=20.0)
    looping = make_bus("looping-client", svc.config)
    time.sleep(0.5)  # the new session's queries find the motion service
    for _ in range(PLANS_KEPT + 5):
        looping.query(looping.keys.ik_query, make_targets(wave_sheet_path(12)[:1]),
                      m.MotionPlan, timeout=20.0)
    rid = command(cmd, command="execute", plan_request_id=plan.request_id)
    result = result_of(inbox, rid)
    assert result.status == "completed", result.reason
    assert result.executed_targets == 3
