"""The session service's "status" command: a client that lost statuses asks for the last."""

from __future__ import annotations

import time

from common import messages as m
from conftest import wait_until
from services.session.service import SessionService


def test_status_command_repeats_the_last_status_and_names_an_unknown_session(make_bus,
                                                                             router):
    session = SessionService(make_bus("session"), router)
    session.start()
    client = make_bus("client")
    statuses: list[m.SessionStatus] = []
    errors: list[m.ErrorReport] = []
    client.subscribe(client.keys.session_status, m.SessionStatus, statuses.append)
    client.subscribe(client.keys.error, m.ErrorReport, errors.append)
    commands = client.publisher(client.keys.session_command, m.SessionCommand)
    time.sleep(0.3)
    last = m.SessionStatus(request_id="r1", state="running", step="capture", message="m")
    session._status(m.SessionStatus(request_id="r1", state="running", step="start_pose"))
    session._status(last)
    assert wait_until(lambda: len(statuses) == 2, 5)
    commands.put(m.SessionCommand(request_id="r1", command="status"))
    assert wait_until(lambda: len(statuses) == 3, 5)
    assert statuses[-1] == last
    commands.put(m.SessionCommand(request_id="nope", command="status"))
    assert wait_until(lambda: any(e.request_id == "nope" for e in errors), 5)
    assert "no session 'nope' here" in next(e for e in errors if e.request_id == "nope").reason
    session.stop()


def test_an_execution_is_awaited_while_the_arm_moves_past_the_plan_s_time(make_bus, port):
    """The session's timeout follows the plan's cycle time; an arm slower than the plan
    (here: the session believes the simulated arm runs 100 times faster than it does)
    is waited for as long as it is seen moving, and the execution completes."""
    import threading

    import numpy as np
    from test_motion import make_targets

    from common.config import load_config
    from common.geometry import matrix_to_pose7
    from common.robot import CAMERA_FRAME, PandaModel
    from conftest import bus_overrides
    from services.motion.service import MotionService
    from services.session.controller import InspectionSession
    from services.session.requests import Inbox

    arm_config = load_config(overrides=bus_overrides(port), env={})
    motion = MotionService(make_bus("motion", arm_config), arm_config, scene="")
    motion.start()
    try:
        config = load_config(overrides=bus_overrides(port) + [
            "motion.sim_speed=100", "session.step_timeout_s=0.5"], env={})
        bus = make_bus("session", config)
        bus.track_alive()
        inbox = Inbox(bus)
        inbox.expect("slow-arm")  # the session service does this for each session it runs
        session = InspectionSession(bus, config, inbox, "slow-arm", lambda s: None,
                                    lambda *a: "yes", threading.Event())
        T = PandaModel().fk(np.array(config.start_poses["down_med"].joints), CAMERA_FRAME)
        poses = []
        for k in range(4):
            T[1, 3] += 0.08
            poses.append(matrix_to_pose7(T))
        plan = motion.plan(make_targets(np.array(poses))).message
        assert plan.reachable.all() and plan.cycle_time_s > 1.0
        time.sleep(0.5)  # the session's bus sees the motion service
        t0 = time.monotonic()
        result = session.execute("slow-arm", plan, interactive=False)
        took = time.monotonic() - t0
        assert result.status == "completed" and result.executed_targets == 4
        assert took > 0.5 + 1.5 * plan.cycle_time_s / 100  # past the plan-based timeout
        session.close()  # its shots' writer, as the session service closes it
    finally:
        motion.stop()


def test_the_demo_starts_where_the_scene_file_says_unless_the_config_names_a_pose(tmp_path):
    from common.config import load_config
    from services.session.demo import start_pose_for

    scene = tmp_path / "roll.yaml"  # the robot inside a roll: it must look at the wall
    scene.write_text("objects:\n  - primitive: suction_roll\n    inner_radius: 0.7\n"
                     "    length: 1.0\nground: false\nstart_pose: right_origin_med\n")
    assert start_pose_for(load_config(env={}), str(scene)) == "right_origin_med"
    assert start_pose_for(load_config(env={}), "car") == "down_high"
    chosen = load_config(overrides=["session.start_pose=front_med"], env={})
    assert start_pose_for(chosen, str(scene)) == "front_med"


