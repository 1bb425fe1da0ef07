"""IK throughput and success on a seeded 200-pose inspection path, with and without free roll.

Paths: one profile across a wave sheet in front of the robot at the 0.25 m standoff
(`services.motion.samples.wave_sheet_path`), solved for the camera frame from the
down_med start pose, each pose seeded from the previous one. Reach: the same profile
moved out along x until targets leave the workspace, and random reachable camera poses
with a random roll about the optical axis, where free roll gains most. Figures per run:
poses/s (median and p95 of repeats), solver steps per pose, success rate; collision
checks timed separately.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from common.config import load_config
from common.geometry import matrix_to_pose7
from common.robot import CAMERA_FRAME, joint_limits
from services.motion.collision import SEGMENT_STEP_RAD, CollisionChecker
from services.motion.ik import IkSettings, IkSolver
from services.motion.samples import wave_sheet_path


def _rates(solver: IkSolver, poses: np.ndarray, seed: np.ndarray, free_roll: bool,
           repeats: int) -> dict[str, float]:
    rates, steps, success = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = solver.solve_path(poses, "camera", seed, free_roll)
        rates.append(len(poses) / (time.perf_counter() - t0))
        steps.append(float(result.iterations.mean()))
        success.append(result.success_rate)
    return {"poses_per_s_median": float(np.median(rates)),
            "poses_per_s_p95_low": float(np.percentile(rates, 5)),
            "steps_per_pose": float(np.mean(steps)), "success_rate": float(np.mean(success))}


def _rolled_poses(solver: IkSolver, n: int) -> np.ndarray:
    """Reachable camera poses, then rolled about the optical axis by up to 180 deg."""
    rng = np.random.default_rng(5)
    lim = joint_limits()
    Q = lim.lower + rng.random((n, 7)) * (lim.upper - lim.lower)
    T = np.array([solver.model.fk(q, CAMERA_FRAME) for q in Q])
    roll = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi, (n, 1))).as_matrix()
    T[:, :3, :3] = T[:, :3, :3] @ roll
    return matrix_to_pose7(T)


def run(quick: bool = False) -> dict:
    config = load_config(env={})
    seed = np.array(config.start_poses["down_med"].joints)
    solver = IkSolver(IkSettings.from_config(config.motion))
    repeats = 3 if quick else 10
    path = wave_sheet_path(200)
    solver.solve_path(path[:10], "camera", seed)  # warm the solvers
    figures: dict = {"path_poses": len(path), "repeats": repeats}
    for free_roll in (False, True):
        key = "free_roll" if free_roll else "fixed_roll"
        figures[key] = _rates(solver, path, seed, free_roll, repeats)
    # Reach: profiles further and further out, and rolled random poses.
    far = []
    for dx in np.linspace(0.0, 0.35, 8 if quick else 15):
        moved = path[::4].copy()
        moved[:, 0] += dx
        far.append(moved)
    far_poses = np.vstack(far)
    rolled = _rolled_poses(solver, 60 if quick else 200)
    for name, poses in (("reach_sweep", far_poses), ("random_rolled", rolled)):
        fixed = solver.solve_path(poses, "camera", seed, False)
        free = solver.solve_path(poses, "camera", seed, True)
        figures[name] = {"poses": len(poses), "success_fixed_roll": fixed.success_rate,
                         "success_free_roll": free.success_rate,
                         "gain_points": free.success_rate - fixed.success_rate,
                         "poses_per_s_fixed": len(poses) / fixed.solve_time_s,
                         "poses_per_s_free": len(poses) / free.solve_time_s}
    checker = CollisionChecker()
    q = solver.solve_path(path, "camera", seed).q
    t0 = time.perf_counter()
    checker.check_many(q)
    figures["self_collision_checks_per_s"] = len(q) / (time.perf_counter() - t0)
    figures["move_checks"] = _move_checks(checker, q)
    with_checks = IkSolver(IkSettings.from_config(config.motion), collision=checker)
    figures["with_self_collision"] = _rates(with_checks, path, seed, False, repeats)
    # Headline for benchmarks/run_all.py: the seeded path, fixed roll.
    figures["ik_poses_per_s"] = figures["fixed_roll"]["poses_per_s_median"]
    figures["ik_success_rate"] = figures["fixed_roll"]["success_rate"]
    figures["ik_free_roll_gain_points"] = figures["random_rolled"]["gain_points"]
    return figures


def _move_checks(checker: CollisionChecker, q: np.ndarray) -> dict:
    """The moves between consecutive targets: swept checks against checks every
    SEGMENT_STEP_RAD on a joint only (the baseline, which a thin object can slip past)."""
    moves = list(zip(q[:-1], q[1:]))
    before = checker.checks
    t0 = time.perf_counter()
    for a, b in moves:
        checker.segment_reason(a, b)
    swept_s = time.perf_counter() - t0
    swept = checker.checks - before
    before = checker.checks
    t0 = time.perf_counter()
    for a, b in moves:
        n = int(np.ceil(np.abs(b - a).max() / SEGMENT_STEP_RAD))
        checker.check_many(a + (np.arange(1, n) / n)[:, None] * (b - a))
    joint_step_s = time.perf_counter() - t0
    return {"moves": len(moves), "swept_ms_per_move": swept_s / len(moves) * 1e3,
            "joint_step_only_ms_per_move": joint_step_s / len(moves) * 1e3,
            "configs_per_move_swept": swept / len(moves),
            "configs_per_move_joint_step_only": (checker.checks - before) / len(moves)}


def main() -> int:
    quick = "--quick" in sys.argv
    figures = run(quick)
    print(json.dumps(figures, indent=2))
    fixed, free = figures["fixed_roll"], figures["free_roll"]
    print(f"IK on a seeded {figures['path_poses']}-pose path: "
          f"{fixed['poses_per_s_median']:.0f} poses/s fixed roll "
          f"({fixed['success_rate']:.1%} solved), {free['poses_per_s_median']:.0f} poses/s "
          f"free roll ({free['success_rate']:.1%}); with self-collision checks "
          f"{figures['with_self_collision']['poses_per_s_median']:.0f} poses/s "
          "(2 shared cores: pessimistic)")
    mc = figures["move_checks"]
    print(f"moves between targets: swept {mc['swept_ms_per_move']:.2f} ms/move "
          f"({mc['configs_per_move_swept']:.1f} configurations) against "
          f"{mc['joint_step_only_ms_per_move']:.2f} ms/move "
          f"({mc['configs_per_move_joint_step_only']:.1f}) every 0.05 rad only")
    for name in ("reach_sweep", "random_rolled"):
        r = figures[name]
        print(f"{name}: {r['success_fixed_roll']:.1%} fixed roll -> "
              f"{r['success_free_roll']:.1%} free roll ({r['poses']} poses)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
