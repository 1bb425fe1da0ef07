"""The franky backend against franky-sim: a MuJoCo FR3 serving libfranka's network protocol.

franky-sim is the vendor software a user starts in place of a robot
(`franky-sim --hostname ADDRESS -s mujoco`); franky talks to it exactly as to an arm. Its
ports are fixed, so each test gives it an address of its own on the loopback network.
Skipped only where franky is not installed (the `franka` extra).
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT

pytestmark = pytest.mark.slow

SIM_READY_S = 60.0


def _start_sim(address: str, log: Path) -> subprocess.Popen:
    # The simulator must answer libfranka every millisecond, or the client stops ("UDP
    # receive: Timeout"): on a busy machine it runs ahead of the rest where allowed (nice
    # runs it anyway where not).
    with open(log, "w") as out:
        sim = subprocess.Popen(["nice", "-n", "-10", str(Path(sys.executable).with_name(
            "franky-sim")), "--hostname", address, "-s", "mujoco"], stdout=out,
            stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + SIM_READY_S
    while time.monotonic() < deadline and sim.poll() is None:
        if "Connect to the server" in log.read_text():
            return sim
        time.sleep(0.2)
    _kill(sim)
    raise RuntimeError(f"franky-sim did not start:\n{log.read_text()[-3000:]}")


def _kill(sim: subprocess.Popen) -> None:
    if sim.poll() is None:
        os.killpg(sim.pid, signal.SIGKILL)
    sim.wait(10)


@pytest.fixture
def franky_sim(tmp_path: Path):
    """A fresh simulated FR3 on an address of its own: (address, process, its log)."""
    address = f"127.0.{random.randint(1, 254)}.{random.randint(2, 254)}"
    log = tmp_path / "franky-sim.log"
    sim = _start_sim(address, log)
    yield address, sim, log
    _kill(sim)


def _off_polyline(Q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """For each configuration, its largest joint's distance to the nearest chord."""
    a, b = points[:-1], points[1:]
    d = b - a
    t = np.clip(np.einsum("ncj,cj->nc", Q[:, None] - a[None], d)
                / np.maximum((d * d).sum(axis=1), 1e-18), 0.0, 1.0)
    return np.abs(a[None] + t[..., None] * d[None] - Q[:, None]).max(axis=2).min(axis=1)


def _summary(text: str) -> dict[str, str]:
    return dict(re.findall(r"^  (\S.*?\S)\s{2,}(\S.*)$", text, re.M))