def test_the_ik_step_waits_longer_for_a_plan_of_many_targets(make_bus, port):
    """A roll's wall or a long hull gives thousands of targets, whose check takes longer
    than a step's timeout: the IK step allows IK_S_PER_TARGET more per target. Here a
    motion service on the bus answers 40 targets after 1 s, past the 0.5 s step timeout."""
    import threading

    import numpy as np
    from test_motion import make_targets

    from common.config import load_config
    from common.geometry import matrix_to_pose7
    from common.robot import CAMERA_FRAME, PandaModel
    from conftest import bus_overrides
    from services.motion.service import MotionService
    from services.session.controller import IK_S_PER_TARGET, Inbox, InspectionSession

    config = load_config(overrides=bus_overrides(port) + ["session.step_timeout_s=0.5"],
                         env={})
    T = PandaModel().fk(np.array(config.start_poses["down_med"].joints), CAMERA_FRAME)
    poses = np.array([matrix_to_pose7(T)] * 40)
    poses[:, 1] += np.linspace(0.0, 0.08, 40)
    targets = make_targets(poses)
    assert 0.5 + IK_S_PER_TARGET * len(poses) > 1.5
    motion = MotionService(make_bus("motion", config), config, scene="")
    try:
        answer = motion.plan(targets).message  # the real plan, answered late
    finally:
        motion.stop()
    slow = make_bus("slow-motion", config)

    def late(request):
        time.sleep(1.0)
        return [answer]

    slow.queryable(slow.keys.ik_query, m.InspectionTargets, late)
    bus = make_bus("session", config)
    bus.track_alive()
    session = InspectionSession(bus, config, Inbox(bus), "many", lambda s: None,
                                lambda *a: "yes", threading.Event())
    time.sleep(0.5)  # the session's bus sees the queryable
    plan = session.check_ik(targets)
    assert plan.reachable.sum() == answer.reachable.sum() == 40
    assert session.summary["reachable"] == 40


def test_a_motion_sent_before_the_motion_service_is_up_runs_when_it_comes_up(make_bus, port):
    """`surfpath up` then at once `surfpath inspect`: the first process of a service that
    was not up when the request went out never held it, so it is sent again (not failed
    as a restart); a motion service that restarts during a motion still fails the step."""
    import threading

    from common.bus import Bus
    from common.config import load_config
    from conftest import bus_overrides
    from services.motion.service import MotionService
    from services.session.requests import Inbox, RequestClient, StepFailed

    config = load_config(overrides=bus_overrides(port), env={})
    bus = make_bus("session", config)
    bus.track_alive()
    inbox = Inbox(bus)
    inbox.expect("late")
    requests = RequestClient(bus, config, inbox, threading.Event(), lambda *a: None)
    motion_pub = bus.publisher(bus.keys.motion_command, m.MotionCommand)
    move = m.MotionCommand(request_id="late-move", command="move_to", start_pose="down_med")
    services: list[MotionService] = []

    def start_motion() -> None:  # as common.service starts one: announced once serving
        time.sleep(1.0)
        service = MotionService(Bus(config, "motion"), config, scene="")
        services.append(service)
        service.start()
        service.bus.announce()

    threading.Thread(target=start_motion, daemon=True).start()
    try:
        result = requests.call("start_pose", "motion", m.MotionResult, "late-move",
                               lambda: motion_pub.put(move), resend=False)
        assert result.status == "completed"

        def restart_motion() -> None:  # killed in the middle of its motion
            time.sleep(0.5)
            services[-1].stop()
            services[-1].bus.close()
            start_motion()

        away = m.MotionCommand(request_id="late-away", command="move_to",
                               start_pose="front_low")
        threading.Thread(target=restart_motion, daemon=True).start()
        try:  # the process stopping reports its motion stopped, or it is found restarted
            outcome = requests.call("start_pose", "motion", m.MotionResult, "late-away",
                                    lambda: motion_pub.put(away), resend=False).status
        except StepFailed as exc:
            outcome = str(exc)
        assert outcome == "stopped" or "restarted during the step" in outcome, outcome
        assert wait_until(lambda: len(services) == 2, 10)
        time.sleep(1.0)
        assert services[-1].admission.served == 0, "the new process was sent the motion"
    finally:
        for service in services:
            service.stop()
            service.bus.close()


