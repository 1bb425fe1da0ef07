"""A Franka arm (Panda or FR3) through franky, behind the same `ArmBackend` as the
simulated arm.

franky (Python over libfranka) runs libfranka's 1 kHz control loop in its own thread and
times every move with ruckig, jerk-limited, under Franka's limits times
`motion.velocity_scale` / `acceleration_scale`. A trajectory's segments each end at rest
at their waypoint (a target, or a via pose of a collision-free approach); they run as one
`JointWaypointMotion` (a motion per segment would cost a libfranka motion start each),
every waypoint held for HOLD_S at least. The commanded position in the state samples
tells which segment the arm is on, so which target it is moving to.

franky synchronises the joints in time, not in phase, so within a segment the joints
leave the straight joint-space line: `move_path` predicts the path franky takes from rest
to rest (ruckig, called as franky calls it), for the collision checks to sweep. (franky
cannot be given per-joint limits that keep it on the line: it starts each move from its
estimate of the arm's velocity and acceleration, which breaks the small limits of a
joint that barely moves.)

Stop and pause hand the arm a `JointStopMotion`, which takes over the running motion and
brakes it to rest (franky's `Robot.stop` would preempt it without braking); resume goes
on to the waypoint the pause interrupted and the rest, so no segment is begun twice. A
reflex or control error ends the trajectory with libfranka's message and the target it
happened at; the arm then refuses to move until `recover`, which only an explicit
command calls.

A clock thread reads the robot's state at `rate_hz` while moving and for SETTLE_TAIL_S
after (`idle_hz` at rest) and publishes it, as the simulated arm does; while moving it
also samples the tracking error, the largest joint's |q_d - q| (libfranka's commanded
against measured position).
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.robot import ARM_JOINTS
from services.motion.executor import (
    SETTLE_TAIL_S,
    ArmBackend,
    ArmBusy,
    ArmError,
    ArmState,
    FollowOutcome,
)
from services.motion.trajectory import Trajectory

log = logging.getLogger(__name__)

JOIN_POLL_S = 0.02
# After the last segment, wait this long at most for the arm to come to rest on its goal.
SETTLE_S = 2.0
SETTLE_SPEED_RAD_S = 1e-3
PATH_STEP_RAD = 0.02  # chords of franky's predicted path, for the collision sweep
# Every waypoint is held this long at least (the arm catches up with its command).
HOLD_S = 0.03
LOOK_AHEAD = 4  # segments ahead a state sample may have got to since the last
_REALTIME_FLAG = Path("/sys/kernel/realtime")  # what libfranka itself reads


def realtime_config(franky: Any) -> Any:
    """Enforce real-time scheduling where the kernel has it (PREEMPT_RT), else Ignore:
    libfranka refuses to start on an ordinary kernel unless told to ignore it."""
    try:
        realtime = _REALTIME_FLAG.read_text().strip() == "1"
    except OSError:
        realtime = False
    if not realtime:
        log.warning("the kernel has no real-time support: libfranka runs without it "
                    "(fine for franky-sim; a real arm may then report communication errors)")
    return franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore


@contextlib.contextmanager
def _caller_scheduling_kept() -> Iterator[None]:
    """Give the calling thread its scheduling back after libfranka has raised it.

    libfranka sets the thread that connects to SCHED_FIFO 99 wherever it can (root, or
    RLIMIT_RTPRIO), even with RealtimeConfig.Ignore. Its 1 kHz loop runs in franky's own
    thread, which takes real-time priority itself; a real-time caller would only starve the
    rest of the process on an ordinary kernel and hand its priority to every process it
    spawns."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if os.sched_getscheduler(0) != policy:
            os.sched_setscheduler(0, policy, param)


def _target_name(target: int) -> str:
    return f"target #{target}" if target >= 0 else "a via pose (no target)"


