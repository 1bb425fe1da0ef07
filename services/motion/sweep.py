"""Sweeps: one continuous motion through a profile's joint configurations.

ruckig times a path through intermediate waypoints only through its cloud API (the
installed community version says "calculate trajectory via cloud API" and fails
offline), so the path is a cubic spline q(u) through the waypoints, u in [0, 1] by
cumulative joint-space chord length, and u follows one normalised profile s(t): ruckig's
time-optimal jerk-limited rest-to-rest move from 0 to 1, the same code that times a stop
(`segment_profile`). The chain rule bounds the joints by the spline's peak derivatives
(V = max|q_u|, A = max|q_uu|, J = max|q_uuu| per joint):

    |dq/dt| = |q_u| s'                                  <= V v_s
    |d2q/dt2| = |q_uu s'^2 + q_u s''|                   <= A v_s^2 + V a_s
    |d3q/dt3| = |q_uuu s'^3 + 3 q_uu s' s'' + q_u s'''| <= J v_s^3 + 3 A v_s a_s + V j_s

so bounds (v_s, a_s, j_s) that keep each right-hand side within the scaled joint limits
keep the joints within them everywhere. It is conservative (the peaks need not coincide,
and s cruises at one speed where a curve could go faster on its straight parts), but
it never stops between the waypoints and it starts and ends at rest, as a stop does.
The camera's blur caps v_s too (`blur_speed_cap`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from services.motion.trajectory import (
    Limits,
    Profile,
    Trajectory,
    TrajectoryError,
    sample_profile,
    segment_profile,
)

# The spline's peak derivatives are taken on this many samples per waypoint interval.
SAMPLES_PER_INTERVAL = 16


def path_spline(waypoints: np.ndarray) -> CubicSpline:
    """q(u) through (N, 7) waypoints (N >= 2) at their normalised chord lengths; the
    not-a-knot ends keep the path straight-ish there rather than bending it to rest
    (s(t) brings the arm to rest)."""
    q = np.asarray(waypoints, dtype=float)
    if q.ndim != 2 or q.shape[1] != 7:
        raise TrajectoryError(f"sweep waypoints must be (N, 7) joint angles, got shape "
                              f"{q.shape}")
    if not np.isfinite(q).all():
        raise TrajectoryError("sweep waypoints contain NaN or infinite values")
    chords = np.linalg.norm(np.diff(q, axis=0), axis=1)
    if len(q) < 2 or chords.min() <= 0.0:
        raise TrajectoryError(f"a sweep needs two or more waypoints, each distinct from the "
                              f"one before; got {len(q)}"
                              + (f", waypoint {int(chords.argmin()) + 1} repeats the one "
                                 f"before" if len(q) >= 2 and chords.min() <= 0.0 else ""))
    u = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
    return CubicSpline(u, q, bc_type="not-a-knot" if len(q) > 3 else "natural")


def spline_bounds(spline: CubicSpline, limits: Limits, max_speed: float = math.inf
                  ) -> np.ndarray:
    """(v_s, a_s, j_s) keeping the joints along `spline` within `limits` (module doc),
    v_s at most `max_speed`. A third of each derivative's budget goes to each term."""
    u = np.linspace(0.0, 1.0, SAMPLES_PER_INTERVAL * (len(spline.x) - 1) + 1)
    V, A, J = (np.abs(spline(u, nu)).max(axis=0) + 1e-12 for nu in (1, 2, 3))
    v_lim, a_lim, j_lim = limits.velocity, limits.acceleration, limits.jerk
    v_s = min(np.min(v_lim / V), np.min(np.sqrt(a_lim / (2 * A))),
              np.min(np.cbrt(j_lim / (3 * J))), max_speed)
    a_s = min(np.min(a_lim / (2 * V)), np.min(j_lim / (9 * A * v_s)))
    j_s = np.min((j_lim - J * v_s ** 3 - 3 * A * v_s * a_s) / V)
    return np.array([v_s, a_s, j_s])


def image_speed_per_u(positions: np.ndarray, rotations: np.ndarray, u: np.ndarray,
                      standoff_m: float, fx: float) -> np.ndarray:
    """Image-plane speed (px per unit of u) between neighbouring camera poses along a
    path: the linear speed over the standoff plus the angular speed, times fx.
    positions (N, 3), rotations (N, 3, 3), u (N,); returns (N-1,)."""
    du = np.diff(u)
    linear = np.linalg.norm(np.diff(positions, axis=0), axis=1) / du
    relative = np.einsum("nji,njk->nik", rotations[:-1], rotations[1:])
    angular = np.linalg.norm(Rotation.from_matrix(relative).as_rotvec(), axis=1) / du
    return fx * (linear / standoff_m + angular)