def test_demo_runs_a_whole_inspection_on_the_simulated_fr3(franky_sim, tmp_path: Path):
    from common.keys import Keys
    from services.recorder.replay import RecordingReader, decode_recorded

    address, _, sim_log = franky_sim
    out = tmp_path / "demo"
    t0 = time.monotonic()
    # A profile mode with few targets, to stay quick.
    result = subprocess.run(
        [sys.executable, "-m", "common.cli", "demo", "--out", str(out), "--mode", "centre-x",
         "--samples", "1", "--set", "motion.backend=franky", "--set",
         f"motion.robot_ip={address}", "--set", "robot.model=fr3"],
        cwd=ROOT, capture_output=True, text=True, timeout=400)
    took = time.monotonic() - t0
    assert result.returncode == 0, (result.stdout[-3000:] + result.stderr[-3000:]
                                    + sim_log.read_text()[-2000:])
    summary = _summary(result.stdout)
    reachable = int(summary["reachable"])
    assert reachable > 0 and int(summary["executed"]) == reachable, summary
    tracking_max = float(summary["tracking error max (rad)"])
    tracking_rms = float(summary["tracking error RMS (rad)"])
    assert 0.0 < tracking_rms <= tracking_max < 0.5, summary  # a real arm lags its command

    keys = Keys("surfpath")
    states, results, plans = [], [], []
    for recorded in RecordingReader(next(out.glob("*.mcap"))):
        kind = recorded.key[len(keys.prefix) + 1:]
        target = {"robot/joint_state": states, "motion/result": results,
                  "motion/plan": plans}.get(kind)
        if target is not None:
            target.append(decode_recorded(recorded, keys))
    assert "robot fr3, backend franky" in (out / "services.log").read_text()
    # with shots, the plan runs target by target: one motion (and result) per target (the
    # survey's moves to its views before are motions of their own plan)
    execute = [r for r in results if r.command == "execute" and "-survey-" not in r.request_id]
    assert len(execute) < len([r for r in results if r.command == "execute"])
    assert all(r.status == "completed" for r in execute), results
    worst = max(r.tracking_error_max_rad for r in execute)
    assert worst == pytest.approx(tracking_max, abs=1e-5)
    plan = plans[-1]
    reach = np.flatnonzero(plan.reachable)
    assert len(execute) == sum(r.executed_targets for r in execute) == len(reach) == reachable
    # every target's shot is taken or reported missed (franky-sim's FR3 can drift at rest
    # faster than the settle check allows: then the shot is missed, named and counted)
    assert int(summary["shots taken"]) + int(summary["shots missed"]) == reachable, summary
    # The measured joint states, at >= 100 Hz while moving, pass through every target
    # (within the simulated arm's lag) and end at rest on the last one.
    moving = np.array([s.stamp for s in states if s.moving])
    assert np.median(np.diff(moving)) <= 1.0 / 95
    Q = np.array([s.position for s in states])
    closest = np.abs(Q[None] - plan.q[reach][:, None]).max(axis=2).min(axis=1)
    assert closest.max() < 0.05, closest
    assert np.abs(states[-1].position - plan.q[reach[-1]]).max() < 0.005
    print(f"\ndemo on franky-sim: {reachable} targets in {took:.1f} s, tracking error max "
          f"{tracking_max:.4f} rad, RMS {tracking_rms:.4f} rad; closest approach to a target "
          f"at most {closest.max():.4f} rad")


def test_pause_resume_and_stop_on_the_simulated_fr3(franky_sim):
    from common.robot import select_model
    from services.motion.franky_arm import FrankyArm
    from services.motion.trajectory import Limits, build_trajectory

    address, _, _ = franky_sim
    select_model("fr3")
    states = []
    arm = FrankyArm(address, publish=states.append)
    try:
        q0 = arm.state().q
        goals = q0 + np.array([[0.3, 0, 0, 0, 0, 0, 0], [0.3, 0.2, 0, 0, 0, 0, 0.3], [0] * 7])
        limits = Limits.scaled(0.5, 0.5)

        def follow_in_background():
            outcomes = []
            worker = threading.Thread(target=lambda: outcomes.append(arm.follow(
                build_trajectory(arm.state().q, goals, limits, target_ids=np.array([7, 8, 9])))))
            worker.start()
            return worker, outcomes

        # franky's commanded path is the predicted one the collision checks sweep, not
        # the straight line.
        goal = q0 + np.array([0.5, -0.3, 0.0, 0.2, 0.0, 0.3, 0.6])
        path = arm.move_path(q0, goal)
        commanded, done = [], threading.Event()
        worker = threading.Thread(target=lambda: (arm.follow(
            build_trajectory(q0, goal[None], limits)), done.set()))
        worker.start()
        while not done.wait(0.002):
            commanded.append(arm.state().q_commanded)
        worker.join()
        off_path = _off_polyline(np.array(commanded), path)
        off_line = _off_polyline(np.array(commanded), np.array([q0, goal]))
        # within the sweep's 0.02 rad chords, and nearer the predicted path than the line
        # (typically 2e-4 rad; a late UDP packet of franky-sim's has made it 4e-3)
        assert len(path) > 10 and off_path.max() < 0.01 and off_path.max() < off_line.max(), (
            off_path.max(), off_line.max())
        print(f"\nfranky's commanded path: {off_path.max():.2e} rad from the predicted "
              f"path, {off_line.max():.3f} rad from the straight line")
        goals = goals + (goal - q0)

        # Paused mid-way, the arm brakes to rest and stays; resumed, it goes on to every
        # target, ending at rest on the last.
        worker, outcomes = follow_in_background()
        time.sleep(0.4)
        assert arm.pause()
        time.sleep(1.5)
        held = arm.state()
        time.sleep(0.5)
        assert held.paused and held.moving and not outcomes
        drift = np.abs(arm.state().q - held.q).max()
        assert drift < 0.01, drift
        assert arm.resume()
        worker.join(30)
        assert outcomes[0].status == "completed" and outcomes[0].targets_reached == 3, outcomes
        assert np.abs(arm.state().q - goals[-1]).max() < 0.005
        assert not arm.resume() and not arm.pause()  # nothing runs
        # Stopped, it ends short of the targets.
        worker, outcomes = follow_in_background()
        time.sleep(0.4)
        assert arm.stop()
        worker.join(30)
        assert outcomes[0].status == "stopped" and outcomes[0].targets_reached < 3, outcomes
        assert not arm.recover()  # nothing to recover from
    finally:
        arm.close()
        select_model("panda")


