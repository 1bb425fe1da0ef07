"""Joint-space time parametrisation through the inspection targets.

The arm stops at every target (the camera captures there, after an optional dwell
`tgt_motion_delay`), so the trajectory is a chain of rest-to-rest segments. Each segment
is one synchronised trapezoid: all seven joints follow the same normalised profile
s(t) in [0, 1], q(t) = q0 + s(t) (q1 - q0), timed as short as the joint velocity and
acceleration limits allow. With D_v = max_j |dq_j| / v_j and D_a = max_j |dq_j| / a_j, a
profile with ramp time t_a and duration T peaks at |dq_j| / (T - t_a) in velocity and
|dq_j| / (t_a (T - t_a)) in acceleration, so T - t_a >= D_v and t_a (T - t_a) >= D_a is
exactly "no limit exceeded"; the shortest T is triangular (t_a = sqrt(D_a)) when
sqrt(D_a) >= D_v, else t_a = D_a / D_v.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.robot import JointLimits, joint_limits


class TrajectoryError(ValueError):
    """Waypoints or limits that cannot make a trajectory."""


@dataclass(frozen=True)
class Limits:
    velocity: np.ndarray  # (7,) rad/s, already scaled
    acceleration: np.ndarray  # (7,) rad/s^2, already scaled

    @classmethod
    def scaled(cls, velocity_scale: float, acceleration_scale: float,
               limits: JointLimits | None = None) -> Limits:
        limits = limits or joint_limits()
        if not (0 < velocity_scale <= 1 and 0 < acceleration_scale <= 1):
            raise TrajectoryError("velocity and acceleration scales must be in (0, 1]")
        return cls(limits.velocity * velocity_scale, limits.acceleration * acceleration_scale)


@dataclass
class Trajectory:
    """Rest-to-rest segments; segment k runs from starts[k] for durations[k]."""

    waypoints: np.ndarray  # (K+1, 7): the start, then each segment's end
    starts: np.ndarray  # (K,) segment start times (s)
    durations: np.ndarray  # (K,) motion time of each segment (s)
    ramps: np.ndarray  # (K,) acceleration time of each segment (s)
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
        T, ta = self.durations[k], self.ramps[k]
        tau = np.clip(t - self.starts[k], 0.0, T)
        s, ds, dds = _profile(tau, T, ta)
        q0, q1 = self.waypoints[k], self.waypoints[k + 1]
        dq = q1 - q0
        return q0 + s[:, None] * dq, ds[:, None] * dq, dds[:, None] * dq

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


def _profile(tau: np.ndarray, T: np.ndarray, ta: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised trapezoid s(tau), ds/dt and d2s/dt2 for duration T, ramp ta (arrays)."""
    safe_T = np.where(T > 0, T, 1.0)
    safe_ta = np.where(ta > 0, ta, 1.0)
    vc = 1.0 / np.maximum(safe_T - ta, 1e-12)
    a = vc / safe_ta
    rising = tau < ta
    falling = tau > T - ta
    cruise = 0.5 * a * ta**2 + vc * (tau - ta)
    braking = 1.0 - 0.5 * a * (T - tau) ** 2
    s = np.where(rising, 0.5 * a * tau**2, np.where(falling, braking, cruise))
    ds = np.where(rising, a * tau, np.where(falling, a * (T - tau), vc))
    dds = np.where(rising, a, np.where(falling, -a, 0.0))
    zero = (T <= 0) | (tau >= T)
    return np.where(T <= 0, 1.0, s), np.where(zero, 0.0, ds), np.where(zero, 0.0, dds)


def segment_timing(dq: np.ndarray, limits: Limits) -> tuple[float, float]:
    """(duration, ramp time) of the shortest synchronised trapezoid for joint change dq."""
    d = np.abs(dq)
    d_v = float(np.max(d / limits.velocity))
    d_a = float(np.max(d / limits.acceleration))
    if d_a <= 0.0:
        return 0.0, 0.0
    root = math.sqrt(d_a)
    if root >= d_v:
        return 2.0 * root, root
    return d_v + d_a / d_v, d_a / d_v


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
    starts, durations, ramps = [], [], []
    t = 0.0
    for k in range(len(targets)):
        T, ta = segment_timing(waypoints[k + 1] - waypoints[k], limits)
        starts.append(t)
        durations.append(T)
        ramps.append(ta)
        t += T + (dwell_s if target_indices[k] >= 0 else 0.0)
    return Trajectory(waypoints, np.array(starts), np.array(durations), np.array(ramps),
                      float(dwell_s), target_indices, limits)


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