def blur_speed_cap(image_speed_per_u: np.ndarray, exposure_s: float,
                   max_blur_px: float) -> float:
    """The largest ds/dt at which no point of the path smears more than `max_blur_px`
    during one exposure: blur = image speed x exposure. The speeds are chord averages,
    which miss a peak at the path's ends by about the change between neighbouring chords
    (a few % at SAMPLES_PER_INTERVAL), so the largest such change is added."""
    speed = np.asarray(image_speed_per_u, dtype=float)
    peak = float(speed.max() + (np.abs(np.diff(speed)).max() if len(speed) > 1 else 0.0)) \
        if len(speed) else 0.0
    return math.inf if peak <= 0.0 else max_blur_px / (peak * exposure_s)


@dataclass
class SweepTrajectory:
    """One continuous motion through `waypoints`, duck-typed as a `Trajectory` for the
    arm (sample, duration_s, limits, waypoints, targets_reached)."""

    waypoints: np.ndarray  # (N, 7)
    target_indices: np.ndarray  # (N,) the target at each waypoint (-1: a via pose)
    spline: CubicSpline
    profile: Profile  # ruckig's s(t), one segment
    limits: Limits

    @property
    def bounds(self) -> np.ndarray:
        """(v_s, a_s, j_s) s(t) was timed under."""
        return self.profile.bounds[0]

    @property
    def duration_s(self) -> float:
        return float(self.profile.t[0].sum())

    cycle_time_s = duration_s

    def _s(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, ds, _ = sample_profile(self.profile, np.zeros(len(t), dtype=int), t)
        return np.clip(s, 0.0, 1.0), ds

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        s, ds = self._s(np.atleast_1d(np.asarray(t, dtype=float)))
        q = self.spline(s)
        q = np.where((s == 1.0)[:, None], self.waypoints[-1], q)  # exactly at the end
        return q, self.spline(s, 1) * ds[:, None]

    @property
    def target_times(self) -> np.ndarray:
        """When the arm passes each target (s(t) = the target's u), by bisection on the
        monotonic s(t); the ends exactly, where s is flat (at rest) and bisection would
        stop a rounding early."""
        u = self.spline.x[self.target_indices >= 0]
        lo, hi = np.zeros(len(u)), np.full(len(u), self.duration_s)
        for _ in range(50):
            mid = (lo + hi) / 2
            below = self._s(mid)[0] < u
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
        return np.where(u <= 0.0, 0.0, np.where(u >= 1.0, self.duration_s, hi))

    def targets_reached(self, t: float) -> int:
        return int(np.searchsorted(self.target_times, t + 1e-9, side="right"))


def sweep_trajectory(waypoints: np.ndarray, target_indices: np.ndarray, limits: Limits,
                     max_speed: float = math.inf) -> SweepTrajectory:
    """A sweep through (N, 7) waypoints from rest to rest, ds/dt at most `max_speed`."""
    spline = path_spline(waypoints)
    if len(target_indices) != len(waypoints):
        raise TrajectoryError(f"a sweep names a target (or -1) per waypoint: "
                              f"{len(target_indices)} for {len(waypoints)} waypoints")
    if not max_speed > 0.0:
        raise TrajectoryError(f"a sweep's speed cap must be positive, got {max_speed}")
    bounds = spline_bounds(spline, limits, max_speed)
    # segment_profile times a line dq under joint limits; a unit "joint" with the bounds
    # as its limits makes it time s itself
    unit = Limits(np.full(7, bounds[0]), np.full(7, bounds[1]), np.full(7, bounds[2]))
    phases = segment_profile(np.ones(7), unit)[:5]
    profile = Profile(*(np.array([row]) for row in phases), bounds=np.array([bounds]))
    return SweepTrajectory(np.asarray(waypoints, dtype=float), np.asarray(target_indices),
                           spline, profile, limits)


@dataclass(frozen=True)
class BlurLimit:
    """What caps a sweep's camera speed: at most `max_blur_px` of smear during one
    `exposure_s` on a surface `standoff_m` away, with focal length `fx` (px)."""

    standoff_m: float
    fx: float
    exposure_s: float
    max_blur_px: float

    @classmethod
    def of(cls, config: Any) -> BlurLimit:
        """shots.max_blur_px at shots.exposure_ms, the surface pipeline.z_offset away."""
        from common.camera import intrinsics

        return cls(config.pipeline.z_offset, float(intrinsics(config.camera)[0][0, 0]),
                   config.shots.exposure_ms * 1e-3, config.shots.max_blur_px)


def blur_capped_sweep(waypoints: np.ndarray, target_indices: np.ndarray, limits: Limits,
                      camera_fk: Callable[[np.ndarray], np.ndarray], blur: BlurLimit
                      ) -> SweepTrajectory:
    """The sweep through `waypoints`, ds/dt capped so that the camera (its world pose
    `camera_fk(q)`, 4 x 4) smears within `blur`; the image speed is taken on
    SAMPLES_PER_INTERVAL poses per waypoint interval."""
    spline = path_spline(waypoints)
    u = np.linspace(0.0, 1.0, SAMPLES_PER_INTERVAL * (len(spline.x) - 1) + 1)
    T = np.array([camera_fk(q) for q in spline(u)])
    speed = image_speed_per_u(T[:, :3, 3], T[:, :3, :3], u, blur.standoff_m, blur.fx)
    cap = blur_speed_cap(speed, blur.exposure_s, blur.max_blur_px)
    return sweep_trajectory(waypoints, target_indices, limits, cap)


def swept_cycle_s(trajectory: Trajectory, profile_ids: np.ndarray,
                  sweep: Callable[[np.ndarray, np.ndarray], SweepTrajectory]) -> float:
    """A stops plan's cycle when each profile's run of targets is swept (`sweep` makes
    the sweep through a run's waypoints and ids): the moves and dwells inside each run
    are replaced by its sweep; the moves to a run's first target, and between profiles,
    stay rest-to-rest, as the session executes them."""
    ids = trajectory.target_indices
    cycle = trajectory.cycle_time_s
    for first, last in profile_runs(ids, profile_ids):
        inside = slice(first + 1, last + 1)  # the segments arriving after the first
        cycle -= float(trajectory.durations[inside].sum()) + trajectory.dwell_s * float(
            (ids[inside] >= 0).sum())
        cycle += sweep(trajectory.waypoints[first + 1:last + 2],
                       ids[first:last + 1]).duration_s
    return cycle


def pass_times(times: np.ndarray, q: np.ndarray, targets_q: np.ndarray) -> np.ndarray:
    """When a measured joint history (times (N,), q (N, 7), N >= 2) came nearest each
    target configuration (M, 7), refined between samples: on whichever chord either side
    of the nearest sample passes nearer the target."""
    d = np.linalg.norm(q[None] - targets_q[:, None], axis=2)  # (M, N)
    nearest = d.argmin(axis=1)
    best_t, best_d = np.zeros(len(targets_q)), np.full(len(targets_q), np.inf)
    for k in (np.maximum(nearest - 1, 0), np.minimum(nearest, len(times) - 2)):
        chord = q[k + 1] - q[k]
        f = np.clip(np.einsum("mj,mj->m", targets_q - q[k], chord) / np.maximum(
            np.einsum("mj,mj->m", chord, chord), 1e-18), 0.0, 1.0)
        gap = np.linalg.norm(q[k] + f[:, None] * chord - targets_q, axis=1)
        nearer = gap < best_d
        best_t = np.where(nearer, times[k] + f * (times[k + 1] - times[k]), best_t)
        best_d = np.where(nearer, gap, best_d)
    return best_t


def nearest_frames(frame_times: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """The index of the frame stamped nearest each wanted time (frame_times sorted)."""
    i = np.clip(np.searchsorted(frame_times, wanted), 1, len(frame_times) - 1)
    return np.where(np.abs(frame_times[i - 1] - wanted) <= np.abs(frame_times[i] - wanted),
                    i - 1, i)


def interpolate_joints(times: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Joint positions at times t, linear between the history's samples (M, 7)."""
    i = np.clip(np.searchsorted(times, t), 1, len(times) - 1)
    f = np.clip((t - times[i - 1]) / np.maximum(times[i] - times[i - 1], 1e-12), 0.0, 1.0)
    return q[i - 1] + f[:, None] * (q[i] - q[i - 1])


def profile_runs(ids: np.ndarray, profile_ids: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) positions in a plan's waypoint ids (-1: a via pose) of each run of
    two or more consecutive targets on one profile: what a sweep goes through."""
    arrivals = np.flatnonzero(ids >= 0)
    profiles = np.asarray(profile_ids)[ids[arrivals]]
    breaks = np.flatnonzero(np.diff(profiles) != 0) + 1
    return [(int(run[0]), int(run[-1])) for run in np.split(arrivals, breaks) if len(run) > 1]
