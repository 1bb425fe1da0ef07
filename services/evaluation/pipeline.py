"""The whole inspection pipeline in one process, in simulation, scored against the truth.

scene -> simulated frames at the start pose -> merged cloud (sampler) -> clusters
(profiler) -> the survey (views, frames at each, fused with the capture; `[survey]`) ->
clusters and profiles (profiler) -> targets (Algorithm 2) -> IK and trajectory (motion) -> scores
(`score.score_path`). The stages are the services' own plain functions, called directly
(no bus), so an evaluation measures the algorithms and not the transport.

Runs differ only by the noise seed (`seed + run index`) and the strobe phase that seed
draws: the scene, the start pose and the parameters are the same.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.config import Config
from common.pipeline import PerceptionError, Timings
from common.robot import CAMERA_FRAME, max_joint_jump_in_profile
from common.scene import Scene, load_scene
from services.camera.noise import NoiseModel
from services.camera.sim import SimulatedCamera, noise_config
from services.evaluation.score import (
    CameraModel,
    Coverage,
    SurfaceScorer,
    as_transforms,
    start_camera_transform,
    stats,
)
from services.motion.collision import CollisionChecker, obstacles_from_scene
from services.motion.ik import IkSettings, IkSolver
from services.motion.plan import plan_path
from services.motion.sweep import BlurLimit, blur_capped_sweep, swept_cycle_s
from services.motion.trajectory import Limits
from services.profiler.pipeline import ClusterResult, object_surface, process_cloud, profile
from services.profiler.profiles import parse_mode
from services.profiler.survey import SurveyCloud, clusters_on, fuse_survey, new_views
from services.sampler.pipeline import Sample, frame_cloud, merge_samples
from services.targets.generate import TargetParams
from services.targets.views import make_targets

log = logging.getLogger(__name__)

STAGES = ("capture", "perception", "survey", "targets", "ik", "total")


class EvaluationError(ValueError):
    """A run that cannot be evaluated (bad mode, start pose, or a stage found nothing)."""


@dataclass
class RunResult:
    """One run: the counts of each stage, the plan's figures and its scores."""

    run: int
    seed: int
    cloud_points: int  # merged cloud of the s frames, before voxelising
    object_points: int  # the selected object cluster(s), voxelised
    profile_points: int
    targets: int
    stops: int  # reachable targets: where the arm stops for a shot
    reachable_fraction: float
    max_joint_jump_rad: float  # between any two neighbouring visited targets
    max_joint_jump_in_profile_rad: float  # between neighbours of one profile
    cycle_time_s: float
    # shots.execution sweep: each profile's run of targets one continuous motion
    sweep_cycle_time_s: float
    path_length_m: float
    sampling_time_s: float  # (s - 1) / fps of frame arrival + the sampler's processing
    normal_errors_deg: np.ndarray  # reachable targets, at the camera pose IK reached
    standoff_errors_mm: np.ndarray  # the same targets whose axis hits the object
    axis_misses: int
    axis_from_behind: int
    coverage: float  # of the start view's visible surface, by the reachable targets
    object_coverage: float  # of the object's inspectable surface, by the reachable targets
    planned_normal_errors_deg: np.ndarray  # every target, at its planned pose
    unreachable: list[dict[str, Any]]  # {target, reason} per unreachable target
    planned_poses: np.ndarray  # T_world_camera per target, as planned
    reached_poses: np.ndarray  # T_world_camera per reachable target, FK of its IK solution
    coverage_detail: Coverage  # the surface samples, which were inspected, which can be
    timings_ms: dict[str, float]
    strobe_lit_frames: int = 0
    survey_views: int = 0  # views captured by the survey (0: none, or [survey] disabled)

    def summary(self) -> dict[str, Any]:
        arrays = ("normal_errors_deg", "standoff_errors_mm", "planned_normal_errors_deg",
                  "planned_poses", "reached_poses", "coverage_detail")
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in arrays}
        out["timings_ms"] = dict(self.timings_ms)
        return out