def test_the_arm_is_settled_by_its_positions_not_a_stale_reported_velocity(make_bus):
    """franky-sim's FR3 reports joint 7 at 0.077 rad/s while it stands still: the settle
    check reads the speed off the positions over the last 50 ms, so that arm settles, and
    one whose positions move does not, whatever velocity it reports."""
    import numpy as np

    from services.session.requests import Inbox

    inbox = Inbox(make_bus("session"))
    arm = make_bus("motion").publisher(make_bus("motion-keys").keys.joint_state, m.JointState)
    names = [f"panda_joint{i}" for i in range(1, 8)]

    def publish(positions, velocity: float, stamps) -> None:
        for q, t in zip(positions, stamps):
            arm.put(m.JointState(stamp=t, seq=0, names=names, position=q,
                                 velocity=np.full(7, velocity), moving=False))
            time.sleep(0.01)

    assert wait_until(lambda: arm.has_subscribers, 5.0)
    now = time.time()
    still = [np.zeros(7)] * 15
    publish(still, 0.077, now + 0.01 * np.arange(15))
    state, why = inbox.settled(0.01, 1.0)
    assert state is not None, why
    moving = [np.full(7, 0.001 * k) for k in range(15)]  # 0.1 rad/s, reported as 0
    publish(moving, 0.0, now + 1.0 + 0.01 * np.arange(15))
    state, why = inbox.settled(0.01, 0.2)
    assert state is None and "0.100 rad/s over its positions" in why, why


def test_a_lost_session_command_is_sent_again_and_runs_once(make_bus, router, tmp_path):
    """A client that hears nothing of its session sends the command again (the first may
    have been lost to a router restart); the session service runs a command it has seen
    once, answering a repeat with its last status."""
    from services.session.client import run_session

    session = SessionService(make_bus("session"), router)
    session.start()
    runs: list[str] = []
    run = session._run
    session._run = lambda cmd: (runs.append(cmd.request_id), run(cmd))
    client = make_bus("client")
    publisher = client.publisher
    dropped: list[m.Message] = []

    def lossy_publisher(key: str, cls: type[m.Message], **kwargs):
        pub = publisher(key, cls, **kwargs)
        if key == client.keys.session_command:
            put = pub.put
            pub.put = lambda msg: dropped.append(msg) if not dropped else put(msg)
        return pub

    client.publisher = lossy_publisher
    missing = tmp_path / "missing.npz"
    args = {"path": str(missing), "yes": True}
    final = run_session(client, "replay", args, timeout=30, echo=lambda s: None)
    assert [d.command for d in dropped] == ["replay"]  # the first command never went out
    assert final.state == "failed" and "missing.npz" in final.message
    assert runs == [final.request_id]
    statuses: list[m.SessionStatus] = []
    client.subscribe(client.keys.session_status, m.SessionStatus, statuses.append)
    time.sleep(0.3)
    publisher(client.keys.session_command, m.SessionCommand).put(
        m.SessionCommand(request_id=final.request_id, command="replay", args=args))
    assert wait_until(lambda: final in statuses, 5)
    assert runs == [final.request_id]  # answered, not run again
    session.stop()
