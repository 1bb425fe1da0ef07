"""The motion service loop: IK query, motion commands, joint-state stream (see __init__)."""

from __future__ import annotations

import argparse
import collections
import logging
import threading
import time
from collections.abc import Iterator
from typing import ClassVar

import numpy as np

from common import messages as m
from common.admission import Admission
from common.bus import Bus
from common.config import Config
from common.robot import CAMERA_FRAME, joint_limits
from common.service import RequestLog, service_main
from services.motion.collision import CollisionChecker, load_scene_obstacles
from services.motion.executor import ArmBackend, ArmBusy, ArmError, FollowOutcome, SimulatedArm
from services.motion.ik import IkSettings, IkSolver
from services.motion.plan import Planned, plan_path, route, unreachable_summary
from services.motion.sweep import (
    SAMPLES_PER_INTERVAL,
    BlurLimit,
    SweepTrajectory,
    blur_capped_sweep,
    swept_cycle_s,
)
from services.motion.trajectory import Limits, Trajectory, build_trajectory

log = logging.getLogger("motion")

IDLE_HZ = 10.0
PLANS_KEPT = 32
COMMANDS_KEPT = 256


class MotionService:
    def __init__(self, bus: Bus, config: Config, arm: ArmBackend | None = None,
                 scene: str | None = None):
        self.bus, self.config = bus, config
        motion = config.motion
        self.keys = bus.keys
        t0 = time.perf_counter()
        self.collision: CollisionChecker | None = None
        if motion.check_collisions:
            scene_name = config.camera.scene if scene is None else scene
            obstacles = load_scene_obstacles(scene_name) if scene_name else []
            # Moves are swept along the path the arm takes (franky's is not the line).
            self.collision = CollisionChecker(
                obstacles, move_path=lambda q0, q1: self.arm.move_path(q0, q1))
            log.info("collision model: scene %r, %d obstacles, %d pairs", scene_name,
                     len(obstacles), self.collision.pairs)
        self.solver = IkSolver(IkSettings.from_config(motion), collision=self.collision)
        self.limits = Limits.scaled(motion.velocity_scale, motion.acceleration_scale)
        self.joint_limits = joint_limits()
        self._state_pub = bus.publisher(self.keys.joint_state, m.JointState, stream=True)
        self._plan_pub = bus.publisher(self.keys.motion_plan, m.MotionPlan)
        start = np.array(config.start_poses[config.session.start_pose].joints)
        self.arm = arm or self._connect_arm(start)
        # request id -> (plan, the sender that asked for it), oldest first
        self._plans: collections.OrderedDict[str, tuple[Planned, str]] = \
            collections.OrderedDict()
        self._plans_lock = threading.Lock()
        # A motion command sent again (its sender lost the answer) is never run twice.
        self._commands = RequestLog("motion", bus.publisher(
            self.keys.motion_result, m.MotionResult).put, COMMANDS_KEPT,
            refuse=lambda *a: self.admission.refuse(*a))
        self.admission: Admission | None = None
        self._busy = threading.Lock()
        # placo's model and the collision checker are used by the IK query, the command
        # and the motion threads: one at a time.
        self._model_lock = threading.Lock()
        self._worker: threading.Thread | None = None
        log.info("motion ready in %.0f ms: robot %s, backend %s, start pose %s",
                 (time.perf_counter() - t0) * 1e3, config.robot.model, motion.backend,
                 config.session.start_pose)

    def _connect_arm(self, start: np.ndarray) -> ArmBackend:
        motion = self.config.motion
        if motion.backend == "franky":
            from services.motion.franky_arm import FrankyArm

            return FrankyArm(motion.robot_ip, publish=self._state_pub.put,
                             rate_hz=motion.joint_state_hz, idle_hz=IDLE_HZ,
                             velocity_scale=motion.velocity_scale,
                             acceleration_scale=motion.acceleration_scale)
        return SimulatedArm(start, publish=self._state_pub.put, rate_hz=motion.joint_state_hz,
                            idle_hz=IDLE_HZ, sim_speed=motion.sim_speed)

    def start(self) -> None:
        self.ik_admission = self.bus.queryable(self.keys.ik_query, m.InspectionTargets,
                                               self._on_ik_query, admission=True).admission
        # Stop, pause and resume skip the queue: never refused, never behind a flood.
        self.admission = self.bus.commands(
            self.keys.motion_command, m.MotionCommand, self._on_command,
            urgent=lambda cmd: cmd.command in ("stop", "pause", "resume"))

    def stop(self) -> None:
        self.arm.stop()
        if self._worker is not None:
            self._worker.join(5.0)
        self.arm.close()

    # -- IK query ------------------------------------------------------------------------
    def plan(self, targets: m.InspectionTargets, sender: str = "") -> Planned:
        motion = self.config.motion
        with self._model_lock:
            planned = plan_path(self.solver, targets.request_id, targets.camera_poses,
                                self.arm.state().q, self.limits, "camera", motion.free_roll,
                                motion.unreachable_policy, self.config.pipeline.tgt_motion_delay,
                                targets.profile_ids)
        msg = planned.message
        if self.config.shots.execution == "sweep" and planned.trajectory is not None \
                and msg.reachable.any():
            msg.cycle_time_s = swept_cycle_s(planned.trajectory, targets.profile_ids,
                                             self.sweep)
        log.info("plan %s: %d/%d targets reachable, cycle %.1f s, largest joint jump %.3f rad, "
                 "IK %.1f ms", msg.request_id, int(msg.reachable.sum()), len(msg.reachable),
                 msg.cycle_time_s, msg.max_joint_jump_rad, msg.timings_ms.get("ik", 0.0))
        with self._plans_lock:
            self._plans[msg.request_id] = (planned, sender)
            self._plans.move_to_end(msg.request_id)
            if len(self._plans) > PLANS_KEPT:
                # the oldest plan of the sender holding the most goes: a client asking for
                # plans in a loop drops its own, not a session's that it still executes
                held = collections.Counter(who for _, who in self._plans.values())
                most = max(held, key=lambda who: held[who])
                del self._plans[next(rid for rid, (_, who) in self._plans.items()
                                     if who == most)]
        return planned

    def sweep(self, waypoints: np.ndarray, ids: np.ndarray) -> SweepTrajectory:
        """The sweep through `waypoints`, the camera slow enough for `shots.max_blur_px`
        at `shots.exposure_ms` on a surface `pipeline.z_offset` away."""
        with self._model_lock:
            return blur_capped_sweep(waypoints, ids, self.limits,
                                     lambda q: self.solver.model.fk(q, CAMERA_FRAME),
                                     BlurLimit.of(self.config))

    def sweep_reason(self, trajectory: SweepTrajectory) -> str:
        """Why the sweep's path collides ("" when free): the spline leaves the chords the
        plan checked, so its own chords are checked, SAMPLES_PER_INTERVAL per interval."""
        if self.collision is None:
            return ""
        u = np.linspace(0.0, 1.0, SAMPLES_PER_INTERVAL * (len(trajectory.waypoints) - 1) + 1)
        q = trajectory.spline(u)
        with self._model_lock:
            for a, b in zip(q, q[1:]):
                if reason := self.collision.segment_reason(a, b):
                    return reason
        return ""

    def _on_ik_query(self, targets: m.InspectionTargets) -> Iterator[m.MotionPlan]:
        serving = self.ik_admission.serving
        planned = self.plan(targets, serving.sender if serving is not None else "")
        self._plan_pub.put(planned.message)
        yield planned.message

    # -- commands ------------------------------------------------------------------------
    def _result(self, cmd: m.MotionCommand, status: str, reason: str = "",
                executed: int = 0, total: int = 0, outcome: FollowOutcome | None = None) -> None:
        if status in ("failed", "refused"):
            log.warning("%s %s %s: %s", cmd.command, cmd.request_id, status, reason)
        result = m.MotionResult(
            request_id=cmd.request_id, command=cmd.command, status=status,
            executed_targets=executed, total_targets=total, reason=reason)
        if outcome is not None:
            result.duration_s = outcome.duration_s
            result.failed_target = outcome.failed_target
            result.tracking_error_max_rad = outcome.tracking_error_max_rad
            result.tracking_error_rms_rad = outcome.tracking_error_rms_rad
            log.info("%s %s %s: tracking error max %.4f rad, RMS %.4f rad", cmd.command,
                     cmd.request_id, status, outcome.tracking_error_max_rad,
                     outcome.tracking_error_rms_rad)
        self._commands.answer(cmd.request_id, result)

    _NOTHING_TO: ClassVar[dict[str, str]] = {"stop": "the arm is idle", "pause": "the arm is idle",
                   "resume": "the arm is not paused", "recover": "the arm has no error"}

    def _on_command(self, cmd: m.MotionCommand) -> None:
        if cmd.command in self._NOTHING_TO:
            try:
                done = getattr(self.arm, cmd.command)()
            except ArmError as exc:
                self._result(cmd, "failed", str(exc))
                return
            if done:
                self._result(cmd, "completed")
            else:
                self._result(cmd, "refused",
                             f"nothing to {cmd.command}: {self._NOTHING_TO[cmd.command]}")
            return
        if self._commands.repeated(cmd.request_id):
            return
        if cmd.command == "execute":
            job = self._prepare_execute(cmd)
        else:
            job = self._prepare_move(cmd)
        if job is None:
            return
        if not self._busy.acquire(blocking=False):
            self._result(cmd, "refused", "the arm is busy with another motion (stop it first)")
            return
        self._worker = threading.Thread(target=self._run, args=(cmd, *job),
                                        name=f"motion:{cmd.request_id}", daemon=True)
        self._worker.start()

    def _prepare_execute(self, cmd: m.MotionCommand):
        with self._plans_lock:
            kept = self._plans.get(cmd.plan_request_id)
        planned = kept[0] if kept is not None else None
        if planned is None:
            self._result(cmd, "refused", f"no plan for request {cmd.plan_request_id!r} "
                         "(query motion/ik with the targets first)")
            return None
        ik, total = planned.ik, len(planned.ik)
        if planned.trajectory is None:
            self._result(cmd, "aborted", f"policy abort: {unreachable_summary(ik)}",
                         total=total)
            return None
        reach = np.flatnonzero(ik.reachable)
        if not len(reach):
            self._result(cmd, "refused", f"nothing to execute: {unreachable_summary(ik)}",
                         total=total)
            return None
        note = f"skipped {unreachable_summary(ik)}" if len(reach) < total else ""
        # the plan's waypoints: the targets with the via poses between them; the approach
        # from wherever the arm is now is routed at the start of the run
        ids = planned.trajectory.target_indices
        waypoints = planned.trajectory.waypoints[1:]
        arrivals = np.flatnonzero(ids >= 0)
        first, last = int(arrivals[0]), len(ids) - 1
        if cmd.sweep_from >= 0:
            if self.config.shots.execution != "sweep":
                self._result(cmd, "refused", "a sweep needs shots.execution sweep", total=total)
                return None
            if not (0 <= cmd.sweep_from < cmd.target < total and ik.reachable[cmd.sweep_from]
                    and ik.reachable[cmd.target]):
                self._result(cmd, "refused", f"no sweep from target {cmd.sweep_from} to "
                             f"{cmd.target}: both must be reachable targets of plan "
                             f"{cmd.plan_request_id!r}, in order", total=total)
                return None
            first = int(np.flatnonzero(ids == cmd.sweep_from)[0])
            last = int(np.flatnonzero(ids == cmd.target)[0])
            return ("sweep", waypoints[first:last + 1], ids[first:last + 1], total, "")
        if cmd.target >= 0:  # one target: the via poses after the target before it, then it
            if cmd.target >= total or not ik.reachable[cmd.target]:
                self._result(cmd, "refused", f"target {cmd.target} is not a reachable target "
                             f"of plan {cmd.plan_request_id!r} ({len(reach)} of {total} are)",
                             total=total)
                return None
            last = int(np.flatnonzero(ids == cmd.target)[0])
            before = arrivals[arrivals < last]
            first = int(before[-1]) + 1 if len(before) else first
            note = ""
        return ("plan", waypoints[first:last + 1], ids[first:last + 1], total, note)

    def _prepare_move(self, cmd: m.MotionCommand):
        if cmd.start_pose:
            pose = self.config.start_poses.get(cmd.start_pose)
            if pose is None:
                self._result(cmd, "refused", f"unknown start pose {cmd.start_pose!r} "
                             f"(known: {', '.join(sorted(self.config.start_poses))})")
                return None
            goal = np.array(pose.joints)
        elif cmd.q:
            goal = np.array(cmd.q, dtype=float)
            if goal.shape != (7,):
                self._result(cmd, "refused", f"q needs 7 joint angles, got {len(cmd.q)}")
                return None
        else:
            self._result(cmd, "refused", "move_to needs start_pose or q")
            return None
        lim = self.joint_limits
        outside = np.flatnonzero((goal < lim.lower) | (goal > lim.upper))
        if outside.size:
            j = int(outside[0])
            self._result(cmd, "refused", f"q[{j}] = {goal[j]:.4f} rad is outside the limits "
                         f"[{lim.lower[j]:.4f}, {lim.upper[j]:.4f}]")
            return None
        waypoints = goal[None]
        if self.collision is not None:
            with self._model_lock:
                reason = self.collision.reason(goal)
            if not reason:
                waypoints, reason = self.route(self.arm.state().q, goal)
            if reason:
                self._result(cmd, "refused", f"move to the goal collides: {reason}")
                return None
        return ("move", waypoints, np.full(len(waypoints), -1), 1, "")

    def route(self, q_from: np.ndarray, q_to: np.ndarray) -> tuple[np.ndarray, str]:
        with self._model_lock:
            return route(self.solver, self.collision, q_from, q_to)

    def _run(self, cmd: m.MotionCommand, kind: str, goals: np.ndarray, ids: np.ndarray,
             total: int, note: str) -> None:
        try:
            q_now = self.arm.state().q
            trajectory: Trajectory | SweepTrajectory
            if kind == "move":
                trajectory = build_trajectory(q_now, goals, self.limits, 0.0, ids)
            elif kind == "sweep":  # from its first target, where the arm rests
                trajectory = self.sweep(goals, ids)
                reason = self.sweep_reason(trajectory)
                if reason:
                    self._result(cmd, "refused", f"the sweep collides: {reason}", total=total)
                    return
            else:  # re-timed from where the arm is now, through the plan's solutions
                if self.collision is not None:
                    approach, reason = self.route(q_now, goals[0])
                    if reason:
                        self._result(cmd, "refused", "approach to the first target collides: "
                                     f"{reason}", total=total)
                        return
                    goals = np.vstack([approach[:-1], goals])
                    ids = np.concatenate([np.full(len(approach) - 1, -1), ids])
                trajectory = build_trajectory(q_now, goals, self.limits,
                                              self.config.pipeline.tgt_motion_delay, ids)
            log.info("%s %s: %d waypoints, %.1f s", cmd.command, cmd.request_id, len(goals),
                     trajectory.duration_s)
            outcome = self.arm.follow(trajectory)
            executed = outcome.targets_reached if kind != "move" else int(
                outcome.status == "completed")
            reason = {"completed": note, "stopped": "stopped on request"}.get(
                outcome.status, outcome.reason)
            self._result(cmd, outcome.status, reason, executed, total, outcome)
        except (ArmBusy, ValueError) as exc:
            self._result(cmd, "failed", str(exc), total=total)
        except Exception as exc:
            log.exception("motion %s failed", cmd.request_id)
            self._result(cmd, "failed", f"{type(exc).__name__}: {exc}", total=total)
        finally:
            self._busy.release()


def _factory(bus: Bus, config: Config, args: argparse.Namespace) -> MotionService:
    try:
        return MotionService(bus, config, scene=args.scene)
    except ArmError as exc:  # the arm is not there: a start-up failure, like a bad config
        raise ValueError(f"motion.backend {config.motion.backend}: {exc}") from None


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default=None,
                        help="scene for collision checks (default: camera.scene; '' for none)")


def main(argv: list[str] | None = None) -> int:
    return service_main("motion", _factory, argv, _arguments,
                        description="Arm IK, trajectories and execution (simulated or franky)")
