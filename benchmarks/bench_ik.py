"""Planning throughput: the checked motion plan of a shipped scene's targets, as the motion
service makes it, at the default configuration.

Headline `plan_targets_per_s`: the default scene's targets as the pipeline plans them
(simulated frames at the scene's start pose, the sampler, profiler and targets stages at
the default configuration: mode `pipeline.profile_mode`, s = `pipeline.samples`), planned
by `services.motion.plan.plan_path` exactly as the motion service's IK query runs it: IK
with `motion.free_roll`, each target checked against the Panda, the D435 and the scene's
meshes (the service's `CollisionChecker` of `camera.scene`), every move between
consecutive targets swept, then the trajectory. Targets per second of wall time, median of
repeats on one solver (as the service keeps one), the first (cold) plan reported apart.
The same for the demo's mode (`multi-x`, s = 5), a longer path.

Details, labelled as such: IK alone (fixed roll, no scene, no move checks) on a synthetic
200-pose wave-sheet profile 2.5 mm apart, which is not what a user waits on; the free-roll
reach gain; the move sweep between the planned targets with the scene present, against
checking every 0.05 rad of one joint only.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from common.config import Config, load_config
from common.geometry import matrix_to_pose7
from common.pipeline import Timings
from common.robot import CAMERA_FRAME, joint_limits
from common.scene import load_scene
from services.motion.collision import SEGMENT_STEP_RAD, CollisionChecker, load_scene_obstacles
from services.motion.fixtures import wave_sheet_path
from services.motion.ik import IkSettings, IkSolver
from services.motion.plan import plan_path
from services.motion.trajectory import Limits
from services.profiler.pipeline import process_cloud, profile
from services.sampler.pipeline import frame_cloud, merge_samples
from services.targets.generate import TargetParams, plan_targets

DEMO = ("multi-x", 5)  # the demo's mode and samples: a path of a few hundred targets


def scene_targets(config: Config, scene_name: str, mode: str,
                  samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) camera poses of the targets the pipeline plans for a scene at its start pose,
    and (N,) the profile each belongs to."""
    from services.camera.sim import SimulatedCamera

    scene = load_scene(scene_name)
    q = np.array(config.start_poses[scene.start_pose].joints)
    camera = SimulatedCamera(scene, config.camera)
    fps = config.camera.fps
    frames = [camera.render(q, seq=i, stamp=1000.0 + i / fps) for i in range(samples)]
    params = config.pipeline
    timings = Timings()
    merged = merge_samples(frames, [frame_cloud(f, params, timings) for f in frames], params,
                           timings)
    clusters = process_cloud(merged.points, merged.viewpoint, merged.view_axis, params)
    profiles, _ = profile(clusters, mode, [], params)
    if not profiles:
        raise RuntimeError(f"scene {scene_name}: no profile in mode {mode}")
    points = np.concatenate([p.points for p in profiles])
    normals = np.concatenate([p.normals for p in profiles])
    ids = np.concatenate([np.full(len(p.points), i, np.int32) for i, p in enumerate(profiles)])
    targets = plan_targets(points, normals, ids, TargetParams.from_config(params))
    if len(targets) < 2:
        raise RuntimeError(f"scene {scene_name}: {len(targets)} targets in mode {mode}")
    return targets.camera_poses, targets.profile_ids


def plan_figures(config: Config, scene_name: str, poses: np.ndarray, profile_ids: np.ndarray,
                 repeats: int) -> dict:
    """Plan `poses` (of profiles `profile_ids`) from the scene's start pose as the motion
    service does, `repeats` times."""
    motion = config.motion
    checker = CollisionChecker(load_scene_obstacles(scene_name)) if motion.check_collisions \
        else None
    solver = IkSolver(IkSettings.from_config(motion), collision=checker)
    limits = Limits.scaled(motion.velocity_scale, motion.acceleration_scale)
    q_start = np.array(config.start_poses[load_scene(scene_name).start_pose].joints)

    def once(i: int):
        t0 = time.perf_counter()
        planned = plan_path(solver, f"bench-{i}", poses, q_start, limits, "camera",
                            motion.free_roll, motion.unreachable_policy,
                            config.pipeline.tgt_motion_delay, profile_ids)
        return time.perf_counter() - t0, planned

    cold_s, planned = once(-1)
    walls, stages = [], {}
    for i in range(repeats):
        wall, planned = once(i)
        walls.append(wall)
        for k, v in planned.message.timings_ms.items():
            stages.setdefault(k, []).append(v)
    rates = len(poses) / np.array(walls)
    msg = planned.message
    spacing = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)
    out = {"targets": len(poses), "repeats": repeats,
           "targets_per_s_median": round(float(np.median(rates)), 1),
           "targets_per_s_p5": round(float(np.percentile(rates, 5)), 1),
           "plan_ms_median": round(float(np.median(walls)) * 1e3, 1),
           "cold_plan_ms": round(cold_s * 1e3, 1),
           "stages_ms_median": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
           "reachable_fraction": round(float(msg.reachable.mean()), 3),
           "target_spacing_mm_median": round(float(np.median(spacing)) * 1e3, 1),
           "free_roll": motion.free_roll, "scene_obstacles": len(checker.obstacles)
           if checker else 0, "cycle_time_s": round(msg.cycle_time_s, 2)}
    if checker is not None:
        q = msg.q[msg.reachable]
        # the plan's first move, from the start pose: long, so swept in many configurations
        before, t0 = checker.checks, time.perf_counter()
        checker.segment_reason(q_start, q[0])
        out["approach_sweep"] = {"ms": round((time.perf_counter() - t0) * 1e3, 2),
                                 "configs": checker.checks - before}
        out["move_sweep"] = _move_checks(checker, q)
    return out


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
            "poses_per_s_p5": float(np.percentile(rates, 5)),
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


