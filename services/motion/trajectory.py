"""Joint-space time parametrisation through the inspection targets.

The arm stops at every target (the camera captures there, after an optional dwell
`tgt_motion_delay`), so the trajectory is a chain of rest-to-rest segments. Each segment
keeps to the straight joint-space line the collision checks swept: all seven joints follow
one normalised profile s(t) in [0, 1], q(t) = q0 + s(t) (q1 - q0). Joint j moves at
|dq_j| ds/dt, so the joint limits bound s by v_s = min_j v_j / |dq_j| (likewise a_s and
j_s), and s(t) is ruckig's time-optimal jerk-limited profile from 0 to 1 under those
bounds: seven phases of constant jerk, continuous in acceleration, as libfranka requires
of a real arm. The phases (durations, jerks, boundary states) are kept, so sampling is a
vectorised piecewise cubic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.robot import JERK_LIMITS, JointLimits, joint_limits


class TrajectoryError(ValueError):
    """Waypoints or limits that cannot make a trajectory."""


@dataclass(frozen=True)
class Limits:
    velocity: np.ndarray  # (7,) rad/s, already scaled
    acceleration: np.ndarray  # (7,) rad/s^2, already scaled
    jerk: np.ndarray  # (7,) rad/s^3, already scaled

    @classmethod
    def scaled(cls, velocity_scale: float, acceleration_scale: float,
               limits: JointLimits | None = None) -> Limits:
        """The joint limits scaled; jerk scales like acceleration."""
        limits = limits or joint_limits()
        if not (0 < velocity_scale <= 1 and 0 < acceleration_scale <= 1):
            raise TrajectoryError("velocity and acceleration scales must be in (0, 1]")
        return cls(limits.velocity * velocity_scale, limits.acceleration * acceleration_scale,
                   JERK_LIMITS * acceleration_scale)


@dataclass(frozen=True)
class Profile:
    """Per segment k, ruckig's seven constant-jerk phases of s(t): durations t[k], jerks
    j[k], and s, ds/dt, d2s/dt2 at the start of each phase; `bounds[k]` are the bounds on
    ds/dt, d2s/dt2 and d3s/dt3 the segment was timed under (all (K, 7), bounds (K, 3))."""

    t: np.ndarray
    j: np.ndarray
    s: np.ndarray
    ds: np.ndarray
    dds: np.ndarray
    bounds: np.ndarray


@dataclass
class Trajectory:
    """Rest-to-rest segments; segment k runs from starts[k] for durations[k]."""

    waypoints: np.ndarray  # (K+1, 7): the start, then each segment's end
    starts: np.ndarray  # (K,) segment start times (s)
    durations: np.ndarray  # (K,) motion time of each segment (s)
    profile: Profile
    dwell_s: float
    target_indices: np.ndarray  # (K,) which target segment k arrives at (-1: none)
    limits: Limits

    @property
    def duration_s(self) -> float:
        if not len(self.starts):
            return 0.0
        return float(self.starts[-1] + self.durations[-1] + self._dwell(-1))

    cycle_time_s = duration_s

    def _dwell(self, k: int) -> float:
        return self.dwell_s if self.target_indices[k] >= 0 else 0.0

    @property
    def target_times(self) -> np.ndarray:
        """Arrival time at each target the trajectory visits."""
        mask = self.target_indices >= 0
        return (self.starts + self.durations)[mask]

    @property
    def max_joint_jump_rad(self) -> float:
        """Largest single-joint change between neighbouring targets (not the approach)."""
        mask = self.target_indices >= 0
        visited = self.waypoints[1:][mask]
        if len(visited) < 2:
            return 0.0
        return float(np.abs(np.diff(visited, axis=0)).max())

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions and velocities at times t (clamped to the trajectory)."""
        q, dq, _ = self.sample_with_acceleration(t)
        return q, dq

    def sample_with_acceleration(self, t: np.ndarray | float
                                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint positions, velocities and accelerations at times t."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if not len(self.starts):
            q = np.repeat(self.waypoints[:1], len(t), axis=0)
            return q, np.zeros_like(q), np.zeros_like(q)
        k = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1)
        s, ds, dds = sample_profile(self.profile, k, t - self.starts[k])
        q0, q1 = self.waypoints[k], self.waypoints[k + 1]
        dq = q1 - q0
        # at a segment's end the waypoint itself: q0 + 1.0 * (q1 - q0) can miss it by an ulp
        q = np.where((s == 1.0)[:, None], q1, q0 + s[:, None] * dq)
        return q, ds[:, None] * dq, dds[:, None] * dq

    def sample_uniform(self, hz: float = 100.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(times, q, dq) at `hz`, the last sample at the end."""
        n = max(1, int(math.floor(self.duration_s * hz)) + 1)
        times = np.arange(n) / hz
        if times[-1] < self.duration_s:
            times = np.append(times, self.duration_s)
        q, dq = self.sample(times)
        return times, q, dq

    def targets_reached(self, t: float) -> int:
        """How many targets the arm has arrived at by time t."""
        arrivals = self.target_times
        return int(np.searchsorted(arrivals, t + 1e-9, side="right"))


def sample_profile(profile: Profile, k: np.ndarray, tau: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s, ds/dt, d2s/dt2 of segments k at times tau into them (clamped to [0, duration])."""
    ends = np.cumsum(profile.t[k], axis=1)  # (N, 7)
    tau = np.clip(tau, 0.0, ends[:, -1])
    phase = np.minimum((tau[:, None] >= ends).sum(axis=1), 6)
    rows = np.arange(len(k))
    dt = tau - (ends[rows, phase] - profile.t[k, phase])
    j = profile.j[k, phase]
    a0, v0, s0 = profile.dds[k, phase], profile.ds[k, phase], profile.s[k, phase]
    s = s0 + dt * (v0 + dt * (a0 / 2 + dt * j / 6))
    ds = v0 + dt * (a0 + dt * j / 2)
    dds = a0 + dt * j
    done = tau >= ends[:, -1]  # at rest on the waypoint, exactly
    return np.where(done, 1.0, s), np.where(done, 0.0, ds), np.where(done, 0.0, dds)


# Joint changes this small are float rounding (a pose read back from a recording), not a
# move: timed, their line bounds (limit / change) overflow ruckig.
ROUNDING_RAD = 1e-9


def line_bounds(dq: np.ndarray, limits: Limits) -> np.ndarray:
    """(v_s, a_s, j_s): the bounds the joint limits put on s along the line dq (nonzero)."""
    d = np.abs(np.asarray(dq, dtype=float))
    moving = d > 0
    return np.array([np.min(limit[moving] / d[moving])
                     for limit in (limits.velocity, limits.acceleration, limits.jerk)])


def segment_profile(dq: np.ndarray, limits: Limits) -> tuple[np.ndarray, ...]:
    """ruckig's time-optimal rest-to-rest s(t) for the joint change dq: phase durations,
    jerks, s, ds/dt and d2s/dt2 at each phase start, and (v_s, a_s, j_s). A zero move
    (no joint moving more than ROUNDING_RAD) takes no time."""
    from ruckig import InputParameter, Result, Ruckig
    from ruckig import Trajectory as RuckigTrajectory

    d = np.abs(np.asarray(dq, dtype=float))
    zeros = np.zeros(7)
    if d.max() <= ROUNDING_RAD:
        return zeros, zeros, np.ones(7), zeros, zeros, np.full(3, np.inf)
    bounds = line_bounds(dq, limits)
    problem = InputParameter(1)
    problem.current_position, problem.target_position = [0.0], [1.0]
    problem.max_velocity = [bounds[0]]
    problem.max_acceleration = [bounds[1]]
    problem.max_jerk = [bounds[2]]
    out = RuckigTrajectory(1)
    result = Ruckig(1).calculate(problem, out)
    if result != Result.Working:
        raise TrajectoryError(f"ruckig cannot time the move ({result}) for joint change {dq}")
    p = out.profiles[0][0]
    return (np.array(p.t), np.array(p.j), np.array(p.p[:7]), np.array(p.v[:7]),
            np.array(p.a[:7]), bounds)


def build_trajectory(q_start: np.ndarray, targets: np.ndarray, limits: Limits,
                     dwell_s: float = 0.0, target_ids: np.ndarray | None = None,
                     approach: bool = True) -> Trajectory:
    """From q_start through each row of `targets` (M, 7), stopping (and dwelling) at each.

    `target_ids` names the targets (default 0..M-1, e.g. the plan's indices of the
    reachable targets); with `approach` the first segment from q_start counts as
    arriving at the first target, as it does on the arm.
    """
    q_start = np.asarray(q_start, dtype=float)
    targets = np.asarray(targets, dtype=float).reshape(-1, 7)
    if q_start.shape != (7,):
        raise TrajectoryError(f"q_start must have 7 joint angles, got shape {q_start.shape}")
    if not (np.isfinite(q_start).all() and np.isfinite(targets).all()):
        raise TrajectoryError("waypoints contain NaN or infinite values")
    if dwell_s < 0:
        raise TrajectoryError("dwell must not be negative")
    ids = np.arange(len(targets)) if target_ids is None else np.asarray(target_ids)
    if len(ids) != len(targets):
        raise TrajectoryError("target_ids and targets differ in length")
    target_indices = ids.astype(np.int64)
    if not approach and len(target_indices):
        target_indices[0] = -1
    waypoints = np.vstack([q_start[None], targets])
    phases = [segment_profile(b - a, limits) for a, b in zip(waypoints, waypoints[1:])]
    profile = Profile(*(np.array([p[i] for p in phases]).reshape(len(phases), width)
                        for i, width in enumerate((7, 7, 7, 7, 7, 3))))
    durations = profile.t.sum(axis=1)
    dwells = np.where(target_indices >= 0, dwell_s, 0.0)
    starts = np.concatenate([[0.0], np.cumsum(durations + dwells)])[:-1]
    return Trajectory(waypoints, starts, durations, profile, float(dwell_s), target_indices,
                      limits)


def move_trajectory(q_start: np.ndarray, q_goal: np.ndarray, limits: Limits) -> Trajectory:
    """One rest-to-rest move (to a start pose)."""
    return build_trajectory(q_start, np.asarray(q_goal, dtype=float)[None], limits,
                            target_ids=np.array([-1]))


def playback_rate_step(rate: float, target_rate: float, arm_velocity: np.ndarray,
                       path_velocity: np.ndarray, limits: Limits, dt: float) -> float:
    """The rate to play a trajectory on at, when it is slowed (stop, pause) or sped up
    again (resume) along its own path as fast as the joint acceleration limits allow.

    The arm moved at `arm_velocity` one step `dt` ago; here the trajectory's own
    velocity is `path_velocity`, so at rate r the arm moves at r * path_velocity. Each
    moving joint bounds r so its velocity changes by at most a_max * dt; the rate goes
    as far towards `target_rate` as all bounds allow (keeping it when, by rounding, they
    do not overlap). A joint at rest bounds nothing, so a resting arm stops at once."""
    if dt <= 0 or rate == target_rate:
        return rate
    v = np.asarray(path_velocity)
    moving = np.abs(v) > 1e-12
    if not moving.any():
        return target_rate
    step = limits.acceleration[moving] * dt
    before = np.asarray(arm_velocity)[moving]
    ends = np.stack([(before - step) / v[moving], (before + step) / v[moving]])
    low, high = float(ends.min(axis=0).max()), float(ends.max(axis=0).min())
    if low > high:
        return rate
    # Never past the target, nor away from it (that would leave the planned velocities).
    return float(np.clip(np.clip(target_rate, low, high), min(rate, target_rate),
                         max(rate, target_rate)))


def finite_difference_peaks(times: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint peak |velocity| and |acceleration| of sampled positions (for checks)."""
    dt = np.diff(times)
    v = np.diff(q, axis=0) / dt[:, None]
    mid = (times[1:] + times[:-1]) / 2.0
    a = np.diff(v, axis=0) / np.diff(mid)[:, None]
    return np.abs(v).max(axis=0), np.abs(a).max(axis=0)