class FrankyArm(ArmBackend):
    """The arm at `robot_ip`, through franky."""

    def __init__(self, robot_ip: str, publish: Callable[[m.JointState], None] | None = None,
                 rate_hz: float = 100.0, idle_hz: float = 10.0, velocity_scale: float = 0.5,
                 acceleration_scale: float = 0.5):
        try:
            import franky
        except ImportError:
            raise ArmError("motion.backend franky needs franky: pip install 'surfpath[franka]'"
                           ) from None
        self._franky = franky
        try:
            with _caller_scheduling_kept():
                self._robot = franky.Robot(robot_ip, realtime_config=realtime_config(franky))
            # Jerk scaled like acceleration: franky's defaults are Franka's limits.
            self._robot.relative_dynamics_factor = franky.RelativeDynamicsFactor(
                velocity_scale, acceleration_scale, acceleration_scale)
            scale = np.array([velocity_scale, acceleration_scale, acceleration_scale])
            self._limits = scale[:, None] * np.array([
                limit.get() for limit in (self._robot.joint_velocity_limit,
                                          self._robot.joint_acceleration_limit,
                                          self._robot.joint_jerk_limit)])
            state = self._robot.state
        except franky.Exception as exc:
            raise ArmError(f"cannot connect to the arm at {robot_ip}: {exc}") from None
        self.robot_ip = robot_ip
        self._publish = publish
        self.rate_hz, self.idle_hz = rate_hz, idle_hz
        self._lock = threading.Lock()
        self._q, self._dq, self._q_d = np.array(state.q), np.array(state.dq), np.array(state.q_d)
        self._following = False
        self._paused = False
        self._stopping = False
        self._interrupted = False  # a stop motion took over the current segment
        self._resumed = threading.Event()  # set unless paused
        self._resumed.set()
        self._error = ""  # libfranka's message of the last failure, until recovered
        self._errors: list[float] = []
        self._wake = threading.Event()
        self._closed = threading.Event()
        self.seq = 0
        self._thread = threading.Thread(target=self._clock, name="franky-arm", daemon=True)
        self._thread.start()
        log.info("connected to the arm at %s (franky-control %s)", robot_ip,
                 importlib.metadata.version("franky-control"))

    # -- ArmBackend ----------------------------------------------------------------------
    def state(self) -> ArmState:
        with self._lock:
            return ArmState(self._q.copy(), self._dq.copy(), self._following, self._paused,
                            self._q_d.copy())

    def follow(self, trajectory: Trajectory) -> FollowOutcome:
        with self._lock:
            if self._following:
                raise ArmBusy("the arm is already following a trajectory")
            if self._error:
                return FollowOutcome("failed", 0, 0.0, f"the arm has an error ({self._error}): "
                                     "send the recover command first")
            self._following, self._paused, self._stopping = True, False, False
            self._errors = []
        self._wake.set()
        started = time.monotonic()
        ids = trajectory.target_indices
        done, status, reason, failed = 0, "completed", "", -1  # done: segments completed
        try:
            while done < len(ids):
                done = self._run(trajectory, done)
                if done < len(ids) and self._stopping:
                    status = "stopped"
                    break
            if status == "completed":
                self._settle()
        except (self._franky.Exception, RuntimeError) as exc:  # RuntimeError: its planner
            done = self._progress(trajectory, done, self.state().q_commanded)
            failed = int(ids[min(done, len(ids) - 1)])
            status, reason = "failed", f"{exc} (moving to {_target_name(failed)})"
            log.error("the arm failed moving to %s: %s", _target_name(failed), exc)
            with self._lock:
                self._error = str(exc)
        finally:
            with self._lock:
                self._following, self._paused = False, False
                errors = np.array(self._errors)
        return FollowOutcome(
            status, int((ids[:done] >= 0).sum()), time.monotonic() - started, reason, failed,
            float(errors.max()) if len(errors) else 0.0,
            float(math.sqrt(np.mean(errors**2))) if len(errors) else 0.0)

    def move_path(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """franky's rest-to-rest move q0 -> q1: ruckig, time-synchronised, at its limits,
        sampled so that neighbouring configurations differ by at most PATH_STEP_RAD."""
        from ruckig import InputParameter, Result, Ruckig, Synchronization
        from ruckig import Trajectory as RuckigTrajectory

        if np.abs(q1 - q0).max() <= PATH_STEP_RAD:
            return np.array([q0, q1])
        problem = InputParameter(7)
        problem.current_position, problem.target_position = q0.tolist(), q1.tolist()
        problem.max_velocity, problem.max_acceleration, problem.max_jerk = (
            row.tolist() for row in self._limits)
        problem.synchronization = Synchronization.Time
        path = RuckigTrajectory(7)
        if Ruckig(7).calculate(problem, path) != Result.Working:
            raise ArmError(f"ruckig cannot time the move {q0} -> {q1}")
        # Joint j moves at most v_j dt between samples dt apart (ruckig samples one time
        # at a time).
        count = max(1, math.ceil(path.duration * self._limits[0].max() / PATH_STEP_RAD))
        q = np.array([path.at_time(t)[0] for t in np.linspace(0.0, path.duration, count + 1)])
        q[0], q[-1] = q0, q1
        return q

    def _run(self, trajectory: Trajectory, done: int) -> int:
        """One franky motion through the waypoints after the first `done` segments, each
        reached at rest and held (the dwell at a target, else HOLD_S); returns how many
        segments are done when it ends: all, or fewer when a pause or stop took over. A
        paused run waits here for resume or stop."""
        franky = self._franky
        self._resumed.wait()  # set unless paused
        with self._lock:
            if self._stopping or self._paused:
                return done
            self._interrupted = False
            holds = np.where(trajectory.target_indices[done:] >= 0,
                             max(trajectory.dwell_s, HOLD_S), HOLD_S)
            self._robot.move(franky.JointWaypointMotion([
                franky.JointWaypoint(q.tolist(), hold_target_duration=franky.Duration(
                    round(hold * 1e3))) for q, hold in zip(trajectory.waypoints[done + 1:],
                                                        holds)]), asynchronous=True)
        while not self._robot.join_motion(JOIN_POLL_S):
            done = self._progress(trajectory, done, self.state().q_commanded)
        with self._lock:
            interrupted = self._interrupted
        if not interrupted:
            return len(trajectory.target_indices)
        # Braked on the way: where to go on from (the commanded path stops on it).
        return self._progress(trajectory, done, self.state().q_commanded)

    @staticmethod
    def _progress(trajectory: Trajectory, done: int, q_d: np.ndarray) -> int:
        """Segments done, given the commanded position: those before the segment (of the
        next few, the waypoints being visited in order) whose path q_d lies nearest to
        (its largest joint's distance to the chord). At a waypoint, the segment ending
        there: a target counts as reached once the arm moves on from it."""
        starts = trajectory.waypoints[done:done + LOOK_AHEAD]
        ends = trajectory.waypoints[done + 1:done + 1 + LOOK_AHEAD]
        starts = starts[:len(ends)]
        d = ends - starts
        t = np.clip(((q_d - starts) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-18),
                    0.0, 1.0)
        off = np.abs(starts + t[:, None] * d - q_d).max(axis=1)
        return done + int(np.argmin(off)) if len(off) else done

    def _settle(self) -> None:
        """Wait for the arm to come to rest on the last goal (the controller's lag)."""
        deadline = time.monotonic() + SETTLE_S
        while time.monotonic() < deadline:
            if np.abs(self.state().dq).max() < SETTLE_SPEED_RAD_S:
                return
            time.sleep(1.0 / self.rate_hz)

    def _brake(self) -> None:
        """Hand the arm a stop motion (the caller holds the lock)."""
        self._interrupted = True
        self._robot.move(self._franky.JointStopMotion(), asynchronous=True)

    def stop(self) -> bool:
        with self._lock:
            if not self._following:
                return False
            self._stopping = True
            self._paused = False
            self._resumed.set()
            self._brake()
            return True

    def pause(self) -> bool:
        with self._lock:
            if not self._following or self._stopping or self._paused:
                return False
            self._paused = True
            self._resumed.clear()
            self._brake()
            return True

    def resume(self) -> bool:
        with self._lock:
            if not self._following or not self._paused:
                return False
            self._paused = False
            self._resumed.set()
            return True

    def recover(self) -> bool:
        with self._lock:
            if not self._error and not self._robot.has_errors:
                return False
            if self._following:
                raise ArmError("the arm is moving: stop it first")
            try:
                recovered = self._robot.recover_from_errors()
            except self._franky.Exception as exc:
                raise ArmError(f"recovery failed: {exc}") from None
            if not recovered:
                raise ArmError("recovery failed: the arm still reports an error "
                               f"({self._robot.state.current_errors})")
            log.info("recovered from: %s", self._error or "the arm's error")
            self._error = ""
            return True

    def close(self) -> None:
        self.stop()
        self._closed.set()
        self._wake.set()
        self._thread.join(2.0)

    # -- the clock -----------------------------------------------------------------------
    def _clock(self) -> None:
        next_tick = time.monotonic()
        was_moving, fast_until = False, 0.0
        lost = False
        while not self._closed.is_set():
            try:
                state = self._robot.state
                q, dq, q_d = np.array(state.q), np.array(state.dq), np.array(state.q_d)
                lost = False
            except (self._franky.Exception, RuntimeError) as exc:  # the robot is gone
                if not lost:
                    log.error("cannot read the arm's state: %s", exc)
                lost = True
                q = None
            with self._lock:
                moving = self._following
                if q is not None:
                    self._q, self._dq, self._q_d = q, dq, q_d
                    if moving:
                        self._errors.append(float(np.abs(q_d - q).max()))
            if q is not None and self._publish is not None:
                msg = m.JointState(seq=self.seq, names=list(ARM_JOINTS), position=q,
                                   velocity=dq, moving=moving)
                self.seq += 1
                try:
                    self._publish(msg)
                except Exception:  # a lost sample must not stop the clock
                    log.exception("joint state publish failed")
            if was_moving and not moving:  # a settle check sees it come to rest
                fast_until = time.monotonic() + SETTLE_TAIL_S
            was_moving = moving
            fast = moving or time.monotonic() < fast_until
            period = 1.0 / (self.rate_hz if fast else self.idle_hz)
            next_tick = max(next_tick + period, time.monotonic())
            if self._wake.wait(next_tick - time.monotonic()) and not moving:
                next_tick = time.monotonic()
            self._wake.clear()