def ik_only_figures(config: Config, quick: bool) -> dict:
    """IK alone on a synthetic 2.5 mm wave-sheet path: no scene, no move checks, no
    trajectory (a detail: not what a user waits on), and (not with `quick`) the reach
    free roll gains."""
    seed = np.array(config.start_poses["down_med"].joints)
    solver = IkSolver(IkSettings.from_config(config.motion))
    repeats = 2 if quick else 10
    path = wave_sheet_path(200)
    solver.solve_path(path[:10], "camera", seed)  # warm the solvers
    out: dict = {"path_poses": len(path), "repeats": repeats,
                 "fixed_roll_no_scene": _rates(solver, path, seed, False, repeats),
                 "free_roll_no_scene": _rates(solver, path, seed, True, repeats)}
    if quick:
        return out
    far = []
    for dx in np.linspace(0.0, 0.35, 15):
        moved = path[::4].copy()
        moved[:, 0] += dx
        far.append(moved)
    for name, poses in (("reach_sweep", np.vstack(far)),
                        ("random_rolled", _rolled_poses(solver, 200))):
        fixed = solver.solve_path(poses, "camera", seed, False)
        free = solver.solve_path(poses, "camera", seed, True)
        out[name] = {"poses": len(poses), "success_fixed_roll": fixed.success_rate,
                     "success_free_roll": free.success_rate,
                     "gain_points": free.success_rate - fixed.success_rate}
    return out


def _move_checks(checker: CollisionChecker, q: np.ndarray) -> dict:
    """The moves between consecutive planned targets, the scene present: swept checks
    against checks every SEGMENT_STEP_RAD on a joint only (the baseline, which a thin
    object can slip past)."""
    moves = list(zip(q[:-1], q[1:]))
    if not moves:
        raise RuntimeError("fewer than two reachable targets: no move to check")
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
    return {"moves": len(moves), "swept_ms_per_move": round(swept_s / len(moves) * 1e3, 3),
            "configs_per_move_swept": round(swept / len(moves), 2),
            "joint_step_only_ms_per_move": round(joint_step_s / len(moves) * 1e3, 3),
            "configs_per_move_joint_step_only": round((checker.checks - before) / len(moves), 2)}


def run(quick: bool = False) -> dict:
    config = load_config(env={})
    scene = config.camera.scene
    repeats = 3 if quick else 10
    mode, samples = config.pipeline.profile_mode, config.pipeline.samples
    default = plan_figures(config, scene, *scene_targets(config, scene, mode, samples), repeats)
    figures: dict = {"scene": scene, "default": {"mode": mode, "samples": samples, **default}}
    if not quick:
        demo = scene_targets(config, scene, *DEMO)
        figures["demo_mode"] = {"mode": DEMO[0], "samples": DEMO[1],
                                **plan_figures(config, scene, *demo, max(3, repeats // 2))}
    figures["ik_only_detail"] = ik_only_figures(config, quick)
    # Headlines for benchmarks/run_all.py
    figures["plan_targets_per_s"] = default["targets_per_s_median"]
    figures["move_sweep_ms_per_move"] = default["move_sweep"]["swept_ms_per_move"]
    return figures


def main() -> int:
    figures = run("--quick" in sys.argv)
    print(json.dumps(figures, indent=2))
    d = figures["default"]
    print(f"checked plan of the {figures['scene']} scene's {d['targets']} targets "
          f"({d['mode']}, s = {d['samples']}, {d['target_spacing_mm_median']:.0f} mm apart): "
          f"{d['targets_per_s_median']:.0f} targets/s ({d['plan_ms_median']:.0f} ms a plan, "
          f"cold {d['cold_plan_ms']:.0f} ms), {d['reachable_fraction']:.0%} reachable")
    mc = d["move_sweep"]
    print(f"moves between them, scene present: swept {mc['swept_ms_per_move']:.2f} ms/move "
          f"({mc['configs_per_move_swept']:.1f} configurations) against "
          f"{mc['joint_step_only_ms_per_move']:.2f} ms/move "
          f"({mc['configs_per_move_joint_step_only']:.1f}) every 0.05 rad only")
    ik = figures["ik_only_detail"]["fixed_roll_no_scene"]
    print(f"detail, IK only (fixed roll, no scene, 2.5 mm synthetic path): "
          f"{ik['poses_per_s_median']:.0f} poses/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