@dataclass
class Evaluator:
    """The fixed parts of an evaluation (scene, camera, solver), reused over runs."""

    scene: Scene
    config: Config
    mode: str
    samples: int
    occlude_robot: bool = True
    coverage_samples: int = 20000
    camera: SimulatedCamera = field(init=False)
    solver: IkSolver = field(init=False)
    q_start: np.ndarray = field(init=False)
    T_start_camera: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        try:
            parse_mode(self.mode)
        except ValueError as exc:
            raise EvaluationError(str(exc)) from None
        if self.samples < 1:
            raise EvaluationError(f"samples must be at least 1, got {self.samples}")
        start = self.scene.start_pose
        if start not in self.config.start_poses:
            raise EvaluationError(f"scene {self.scene.name}: start pose {start!r} is not one of "
                                  f"{', '.join(sorted(self.config.start_poses))}")
        t0 = time.perf_counter()
        self.q_start = np.array(self.config.start_poses[start].joints, dtype=float)
        self.camera = SimulatedCamera(self.scene, self.config.camera,
                                      occlude_robot=self.occlude_robot)
        self.T_start_camera = start_camera_transform(self.q_start)
        motion = self.config.motion
        collision = (CollisionChecker(obstacles_from_scene(self.scene))
                     if motion.check_collisions else None)
        self.solver = IkSolver(IkSettings.from_config(motion), collision=collision)
        self.limits = Limits.scaled(motion.velocity_scale, motion.acceleration_scale)
        self.target_params = TargetParams.from_config(self.config.pipeline)
        pipeline = self.config.pipeline
        self.score_camera = CameraModel.default(
            self.config.camera, depth_min_m=self.config.camera.depth_min_m,
            depth_max_m=pipeline.depth_trunc + pipeline.manual_offset)
        self.scorer = SurfaceScorer(self.scene.object_mesh(),
                                    [o.mesh for o in self.scene.objects if o.role != "object"],
                                    floor_z=0.0 if self.scene.ground else None)
        log.info("scene %s: %d objects, start pose %s, mode %s, s = %d, ready in %.0f ms",
                 self.scene.name, len(self.scene.objects), start, self.mode, self.samples,
                 1e3 * (time.perf_counter() - t0))

    def capture(self, seed: int) -> tuple[list, int]:
        """s frames at the start pose, `1/fps` apart, with the run's noise seed; the
        strobe phase at the first frame is drawn from the same seed."""
        self.camera.noise = NoiseModel(
            dataclasses.replace(noise_config(self.config.camera, self.scene.noise), seed=seed),
            self.camera.width, self.camera.height, float(self.camera.K[0, 0]))
        stamp0 = 1000.0 + np.random.default_rng(seed).uniform(0.0, 1.0)
        fps = self.config.camera.fps
        frames, lit = [], 0
        for i in range(self.samples):
            frames.append(self.camera.render(self.q_start, seq=i, stamp=stamp0 + i / fps))
            lit += int(self.camera.stats.noise.strobe_lit)
        return frames, lit

    def survey_views(self, merged: Sample, clusters: ClusterResult, chosen: list[int]
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The joints and camera positions and axes ((V, 7), (V, 6)) of the survey's
        reachable views of the `chosen` clusters (the views strategy at `survey.standoff`),
        in tour order."""
        params, cfg = self.config.pipeline, self.config.survey
        none = np.zeros((0, 7)), np.zeros((0, 6))
        profiles, _ = profile(clusters, self.mode, chosen, params)
        if not profiles:
            return none
        views = make_targets(
            np.concatenate([p.points for p in profiles]),
            np.concatenate([p.normals for p in profiles]),
            np.concatenate([np.full(len(p.points), i, np.int32) for i, p in enumerate(profiles)]),
            dataclasses.replace(self.target_params, strategy="views", z_offset=cfg.standoff),
            self.score_camera, self.config.inspection, merged.viewpoint,
            self.config.motion.free_roll, object_surface(clusters, chosen, params))
        if not len(views):
            return none
        planned = plan_path(self.solver, "eval-survey", views.camera_poses, self.q_start,
                            self.limits, "camera", self.config.motion.free_roll,
                            self.config.motion.unreachable_policy, 0.0, views.profile_ids)
        reach = np.flatnonzero(planned.ik.reachable)
        T = as_transforms(views.camera_poses[reach])
        return planned.ik.q[reach], np.hstack([T[:, :3, 3], T[:, :3, 2]])

    def survey(self, merged: Sample, clusters: ClusterResult, stamp: float
               ) -> tuple[ClusterResult, list[int], int]:
        """The session's survey step (`[survey]`): `survey.passes` rounds, each planning its
        views on the last round's fused cloud (the first on the capture) and visiting
        those not already seen (`new_views`), s frames at each; every view so far fused
        with the first capture, ranked on the last cloud's normals, and clustered again.
        Returns the fused clusters, the object's clusters among them and the views
        captured (the arm then moves back to the start pose: the path is planned from
        there)."""
        params, cfg = self.config.pipeline, self.config.survey
        fps, timings = self.config.camera.fps, Timings()
        capture = SurveyCloud.of(merged.points, merged.viewpoint, merged.view_axis,
                                 params.spacing)
        first_object = clusters.points[np.isin(clusters.labels, clusters.selected)]
        seen: list[SurveyCloud] = []
        visited = np.zeros((0, 6))
        current, chosen, used = clusters, list(clusters.selected), 0
        for _ in range(cfg.passes):
            try:
                joints, views = self.survey_views(merged, current, chosen)
            except PerceptionError as exc:  # as the session does: the last cloud stands
                log.warning("no survey views (%s); keeping the cloud before", exc)
                break
            fresh = new_views(views, visited)[:max(cfg.max_views - len(visited), 0)]
            if not len(fresh):
                break
            visited = np.vstack([visited, views[fresh]])
            for q in joints[fresh]:
                frames = [self.camera.render(q, seq=k, stamp=stamp + len(seen) + k / fps)
                          for k in range(self.samples)]
                try:
                    view = merge_samples(frames, [frame_cloud(f, params, timings)
                                                  for f in frames], params, timings)
                except PerceptionError:  # nothing there for this view: the capture's stay
                    continue
                seen.append(SurveyCloud.of(view.points, view.viewpoint, view.view_axis,
                                           params.spacing))
            if not seen:
                break
            points, weights, _ = fuse_survey(capture, seen, current.points, current.normals,
                                             params.spacing, self.config.camera.noise)
            try:
                fused = process_cloud(points, merged.viewpoint, merged.view_axis, params,
                                      weights=weights, visible=True)
            except PerceptionError as exc:
                log.warning("the fusion failed (%s); keeping the cloud before it", exc)
                break
            found = clusters_on(first_object, fused.points, fused.labels, params.eps)
            if not found:  # as the session does: the last cloud that had the object stands
                log.warning("the fused cloud has no cluster on the object chosen in the "
                            "first capture (%d clusters); keeping the cloud before it",
                            len(fused.summary.ids))
                break
            current, chosen, used = fused, found, len(seen)
        return current, chosen, used

    def _sweep(self, waypoints: np.ndarray, ids: np.ndarray):
        """The sweep the motion service would time through a profile's waypoints."""
        return blur_capped_sweep(waypoints, ids, self.limits,
                                 lambda q: self.solver.model.fk(q, CAMERA_FRAME),
                                 BlurLimit.of(self.config))

    def run(self, run: int, seed: int) -> RunResult:
        params = self.config.pipeline
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        frames, lit = self.capture(seed)
        t1 = time.perf_counter()
        sampler_timings = Timings()
        clouds = [frame_cloud(f, params, sampler_timings) for f in frames]
        merged = merge_samples(frames, clouds, params, sampler_timings)
        t_sampled = time.perf_counter()
        clusters = process_cloud(merged.points, merged.viewpoint, merged.view_axis, params)
        first, chosen, survey_views = clusters, list(clusters.selected), 0
        t_survey = time.perf_counter()
        if self.config.survey.enabled:
            clusters, chosen, survey_views = self.survey(merged, clusters,
                                                         frames[0].stamp + 1.0)
        t_survey = time.perf_counter() - t_survey
        try:
            profiles, _ = profile(clusters, self.mode, chosen, params)
        except PerceptionError as exc:  # as the session does: the first capture instead
            if clusters is first:
                raise
            log.warning("the survey's fused cloud gave no profiles (%s); profiling the "
                        "first capture", exc)
            clusters, chosen = first, list(first.selected)
            profiles, _ = profile(clusters, self.mode, chosen, params)
        t2 = time.perf_counter()
        object_points = int(np.isin(clusters.labels, chosen).sum())
        if not profiles:
            raise EvaluationError(f"run {run}: no profile in mode {self.mode} "
                                  f"({object_points} object points)")
        points = np.concatenate([p.points for p in profiles])
        normals = np.concatenate([p.normals for p in profiles])
        ids = np.concatenate([np.full(len(p.points), i, np.int32) for i, p in enumerate(profiles)])
        targets = make_targets(points, normals, ids, self.target_params, self.score_camera,
                               self.config.inspection, merged.viewpoint,
                               self.config.motion.free_roll,
                               object_surface(clusters, chosen, params))
        t3 = time.perf_counter()
        reached = np.zeros((0, 4, 4))
        unreachable: list[dict[str, Any]] = []
        if len(targets):
            planned = plan_path(self.solver, f"eval-{run}", targets.camera_poses, self.q_start,
                                self.limits, "camera", self.config.motion.free_roll,
                                self.config.motion.unreachable_policy, params.tgt_motion_delay,
                                targets.profile_ids)
            reachable = planned.ik.success_rate
            jump, cycle = planned.message.max_joint_jump_rad, planned.message.cycle_time_s
            sweep_cycle = cycle if planned.trajectory is None else swept_cycle_s(
                planned.trajectory, targets.profile_ids, self._sweep)
            visited = np.flatnonzero(planned.ik.reachable)
            jump_in_profile = max_joint_jump_in_profile(planned.ik.q, planned.ik.reachable,
                                                        targets.profile_ids)
            # what the camera really looks at: FK of the solved joints, roll included
            reached = np.array([self.solver.model.fk(planned.ik.q[i], CAMERA_FRAME)
                                for i in visited]).reshape(-1, 4, 4)
            unreachable = [{"target": int(i), "reason": planned.ik.reasons[i]}
                           for i in np.flatnonzero(~planned.ik.reachable)]
        else:
            reachable, jump, cycle, jump_in_profile = 0.0, 0.0, 0.0, 0.0
            sweep_cycle = 0.0
        t4 = time.perf_counter()
        timings = {"capture": 1e3 * (t1 - t0), "perception": 1e3 * (t2 - t1 - t_survey),
                   "survey": 1e3 * t_survey,
                   "targets": 1e3 * (t3 - t2), "ik": 1e3 * (t4 - t3),
                   "total": 1e3 * (t4 - t0)}
        # score_path's figures, from one scorer kept over the runs (the truth is fixed)
        errors = self.scorer.axis_errors(reached, params.z_offset)
        planned_errors = self.scorer.axis_errors(targets.camera_poses, params.z_offset)
        coverage = self.scorer.coverage(reached, self.T_start_camera, params.z_offset,
                                        self.score_camera, self.config.inspection,
                                        self.coverage_samples, seed)
        timings["score"] = 1e3 * (time.perf_counter() - t4)
        return RunResult(
            run=run, seed=seed, cloud_points=len(merged.points), object_points=object_points,
            profile_points=len(points), targets=len(targets), stops=len(reached),
            reachable_fraction=reachable,
            max_joint_jump_rad=jump, max_joint_jump_in_profile_rad=jump_in_profile,
            cycle_time_s=cycle, sweep_cycle_time_s=sweep_cycle, path_length_m=targets.path_length_m
            if len(targets) > 1 else 0.0,
            sampling_time_s=(self.samples - 1) / self.config.camera.fps + (t_sampled - t1),
            normal_errors_deg=errors.normal_error_deg,
            standoff_errors_mm=errors.standoff_error_mm[errors.hit],
            axis_misses=int((~errors.hit).sum()), axis_from_behind=int(errors.from_behind.sum()),
            coverage=coverage.fraction, object_coverage=coverage.object_fraction,
            planned_normal_errors_deg=planned_errors.normal_error_deg, unreachable=unreachable,
            planned_poses=as_transforms(targets.camera_poses), reached_poses=reached,
            coverage_detail=coverage,
            timings_ms=timings, strobe_lit_frames=lit, survey_views=survey_views)


def evaluate(scene: str | Scene, config: Config, mode: str | None = None,
             samples: int | None = None, runs: int = 1, seed: int = 0,
             progress: Callable[[str], None] | None = None,
             occlude_robot: bool = True) -> tuple[dict[str, Any], list[RunResult]]:
    """Run the pipeline `runs` times (noise seeds seed, seed+1, ...) and summarise.

    Per-target errors are pooled over all runs; coverage, reachable fraction, joint jump,
    cycle time and path length are means over runs; timings are medians over runs.
    """
    if runs < 1:
        raise EvaluationError(f"runs must be at least 1, got {runs}")
    if isinstance(scene, str):
        scene = load_scene(scene)
    mode = mode or config.pipeline.profile_mode
    samples = samples or config.pipeline.samples
    evaluator = Evaluator(scene, config, mode, samples, occlude_robot=occlude_robot)
    results: list[RunResult] = []
    for i in range(runs):
        r = evaluator.run(i, seed + i)
        results.append(r)
        if progress is not None:
            t = r.timings_ms
            progress(f"[eval] {scene.name} run {i + 1}/{runs} (seed {r.seed}): "
                     f"{r.cloud_points} cloud points, {r.object_points} object points, "
                     f"{r.profile_points} profile points, {r.targets} targets, "
                     f"{r.reachable_fraction:.0%} reachable, coverage {r.coverage:.2f} "
                     f"(object {r.object_coverage:.2f}); "
                     f"capture {t['capture']:.0f} ms, perception {t['perception']:.0f} ms, "
                     f"survey {t['survey']:.0f} ms ({r.survey_views} views), "
                     f"targets {t['targets']:.0f} ms, IK {t['ik']:.0f} ms, "
                     f"score {t['score']:.0f} ms")
    return summarise(scene, config, mode, samples, seed, evaluator, results), results


def summarise(scene: Scene, config: Config, mode: str, samples: int, seed: int,
              evaluator: Evaluator, results: list[RunResult]) -> dict[str, Any]:
    """OUT.json of `surfpath eval`: the keys issue 9 lists, then the context."""
    normal = np.concatenate([r.normal_errors_deg for r in results])
    standoff = np.concatenate([r.standoff_errors_mm for r in results])
    planned_normal = np.concatenate([r.planned_normal_errors_deg for r in results])

    def mean(name: str) -> float:
        return float(np.mean([getattr(r, name) for r in results]))

    timings = {k: float(np.median([r.timings_ms[k] for r in results]))
               for k in (*STAGES, "score")}
    return {
        "strategy": config.pipeline.strategy,
        "targets": results[-1].targets,
        "stops": mean("stops"),
        "reachable_fraction": mean("reachable_fraction"),
        "normal_error_deg": stats(normal),
        "standoff_error_mm": stats(standoff),
        "coverage": mean("coverage"),
        "object_coverage": mean("object_coverage"),
        "max_joint_jump_rad": mean("max_joint_jump_rad"),
        "max_joint_jump_in_profile_rad": mean("max_joint_jump_in_profile_rad"),
        "cycle_time_s": mean("cycle_time_s"),
        "sweep_cycle_time_s": mean("sweep_cycle_time_s"),
        "path_length_m": mean("path_length_m"),
        "runs": [r.targets for r in results],
        "timings_ms": timings,
        "axis_misses": int(sum(r.axis_misses for r in results)),
        "axis_from_behind": int(sum(r.axis_from_behind for r in results)),
        "planned_normal_error_deg": stats(planned_normal),
        "inspection": dataclasses.asdict(config.inspection),
        "scene": str(scene.path),
        "mode": mode,
        "samples": samples,
        "seed": seed,
        "z_offset": config.pipeline.z_offset,
        "per_run": [r.summary() for r in results],
    }
