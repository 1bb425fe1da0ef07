"""Executing joint trajectories: the backend interface and the simulated arm.

`ArmBackend` is the contract an arm driver implements (`SimulatedArm` here, `FrankyArm`
in `franky_arm.py`): report the joint state, follow a trajectory (blocking until it ends),
stop, pause or resume it from another thread, and recover from an arm error only when
told to. `SimulatedArm` plays trajectories in real time (times
`sim_speed`) on one clock thread, which publishes the joint state at `joint_state_hz`
while moving and for SETTLE_TAIL_S after, then at `idle_hz` while idle (as `FrankyArm`
does), so the camera always knows the arm's pose and a shot's settle check sees the arm
come to rest at the moving rate instead of waiting for the idle rate's next state.
Stop and pause do not freeze the arm on the spot: the arm brakes along its path, the
playback rate falling to zero as fast as the joint acceleration limits allow
(`playback_rate_step`); resume speeds it up again the same way.
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common import messages as m
from common.robot import ARM_JOINTS
from services.motion.trajectory import Trajectory, playback_rate_step

log = logging.getLogger(__name__)

SETTLE_TAIL_S = 0.25  # the moving rate holds this long after a trajectory ends


class ArmBusy(RuntimeError):
    """A trajectory was given while another one is still being followed."""


class ArmError(RuntimeError):
    """The arm cannot be reached, or cannot recover from its error."""


@dataclass(frozen=True)
class ArmState:
    q: np.ndarray  # measured
    dq: np.ndarray
    moving: bool
    paused: bool
    q_commanded: np.ndarray | None = None  # where the controller is told to be (None: q)


@dataclass(frozen=True)
class FollowOutcome:
    status: str  # completed, stopped, or failed (an arm error)
    targets_reached: int
    duration_s: float  # wall time
    reason: str = ""
    failed_target: int = -1  # failed: the target being moved to (-1: none, or no target)
    # The largest joint's |commanded - measured| position (rad), sampled at the joint-state
    # rate while moving: its maximum and RMS over the motion.
    tracking_error_max_rad: float = 0.0
    tracking_error_rms_rad: float = 0.0


class ArmBackend(abc.ABC):
    """What the motion service needs from an arm, simulated or real."""

    joint_names: tuple[str, ...] = ARM_JOINTS

    @abc.abstractmethod
    def state(self) -> ArmState:
        """The current joint positions (rad) and velocities (rad/s)."""

    @abc.abstractmethod
    def follow(self, trajectory: Trajectory) -> FollowOutcome:
        """Follow `trajectory` from its start; block until it completes or is stopped.
        Raises ArmBusy while another trajectory runs."""

    @abc.abstractmethod
    def stop(self) -> bool:
        """Brake to rest and end the current trajectory; False when nothing moves."""

    @abc.abstractmethod
    def pause(self) -> bool:
        """Brake to rest, keeping the trajectory to resume; False when nothing moves."""

    @abc.abstractmethod
    def resume(self) -> bool:
        """Continue a paused trajectory; False when none is paused."""

    def move_path(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """(M, 7) configurations from q0 to q1 whose chords the arm keeps to on a
        rest-to-rest move, for the collision sweep: here the straight line itself."""
        return np.array([q0, q1])

    def recover(self) -> bool:
        """Clear the arm's error after a reflex; False when there is none. Raises ArmError
        when the arm cannot recover. Never called but on an explicit command."""
        return False

    def close(self) -> None:  # noqa: B027 - optional: a backend with nothing to release
        """Release the arm (stop threads, disconnect)."""


class _Playback:
    def __init__(self, trajectory: Trajectory):
        self.trajectory = trajectory
        self.t = 0.0  # trajectory time
        self.rate = 1.0  # playback rate: 1 full speed, 0 at rest
        self.target_rate = 1.0
        self.stopping = False
        self.done = threading.Event()
        self.status = ""
        self.started = time.monotonic()
        self.last_tick = self.started


class SimulatedArm(ArmBackend):
    """A kinematic arm that plays trajectories and streams its joint state. It is where
    its trajectory says, so its tracking error is zero."""

    def __init__(self, q0: np.ndarray, publish: Callable[[m.JointState], None] | None = None,
                 rate_hz: float = 100.0, idle_hz: float = 10.0, sim_speed: float = 1.0):
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (7,):
            raise ValueError(f"q0 must have 7 joint angles, got shape {q0.shape}")
        self._q = q0.copy()
        self._dq = np.zeros(7)
        self._publish = publish
        self.rate_hz, self.idle_hz, self.sim_speed = rate_hz, idle_hz, sim_speed
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._play: _Playback | None = None
        self._paused = False
        self._fast_until = 0.0  # time.monotonic() until which the moving rate holds
        self.seq = 0
        self.late_ticks = 0
        self._thread = threading.Thread(target=self._clock, name="sim-arm", daemon=True)
        self._thread.start()

    # -- ArmBackend ----------------------------------------------------------------------
    def state(self) -> ArmState:
        with self._lock:
            return ArmState(self._q.copy(), self._dq.copy(), self._play is not None,
                            self._paused)

    def follow(self, trajectory: Trajectory) -> FollowOutcome:
        with self._lock:
            if self._play is not None:
                raise ArmBusy("the arm is already following a trajectory")
            start = trajectory.waypoints[0]
            if np.abs(start - self._q).max() > 1e-6:
                raise ValueError("trajectory does not start at the arm's joint state "
                                 f"(off by {np.abs(start - self._q).max():.4f} rad)")
            play = _Playback(trajectory)
            self._play = play
            self._paused = False
        self._wake.set()
        play.done.wait()
        return FollowOutcome(play.status, play.trajectory.targets_reached(play.t),
                             time.monotonic() - play.started)

    def stop(self) -> bool:
        with self._lock:
            if self._play is None:
                return False
            self._play.stopping = True
            self._play.target_rate = 0.0
            self._paused = False
            return True

    def pause(self) -> bool:
        with self._lock:
            if self._play is None or self._play.stopping:
                return False
            self._play.target_rate = 0.0
            self._paused = True
            return True

    def resume(self) -> bool:
        with self._lock:
            if self._play is None or not self._paused:
                return False
            self._play.target_rate = 1.0
            self._paused = False
            return True

    def close(self) -> None:
        self.stop()
        self._closed.set()
        self._wake.set()
        self._thread.join(2.0)
        with self._lock:
            if self._play is not None:
                self._finish("stopped")

    # -- the clock -----------------------------------------------------------------------
    def _finish(self, status: str) -> None:
        play = self._play
        self._play, self._paused = None, False
        self._dq = np.zeros(7)
        self._fast_until = time.monotonic() + SETTLE_TAIL_S
        play.status = status
        play.done.set()

    def _advance(self, now: float) -> None:
        play = self._play
        dt = (now - play.last_tick) * self.sim_speed
        play.last_tick = now
        trajectory = play.trajectory
        play.t = min(play.t + play.rate * dt, trajectory.duration_s)
        q, dq = trajectory.sample(play.t)
        play.rate = playback_rate_step(play.rate, play.target_rate, self._dq, dq[0],
                                       trajectory.limits, dt)
        self._q, self._dq = q[0], dq[0] * play.rate
        if play.t >= play.trajectory.duration_s:
            self._finish("completed")
        elif play.stopping and play.rate == 0.0:
            self._finish("stopped")

    def _clock(self) -> None:
        next_tick = time.monotonic()
        while not self._closed.is_set():
            now = time.monotonic()
            with self._lock:
                if self._play is not None:
                    self._advance(now)
                msg = m.JointState(seq=self.seq, names=list(ARM_JOINTS), position=self._q.copy(),
                                   velocity=self._dq.copy(), moving=self._play is not None)
                moving = self._play is not None
                fast = moving or now < self._fast_until
            self.seq += 1
            if self._publish is not None:
                try:
                    self._publish(msg)
                except Exception:  # a lost sample must not stop the arm's clock
                    log.exception("joint state publish failed")
            period = 1.0 / (self.rate_hz if fast else self.idle_hz)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:  # far behind (machine busy): do not burst to catch up
                self.late_ticks += 1
                next_tick = time.monotonic()
                delay = 0.0
            if delay > 0:
                if self._wake.wait(delay) and not moving:
                    next_tick = time.monotonic()  # a trajectory started: tick now
                self._wake.clear()