def test_an_arm_error_on_the_bus_names_libfranka_s_message_and_its_target(
        franky_sim, make_bus, port):
    """The motion service on franky: a plan executed, the robot lost on the way; the
    failure names libfranka's message and the target, and nothing moves until recovered."""
    from test_motion import Inbox, command, make_targets, result_of

    from common import messages as m
    from common.config import load_config
    from common.geometry import matrix_to_pose7
    from common.robot import CAMERA_FRAME, PandaModel, select_model
    from conftest import bus_overrides, wait_until
    from services.motion.service import MotionService

    address, sim, _ = franky_sim
    config = load_config(overrides=bus_overrides(port) + [
        "motion.backend=franky", f"motion.robot_ip={address}", "robot.model=fr3"], env={})
    select_model("fr3")
    service = MotionService(make_bus("motion", config), config, scene="")
    try:
        service.start()
        client = make_bus("client", config)
        inbox = Inbox()
        client.subscribe(client.keys.motion_result, m.MotionResult, inbox)
        cmd = client.publisher(client.keys.motion_command, m.MotionCommand)
        assert wait_until(lambda: cmd.has_subscribers, 5.0)
        moved = result_of(inbox, command(cmd, command="move_to", start_pose="down_med"))
        assert moved.status == "completed" and moved.tracking_error_max_rad > 0, moved
        nothing = result_of(inbox, command(cmd, command="recover"))
        assert nothing.status == "refused" and "no error" in nothing.reason
        # Targets along a line in front of the camera, 5 cm apart.
        T = PandaModel().fk(np.array(config.start_poses["down_med"].joints), CAMERA_FRAME)
        poses = []
        for k in range(6):
            T_k = T.copy()
            T_k[1, 3] += 0.05 * (k + 1)
            poses.append(matrix_to_pose7(T_k))
        targets = make_targets(np.array(poses))
        plan = service.plan(targets).message
        assert plan.reachable.all()
        threading.Timer(1.0, _kill, (sim,)).start()
        failed = result_of(inbox, command(cmd, command="execute",
                                          plan_request_id=targets.request_id), timeout=30)
        assert failed.status == "failed" and "libfranka" in failed.reason, failed
        assert 0 <= failed.failed_target < 6 and failed.executed_targets <= failed.failed_target
        assert f"target #{failed.failed_target}" in failed.reason
        again = result_of(inbox, command(cmd, command="move_to", start_pose="down_high"))
        assert again.status == "failed" and "recover" in again.reason  # never on its own
        recover = result_of(inbox, command(cmd, command="recover"))
        assert recover.status == "failed" and "recovery failed" in recover.reason
    finally:
        service.stop()
        select_model("panda")
