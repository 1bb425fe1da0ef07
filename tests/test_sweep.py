"""Sweeps: one continuous jerk-limited motion through a profile's joint waypoints, the
camera slow enough for the blur cap; and the helpers that pick a sweep's frames."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import CAMERA_FRAME, PandaModel
from services.motion.sweep import (
    blur_speed_cap,
    image_speed_per_u,
    interpolate_joints,
    nearest_frames,
    pass_times,
    profile_runs,
    sweep_trajectory,
)
from services.motion.trajectory import Limits, TrajectoryError, build_trajectory

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def waypoints(count: int, seed: int = 0, step: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return READY + np.cumsum(rng.normal(0.0, step, (count, 7)), axis=0)


def dense(trajectory, n: int = 100_001) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.linspace(0.0, trajectory.duration_s, n)
    q, dq = trajectory.sample(t)
    return t, q, dq


@pytest.mark.parametrize("count,seed", [(2, 0), (3, 1), (6, 2), (12, 3)])
def test_a_sweep_passes_every_waypoint_and_starts_and_ends_at_rest(count, seed):
    wp = waypoints(count, seed)
    ids = np.arange(count)
    if count > 2:
        ids[count // 2] = -1  # a via pose, passed like the targets
    trajectory = sweep_trajectory(wp, ids, Limits.scaled(0.5, 0.5))
    times = trajectory.target_times
    assert len(times) == int((ids >= 0).sum()) and np.all(np.diff(times) > 0)
    q, _ = trajectory.sample(times)
    assert np.abs(q - wp[ids >= 0]).max() < 1e-9
    # the via pose lies on the path: the nearest dense sample is within a sample's step
    t, q_dense, dq = dense(trajectory)
    assert np.linalg.norm(q_dense[:, None] - wp[None], axis=2).min(axis=0).max() < 1e-3
    assert times[0] == pytest.approx(0.0, abs=1e-9)
    assert times[-1] == pytest.approx(trajectory.duration_s, abs=1e-9)
    assert np.abs(q_dense[0] - wp[0]).max() < 1e-12 and np.array_equal(q_dense[-1], wp[-1])
    assert np.abs(dq[[0, -1]]).max() < 1e-12
    # it never stops between its ends: the path speed stays positive inside
    assert (np.linalg.norm(dq[1:-1], axis=1) > 0).all()
    assert trajectory.targets_reached(-1.0) == 0
    assert trajectory.targets_reached(trajectory.duration_s) == len(times)


@pytest.mark.parametrize("scale", [0.2, 0.5, 1.0])
def test_a_sweep_stays_within_the_joint_limits_sampled_densely(scale):
    limits = Limits.scaled(scale, scale)
    trajectory = sweep_trajectory(waypoints(8, 5, 0.1), np.arange(8), limits)
    t, q, dq = dense(trajectory, 400_001)
    dt = t[1] - t[0]
    acceleration = np.diff(dq, axis=0) / dt
    jerk = np.diff(acceleration, axis=0) / dt
    assert (np.abs(dq).max(axis=0) <= limits.velocity * 1.001).all()
    assert (np.abs(acceleration).max(axis=0) <= limits.acceleration * 1.01).all()
    assert (np.abs(jerk).max(axis=0) <= limits.jerk * 1.02).all()


def test_a_sweep_along_a_gently_curved_profile_is_shorter_than_stopping_at_each_target():
    # a profile's targets lie along a line over a surface, its joints on a smooth curve;
    # a sharply zig-zagging path is timed at its sharpest bend throughout (module doc)
    limits = Limits.scaled(0.5, 0.5)
    u = np.linspace(0.0, 1.0, 10)
    wp = (READY + np.outer(u, [0.4, 0.1, -0.2, 0.15, 0.3, -0.1, 0.5])
          + 0.03 * np.sin(3 * u)[:, None])
    sweep = sweep_trajectory(wp, np.arange(10), limits)
    stops = build_trajectory(wp[0], wp[1:], limits)
    assert sweep.duration_s < 0.6 * stops.duration_s


def camera_blur_px(trajectory, t: np.ndarray, standoff: float, fx: float,
                   exposure_s: float) -> np.ndarray:
    """The smear of a frame exposed at each dense sample: image speed (px/s) x exposure."""
    panda = PandaModel()
    q, _ = trajectory.sample(t)
    T = np.array([panda.fk(x, CAMERA_FRAME) for x in q])
    return image_speed_per_u(T[:, :3, 3], T[:, :3, :3], t, standoff, fx) * exposure_s


def test_the_blur_cap_slows_the_sweep_until_the_smear_is_within_the_configured_pixels():
    limits = Limits.scaled(1.0, 1.0)
    wp = waypoints(5, 11, 0.08)
    panda = PandaModel()
    free = sweep_trajectory(wp, np.arange(5), limits)
    u = np.linspace(0.0, 1.0, 16 * 4 + 1)
    T = np.array([panda.fk(x, CAMERA_FRAME) for x in free.spline(u)])
    standoff, fx, exposure_s, max_blur = 0.25, 600.0, 5e-3, 1.0
    speed = image_speed_per_u(T[:, :3, 3], T[:, :3, :3], u, standoff, fx)
    cap = blur_speed_cap(speed, exposure_s, max_blur)
    assert cap < free.bounds[0]  # at full joint speed the camera would smear more
    capped = sweep_trajectory(wp, np.arange(5), limits, cap)
    assert capped.bounds[0] == pytest.approx(cap)
    assert capped.duration_s > free.duration_s
    t = np.linspace(0.0, capped.duration_s, 4001)
    assert camera_blur_px(capped, t, standoff, fx, exposure_s).max() <= max_blur
    assert camera_blur_px(free, np.linspace(0.0, free.duration_s, 4001), standoff, fx,
                          exposure_s).max() > max_blur
    # a camera that does not move smears nothing: no cap
    assert blur_speed_cap(np.zeros(4), exposure_s, max_blur) == np.inf


@pytest.mark.parametrize("wp,ids,cap,match", [
    (READY[None], [0], np.inf, "two or more waypoints"),
    (np.vstack([READY, READY, READY + 0.1]), [0, 1, 2], np.inf, "waypoint 1 repeats"),
    (np.vstack([READY, READY + np.nan]), [0, 1], np.inf, "NaN or infinite"),
    (np.zeros((3, 6)), [0, 1, 2], np.inf, r"\(N, 7\) joint angles, got shape \(3, 6\)"),
    (np.vstack([READY, READY + 0.1]), [0], np.inf, "1 for 2 waypoints"),
    (np.vstack([READY, READY + 0.1]), [0, 1], 0.0, "speed cap must be positive"),
])
def test_a_degenerate_sweep_is_refused_naming_what_is_wrong(wp, ids, cap, match):
    with pytest.raises(TrajectoryError, match=match):
        sweep_trajectory(np.asarray(wp), np.asarray(ids), Limits.scaled(0.5, 0.5), cap)


def test_the_frames_of_a_sweep_are_matched_to_the_targets_passing():
    times = np.linspace(0.0, 1.0, 101)
    q = np.outer(times, np.arange(1, 8))  # a straight line through joint space
    targets_q = np.outer([0.255, 0.5, 1.0], np.arange(1, 8))
    assert pass_times(times, q, targets_q) == pytest.approx([0.255, 0.5, 1.0])
    assert interpolate_joints(times, q, np.array([0.255])) == pytest.approx(targets_q[:1])
    frames = np.array([0.0, 0.1, 0.2, 0.3])
    assert nearest_frames(frames, np.array([-1.0, 0.04, 0.06, 0.29, 5.0])).tolist() == \
        [0, 0, 1, 3, 3]


def test_profile_runs_are_the_consecutive_targets_of_one_profile():
    ids = np.array([-1, 0, 1, -1, 2, 3, 4, 5])  # plan waypoint ids: -1 a via pose
    profiles = np.array([0, 0, 0, 1, 2, 2])
    # target 3 alone on profile 1 is no sweep; a via pose inside a run stays inside it
    assert profile_runs(ids, profiles) == [(1, 4), (6, 7)]
