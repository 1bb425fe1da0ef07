"""The inspection session: the original's notebook flow as steps over the bus.

Manual mode: start pose -> capture s frames -> clusters (choose) -> survey (views close
to the object, fused with the capture) -> profiles -> targets -> IK check -> preview
(confirm) -> execute -> save. Auto mode repeats capture to execute
for N iterations along the object; the targets service stitches the iterations into one
path. Every step publishes a SessionStatus, so the recording holds the whole session.

A step sends its request and waits for the result through a `RequestClient`
(services/session/requests.py), which re-asks, retries and fails as the protocol says.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.bus import Bus, BusError, NoReply, Refused
from common.config import Config
from common.geometry import pose7_to_matrix
from common.robot import max_joint_jump_in_profile, profile_reconfigurations
from services.session.requests import BUSY_RETRY_S, Inbox, RequestClient, StepFailed
from services.session.shots import ShotError

log = logging.getLogger(__name__)

# The IK step may take this much longer per target than the step timeout: 20 times the
# 2.6 ms a target the benchmark measures (collision checks, retreat routes and a shared
# core take more); 1669 targets on a roll's wall took 22 s on an idle core.
IK_S_PER_TARGET = 0.05
# After a sweep ends the session waits at most this long for the next frame to arrive:
# the camera renders and sends the frame of the last target after the arm's result.
SWEEP_TAIL_S = 0.5

Asker = Callable[[str, str, list[dict[str, Any]], Any], Any]


class InspectionSession:
    """One inspection, run step by step; `status` receives every SessionStatus."""

    def __init__(self, bus: Bus, config: Config, inbox: Inbox, request_id: str,
                 status: Callable[[m.SessionStatus], None], ask: Asker,
                 cancelled: threading.Event):
        self.bus, self.config, self.inbox = bus, config, inbox
        self.request_id = request_id
        self._status, self._ask, self._cancelled = status, ask, cancelled
        self.requests = RequestClient(bus, config, inbox, cancelled, self.report)
        self.summary: dict[str, Any] = {"timings_ms": {}}
        k = bus.keys
        self._capture = bus.publisher(k.capture, m.CaptureRequest)
        self._profile = bus.publisher(k.profile_request, m.ProfileRequest)
        self._motion = bus.publisher(k.motion_command, m.MotionCommand)
        self._shot_pub = bus.publisher(k.shot, m.Shot)
        self._coverage_pub = bus.publisher(k.coverage, m.CoverageMap)
        self._last_capture: m.CaptureRequest | None = None  # the clusters step re-asks it
        self.inspection_name = f"inspection-{time.strftime('%Y%m%d-%H%M%S')}-{request_id[:8]}"
        self._folder = None  # the session's ShotFolder, made at its first execution
        self._shot_depths: list = []  # ShotDepth per shot taken, fused into the coverage map
        self._object_parts: list[tuple[np.ndarray, np.ndarray]] = []  # per capture
        self._panda = None  # forward kinematics of the measured joints
        self._coverage: m.CoverageMap | None = None  # the newest coverage map
        self._frame_sub = None  # the camera's frame stream, for sweeps
        self._frames: list | None = None  # the frames of the running sweep
        self._frames_until = np.inf  # a frame arriving after this ends the sweep's recording
        self._frame_after = threading.Event()

    # -- plumbing -------------------------------------------------------------------

    def report(self, step: str, message: str, progress: float, state: str = "running",
               **outcome: Any) -> None:
        log.info("[%s] %s", step, message)
        self._status(m.SessionStatus(request_id=self.request_id, state=state, step=step,
                                     message=message, progress=progress, outcome=outcome))

    def close(self) -> None:
        """Finish writing the shots' images (the session service calls it after a
        session, however it ended)."""
        if self._folder is not None:
            self._folder.close()

    def _timed(self, name: str, t0: float) -> float:
        ms = (time.perf_counter() - t0) * 1e3
        self.summary["timings_ms"][name] = self.summary["timings_ms"].get(name, 0.0) + ms
        return ms

    # -- steps ----------------------------------------------------------------------

    def move_to(self, start_pose: str = "", q: list[float] | None = None,
                step: str = "start_pose") -> None:
        """Move the arm to a named start pose, or to the joints `q`."""
        if q is None and start_pose not in self.config.start_poses:
            raise StepFailed(step, "session", f"unknown start pose {start_pose!r} "
                             f"(known: {', '.join(sorted(self.config.start_poses))})")
        t0 = time.perf_counter()
        cid = f"{self.request_id}-move-{uuid.uuid4().hex[:6]}"
        goal = start_pose or "the capture's joints"
        self.report(step, f"moving to {goal}", 0.05)
        move = m.MotionCommand(request_id=cid, command="move_to", start_pose=start_pose,
                               q=list(q or []), deadline_s=self.config.session.step_timeout_s)
        result = self.requests.call(step, "motion", m.MotionResult, cid,
                                    lambda: self._motion.put(move), resend=False)
        if result.status != "completed":
            raise StepFailed(step, "motion", f"move to {goal} {result.status}: "
                             f"{result.reason}")
        self._timed("move", t0)

    def capture(self, rid: str, samples: int, iteration: int) -> m.PointCloud:
        t0 = time.perf_counter()
        # the motion's result may come before the camera's frames show its end: a frame
        # posed mid-move sees the object from elsewhere
        _, why = self.inbox.settled(self.config.shots.settle_velocity_rad_s,
                                    self.config.shots.settle_timeout_s)
        if why:
            log.warning("[capture] %s; capturing anyway", why)
        self.report("capture", f"capturing {samples} frame(s)", 0.15)
        self._last_capture = m.CaptureRequest(
            request_id=rid, samples=samples, camera_id=self.config.camera.camera_id,
            session_id=self.request_id, iteration=iteration,
            deadline_s=self.config.session.step_timeout_s)
        cloud = self.requests.call("capture", "sampler", m.PointCloud, rid,
                            lambda: self._capture.put(self._last_capture))
        ms = self._timed("capture", t0)
        self.summary["frames"] = self.summary.get("frames", 0) + samples
        self.summary["points"] = self.summary.get("points", 0) + len(cloud.points)
        self.report("capture", f"merged cloud of {len(cloud.points)} points from samples "
                    f"{cloud.kept_samples} (counts {cloud.sample_counts}) in {ms:.0f} ms", 0.25,
                    points=len(cloud.points), sample_counts=cloud.sample_counts,
                    kept_samples=cloud.kept_samples)
        return cloud

    def clusters(self, rid: str, chosen: list[int] | None, interactive: bool,
                 capture_began: float) -> list[int]:
        t0 = time.perf_counter()
        # A profiler restarted since the capture began has lost the cloud: fail fast. The
        # same profiler back after a loss may have missed the cloud: the sampler sends it
        # again when asked for the same capture.
        clusters = self.requests.call("clusters", "profiler", m.Clusters, rid, lambda: None,
                               resend=False, since=capture_began,
                               again=lambda: self._capture.put(self._last_capture))
        self._timed("clusters", t0)
        choices = [{"id": int(i), "points": int(s),
                    "centroid": [round(float(c), 3) for c in cen],
                    "extent": [round(float(e), 3) for e in ext]}
                   for i, s, cen, ext in zip(clusters.ids, clusters.sizes, clusters.centroids,
                                             clusters.extents)]
        self.summary["clusters"] = len(choices)
        if not choices:
            raise StepFailed("clusters", "profiler", "no cluster found in the cloud")
        if chosen is None:
            chosen = list(clusters.selected)
            if interactive:
                answer = self._ask("clusters", "which clusters are the object?", choices, chosen)
                chosen = [int(x) for x in (answer if isinstance(answer, list) else [answer])]
        known = {c["id"] for c in choices}
        unknown = [c for c in chosen if c not in known]
        if unknown:
            raise StepFailed("clusters", "session", f"cluster ids {unknown} do not exist "
                             f"(clusters: {sorted(known)})")
        self.report("clusters", f"{len(choices)} clusters; object: {chosen}", 0.35,
                    clusters=choices, selected=chosen)
        on_object = np.isin(clusters.labels, chosen)  # the coverage map's patches
        self._object_parts.append((clusters.points[on_object], clusters.normals[on_object]))
        return chosen

    def survey(self, rid: str, mode: str, chosen: list[int], samples: int,
               iteration: int) -> tuple[str, list[int]]:
        """The survey (`[survey]`, services/profiler/survey.py): `survey.passes` rounds,
        each planning the views strategy's views at `survey.standoff` on the last round's
        fused cloud (the first on capture `rid`), capturing at each reachable one not
        already taken (`new_views`), and fusing every view so far with capture `rid`;
        returns the last fused capture's id and the clusters of it that are the chosen
        object. Nothing to survey (no views planned, none reachable, every view's capture
        failed) leaves the first capture, with a warning; a later round that finds nothing
        to add, or fails, leaves the round before it."""
        from services.camera.service import joint_positions
        from services.profiler.survey import clusters_on, new_views

        cfg = self.config
        t0 = time.perf_counter()
        state = self.inbox.joint_state
        if state is None:
            raise StepFailed("survey", "motion", "no joint state: where the capture was taken "
                             "is unknown")
        capture_q = joint_positions(state)
        first_object = self._object_parts[-1][0]
        base, found, captured, fused_views, moved = rid, chosen, [], 0, False
        visited = np.zeros((0, 6))
        why = ""
        for round_ in range(1, cfg.survey.passes + 1):
            self.report("survey", f"round {round_}: planning survey views at "
                        f"{cfg.survey.standoff:.2f} m", 0.36)
            try:
                views, plan = self._survey_views(base, mode, found, iteration)
            except StepFailed as exc:
                why = f"no survey views ({exc.service}: {exc.reason})"
                break
            reach = np.flatnonzero(plan.reachable)
            T = pose7_to_matrix(views.camera_poses[reach])
            seen_from = np.hstack([T[:, :3, 3], T[:, :3, 2]])
            fresh = new_views(seen_from, visited)[:max(cfg.survey.max_views - len(visited), 0)]
            # a later round counts the views it adds, not its plan's repeats of those taken
            planned, reachable = ((len(plan.q), len(reach)) if round_ == 1
                                  else (len(fresh), len(fresh)))
            for key, count in (("survey_views", planned),  # over auto mode's iterations
                               ("survey_views_reachable", reachable)):
                self.summary[key] = self.summary.get(key, 0) + count
            self.report("survey", f"round {round_}: {len(fresh)} of {len(plan.q)} survey "
                        f"views to visit ({len(reach) - len(fresh)} reachable ones taken "
                        "already or past survey.max_views)", 0.37)
            if not len(fresh):
                why = "no view captured" if round_ == 1 else ""
                break
            visited = np.vstack([visited, seen_from[fresh]])
            moved = True
            try:
                taken = self._survey_captures(base, plan, reach[fresh], samples, iteration)
            except StepFailed as exc:
                if round_ == 1:  # the arm stands somewhere unplanned: the session stops
                    raise
                why = f"moving to a survey view failed ({exc.service}: {exc.reason})"
                break
            self.summary["survey_views_captured"] = (
                self.summary.get("survey_views_captured", 0) + len(taken))
            if not taken:
                why = "no view captured"
                break
            fused = f"{rid}-fused" if round_ == 1 else f"{rid}-fused{round_}"
            try:
                clusters = self._fuse(fused, [rid, *captured, *taken], base, iteration)
            except StepFailed as exc:
                why = f"the fusion failed ({exc.service}: {exc.reason})"
                break
            on = clusters_on(first_object, clusters.points, clusters.labels, cfg.pipeline.eps)
            if not on:  # the object cannot be told in the fused cloud
                why = (f"the fused cloud has no cluster on the object chosen in the first "
                       f"capture ({len(clusters.ids)} clusters)")
                break
            captured += taken
            fused_views = len(captured)
            on_object = np.isin(clusters.labels, on)
            self._object_parts[-1] = (clusters.points[on_object], clusters.normals[on_object])
            base, found = fused, on
            self.report("survey", f"round {round_}: {fused_views} views fused: "
                        f"{len(clusters.points)} voxels; object: clusters {on}", 0.38,
                        survey_views=fused_views, selected=on)
        if moved:  # the path is planned from where the capture was taken, as without
            self.move_to(q=capture_q.tolist(), step="survey")
        if base == rid:  # nothing to survey, or nothing came of it: the first capture
            return self._survey_skipped(why, t0, rid, chosen)
        if why:
            log.warning("[survey] %s; keeping the %d views fused before", why, fused_views)
        ms = self._timed("survey", t0)
        self.report("survey", f"{fused_views} views fused in {ms / 1e3:.1f} s; object: "
                    f"clusters {found}", 0.38, survey_views=fused_views, selected=found)
        return base, found

    def _survey_views(self, base: str, mode: str, chosen: list[int], iteration: int
                      ) -> tuple[m.InspectionTargets, m.MotionPlan]:
        """The views strategy's views at `survey.standoff` of clusters `chosen` of capture
        `base`, and their IK plan."""
        cfg = self.config
        began = time.monotonic()
        # an id of its own, so that a late answer is never taken for the inspection's
        # targets; no session id, so that auto mode does not stitch the views onto its path
        rid = f"{base}-views"
        request = m.ProfileRequest(
            request_id=rid, capture_id=base, mode=mode, cluster_ids=chosen, iteration=iteration,
            parameters={"strategy": "views", "z_offset": cfg.survey.standoff},
            deadline_s=cfg.session.step_timeout_s)
        self.requests.call("survey", "profiler", m.Profiles, rid,
                           lambda: self._profile.put(request), resend=False)
        views = self.requests.call("survey", "targets", m.InspectionTargets, rid,
                                   lambda: None, resend=False, since=began,
                                   again=lambda: self._profile.put(request))
        return views, self.check_ik(views, record=False)

    def _survey_captures(self, base: str, plan: m.MotionPlan, targets: np.ndarray,
                         samples: int, iteration: int) -> list[str]:
        """Move to each of the plan's `targets` in turn and capture a survey view there;
        the ids of the views captured (a view whose capture failed is left out, and the
        capture's own points stay there)."""
        cfg = self.config
        timeout = cfg.session.step_timeout_s + 1.5 * plan.cycle_time_s / (
            cfg.motion.sim_speed if cfg.motion.backend == "sim" else 1.0)
        captured: list[str] = []
        for n, i in enumerate(targets):
            moved = self._move_to_target(f"{base}-survey", plan, int(i), timeout, "survey")
            if moved.status != "completed":
                raise StepFailed("survey", "motion", f"moving to survey view {i} "
                                 f"{moved.status}: {moved.reason}")
            _, why = self.inbox.settled(cfg.shots.settle_velocity_rad_s,
                                        cfg.shots.settle_timeout_s)
            if why:
                log.warning("[survey] view %d: %s; capturing anyway", i, why)
            view_id = f"{base}-view-{i}"
            capture = m.CaptureRequest(request_id=view_id, samples=samples,
                                       camera_id=cfg.camera.camera_id,
                                       session_id=self.request_id, iteration=iteration,
                                       deadline_s=cfg.session.step_timeout_s, role="view")
            try:
                self.requests.call("survey", "sampler", m.PointCloud, view_id,
                                   lambda c=capture: self._capture.put(c))
            except StepFailed as exc:
                log.warning("[survey] view %d not captured: %s", i, exc.reason)
                continue
            captured.append(view_id)
            if n % 10 == 9:
                self.report("survey", f"{n + 1} of {len(targets)} views visited", 0.37)
        return captured

    def _fuse(self, fused: str, captures: list[str], surface: str, iteration: int
              ) -> m.Clusters:
        """The clusters of `fused`: the capture `captures[0]` fused with its views
        `captures[1:]`, ranked on the normals of capture `surface`'s clusters."""
        cfg = self.config
        capture_began = time.monotonic()
        self._last_capture = m.CaptureRequest(
            request_id=fused, samples=1, camera_id=cfg.camera.camera_id,
            session_id=self.request_id, iteration=iteration, role="fuse",
            fuse=captures, fuse_surface="" if surface == captures[0] else surface,
            deadline_s=cfg.session.step_timeout_s)
        return self.requests.call("survey", "profiler", m.Clusters, fused,
                                  lambda: self._capture.put(self._last_capture),
                                  since=capture_began)

    def _survey_skipped(self, why: str, t0: float, rid: str, chosen: list[int]
                        ) -> tuple[str, list[int]]:
        """The first capture profiled after all, reported and in the summary."""
        self.report("survey", f"{why}; profiling the first capture", 0.38, survey_skipped=why)
        self.summary["survey_skipped"] = why
        self._timed("survey", t0)
        return rid, chosen

    def _unsurveyed(self, exc: StepFailed, first: tuple[str, list[int], tuple[np.ndarray,
                                                                            np.ndarray]]
                    ) -> tuple[str, list[int]]:
        """The profiler or the targets service refused the survey's fused cloud (no
        profiles, no targets): the first capture `first` (its id, object clusters and
        object points) is profiled instead, reported and in the summary, as when the
        survey finds nothing."""
        rid, chosen, parts = first
        what = "targets" if exc.step == "targets" else "profiles"
        why = f"the survey's fused cloud gave no {what} ({exc.service}: {exc.reason})"
        log.warning("[survey] %s; profiling the first capture", why)
        self._object_parts[-1] = parts
        self.report("survey", f"{why}; profiling the first capture", 0.38, survey_skipped=why)
        self.summary["survey_skipped"] = why
        return rid, chosen

    def _move_to_target(self, rid: str, plan: m.MotionPlan, i: int, timeout: float,
                        step: str, sweep_from: int = -1) -> m.MotionResult:
        """Move the arm to target i of `plan` (through its targets from `sweep_from`); the
        motion's result, whatever its status."""
        cid = f"{rid}-exec-{i}" + (f"-from-{sweep_from}" if sweep_from >= 0 else "")
        command = m.MotionCommand(request_id=cid, command="execute",
                                  plan_request_id=plan.request_id, target=i,
                                  sweep_from=sweep_from,
                                  deadline_s=self.config.session.step_timeout_s)
        return self.requests.call(step, "motion", m.MotionResult, cid,
                                  lambda: self._motion.put(command),
                                  resend=False, progress=0.8, while_moving=True,
                                  timeout=timeout)

    def profiles_and_targets(self, rid: str, mode: str, cluster_ids: list[int],
                             iteration: int, capture_began: float) -> m.InspectionTargets:
        t0 = time.perf_counter()
        self.report("profiles", f"slicing profiles ({mode})", 0.4)
        requested = time.monotonic()  # the targets service hears the request too
        request = m.ProfileRequest(request_id=rid, mode=mode, cluster_ids=cluster_ids,
                                   session_id=self.request_id, iteration=iteration,
                                   deadline_s=self.config.session.step_timeout_s)
        profiles = self.requests.call("profiles", "profiler", m.Profiles, rid,
                               lambda: self._profile.put(request), resend=False,
                               since=capture_began)
        self._timed("profiles", t0)
        n_profiles = len(profiles.axes)
        self.summary["profiles"] = self.summary.get("profiles", 0) + n_profiles
        self.summary["profile_points"] = (self.summary.get("profile_points", 0)
                                          + len(profiles.points))
        self.report("profiles", f"{n_profiles} profiles, {len(profiles.points)} points", 0.5,
                    profiles=n_profiles, profile_points=len(profiles.points))
        t0 = time.perf_counter()
        # The same targets service back after a loss: the profiles are asked for again,
        # and it answers them with the targets it made, or makes them if it never got them.
        targets = self.requests.call("targets", "targets", m.InspectionTargets, rid, lambda: None,
                              resend=False, since=requested,
                              again=lambda: self._profile.put(request))
        self._timed("targets", t0)
        self.summary["targets"] = len(targets.camera_poses)
        self.summary["path_length_m"] = round(targets.path_length_m, 3)
        self.report("targets", f"{len(targets.camera_poses)} targets, path "
                    f"{targets.path_length_m:.2f} m", 0.6, targets=len(targets.camera_poses),
                    path_length_m=targets.path_length_m)
        return targets

    def check_ik(self, targets: m.InspectionTargets, record: bool = True) -> m.MotionPlan:
        """The IK check and plan of `targets`; `record`: its figures are the session's
        (not for the gap targets, which have their own)."""
        t0 = time.perf_counter()
        self.report("ik", f"checking {len(targets.camera_poses)} targets with IK", 0.65)
        # a plan's time grows with its targets: a roll's wall or a long hull has thousands
        deadline = time.monotonic() + self.config.session.step_timeout_s + \
            IK_S_PER_TARGET * len(targets.camera_poses)
        while True:  # a query is safe to repeat: the link may have gone (a router restart)
            try:
                plan = self.bus.query(self.bus.keys.ik_query, targets, m.MotionPlan,
                                      timeout=max(deadline - time.monotonic(), 0.1))[0]
                break
            except NoReply as exc:
                if time.monotonic() >= deadline or not self.requests.comes_back("motion", deadline):
                    raise StepFailed("ik", "motion", str(exc)) from None
                log.warning("[ik] %s; asking motion again", exc)
            except Refused as exc:
                if exc.why != "busy" or time.monotonic() + BUSY_RETRY_S >= deadline:
                    raise StepFailed("ik", "motion", str(exc)) from None
                log.info("[ik] %s; asking again", exc)
                time.sleep(BUSY_RETRY_S)
            except BusError as exc:
                raise StepFailed("ik", "motion", str(exc)) from None
        self._timed("ik", t0)
        reachable = int(plan.reachable.sum())
        unreachable = [{"target": i, "reason": r} for i, r in enumerate(plan.reasons) if r]
        in_profile = max_joint_jump_in_profile(plan.q, plan.reachable, targets.profile_ids)
        swings = profile_reconfigurations(plan.q, plan.reachable, targets.profile_ids,
                                          pose7_to_matrix(targets.camera_poses)[:, :3, 2])
        if record:
            self.summary["reconfigurations_in_profiles"] = len(swings)
            self.summary["reconfiguration_list"] = [
                {"from_target": a, "to_target": b, "profile": p, "joint_change_rad": round(j, 3)}
                for a, b, p, j in swings]
            self.summary.update(
                reachable=self.summary.get("reachable", 0) + reachable,
                unreachable=self.summary.get("unreachable", 0) + len(unreachable),
                cycle_time_s=round(plan.cycle_time_s, 2),
                max_joint_jump_rad=round(plan.max_joint_jump_rad, 3),
                max_joint_jump_in_profile_rad=round(in_profile, 3))
            why = self.summary.setdefault("unreachable_reasons", {})
            for item in unreachable:
                kind = unreachable_kind(item["reason"])
                why[kind] = why.get(kind, 0) + 1
        self.report("ik", f"{reachable}/{len(plan.q)} reachable, cycle {plan.cycle_time_s:.1f} s,"
                    f" largest joint jump {plan.max_joint_jump_rad:.2f} rad "
                    f"({in_profile:.2f} inside a profile, {len(swings)} reconfiguration(s) "
                    f"there)", 0.7,
                    reachable=reachable, unreachable=unreachable[:50])
        return plan

    def execute(self, rid: str, plan: m.MotionPlan, interactive: bool,
                targets: m.InspectionTargets | None = None,
                offset: int = 0) -> m.MotionResult | None:
        """Run the plan on the arm. With `targets` and `shots.enabled`, target by target,
        taking a shot at each (`offset`: the index of the plan's first target in the
        session's targets, for auto mode)."""
        if not plan.reachable.any():
            raise StepFailed("execute", "motion", "no reachable target to execute")
        if interactive and self.config.pipeline.tgt_preview:
            answer = self._ask("preview", f"execute {int(plan.reachable.sum())} reachable targets "
                               f"(cycle {plan.cycle_time_s:.1f} s)?",
                               [{"id": "yes"}, {"id": "no"}], "yes")
            if str(answer).lower() not in ("yes", "y"):
                self.report("execute", "execution declined at preview", 0.9)
                return None
        if targets is not None and self.config.shots.enabled:
            return self._execute_with_shots(rid, plan, targets, offset)
        t0 = time.perf_counter()
        cid = f"{rid}-exec"
        self.report("execute", f"executing {int(plan.reachable.sum())} targets", 0.75)
        execute = m.MotionCommand(request_id=cid, command="execute",
                                  plan_request_id=plan.request_id,
                                  deadline_s=self.config.session.step_timeout_s)
        result = self.requests.call(
            "execute", "motion", m.MotionResult, cid, lambda: self._motion.put(execute),
            resend=False, progress=0.8, while_moving=True,
            timeout=self.config.session.step_timeout_s + 1.5 * (
                plan.cycle_time_s / (self.config.motion.sim_speed
                                     if self.config.motion.backend == "sim" else 1.0)))
        self._timed("execute", t0)
        self.summary["executed_targets"] = (self.summary.get("executed_targets", 0)
                                            + result.executed_targets)
        for key in ("tracking_error_max_rad", "tracking_error_rms_rad"):  # the worst motion
            self.summary[key] = max(self.summary.get(key, 0.0), round(getattr(result, key), 5))
        if result.status not in ("completed",):
            raise StepFailed("execute", "motion", f"execution {result.status}: {result.reason}")
        self.report("execute", f"executed {result.executed_targets}/{result.total_targets} "
                    f"targets in {result.duration_s:.1f} s", 0.9)
        return result

    def _execute_with_shots(self, rid: str, plan: m.MotionPlan, targets: m.InspectionTargets,
                            offset: int) -> m.MotionResult:
        """Move to each reachable target in turn (the plan's own moves, one motion
        command each), let the arm settle, take a shot; a failed shot is reported and
        taken once more, then counted as missed. An arm that fails ends the step."""
        from services.session.shots import ShotFolder

        t0 = time.perf_counter()
        if self._folder is None:
            self._folder = ShotFolder(Path(self.config.shots.directory) / self.inspection_name,
                                      self.request_id)
            self.summary["inspection_folder"] = str(self._folder.folder)
        reach = np.flatnonzero(plan.reachable)
        self.report("execute", f"executing {len(reach)} targets, a shot at each", 0.75)
        timeout = self.config.session.step_timeout_s + 1.5 * (
            plan.cycle_time_s / (self.config.motion.sim_speed
                                 if self.config.motion.backend == "sim" else 1.0))
        executed, moved_s, worst, squares = 0, 0.0, 0.0, 0.0
        next_report = time.monotonic() + 5.0
        sweep = self.config.shots.execution == "sweep"
        # stops: one run per target; sweep: a run per profile's consecutive targets
        runs = (np.split(reach, np.flatnonzero(np.diff(targets.profile_ids[reach]) != 0) + 1)
                if sweep else [reach[n:n + 1] for n in range(len(reach))])

        def move(i: int, sweep_from: int = -1) -> bool:
            """False: a sweep the motion service refused before the arm moved."""
            nonlocal worst, squares, moved_s
            result = self._move_to_target(rid, plan, i, timeout, "execute", sweep_from)
            worst = max(worst, result.tracking_error_max_rad)
            squares += result.tracking_error_rms_rad ** 2 * result.duration_s
            moved_s += result.duration_s
            if sweep_from >= 0 and result.status == "refused":
                self.bus.report_error(self.bus.keys.shot, f"the sweep of targets "
                                      f"{offset + sweep_from}..{offset + i} was refused "
                                      f"({result.reason}); each is taken as a stop instead",
                                      rid)
                return False
            if result.status != "completed":
                raise StepFailed("execute", "motion", f"execution {result.status} at "
                                 f"target {offset + i}: {result.reason}")
            return True

        try:
            for run in runs:
                move(int(run[0]))
                if len(run) == 1:
                    executed += 1
                    self._shoot(targets, int(run[0]), offset)
                    continue
                with self._recording_sweep() as (history, frames):
                    swept = move(int(run[-1]), int(run[0]))
                if swept:
                    executed += len(run)
                    self._shoot_sweep(targets, plan, run, offset, history, frames)
                else:  # the arm rests at the run's first target: stops through it
                    self.summary["sweeps_refused"] = self.summary.get("sweeps_refused", 0) + 1
                    for n, i in enumerate(run):
                        if n:
                            move(int(i))
                        executed += 1
                        self._shoot(targets, int(i), offset)
                if time.monotonic() >= next_report:
                    next_report = time.monotonic() + 5.0
                    self.report("execute", f"target {executed}/{len(reach)}, shots taken "
                                f"{self.summary['shots_taken']}, missed "
                                f"{self.summary['shots_missed']}", 0.8)
        finally:
            self._folder.write_index()
            self._timed("execute", t0)
            self.summary["executed_targets"] = self.summary.get("executed_targets", 0) + executed
            rms = (squares / moved_s) ** 0.5 if moved_s > 0 else 0.0
            for key, value in (("tracking_error_max_rad", worst), ("tracking_error_rms_rad", rms)):
                self.summary[key] = max(self.summary.get(key, 0.0), round(value, 5))
        taken, missed = self.summary["shots_taken"], self.summary["shots_missed"]
        self.report("execute", f"executed {executed}/{len(plan.q)} targets in "
                    f"{time.perf_counter() - t0:.1f} s; shots taken {taken}, missed {missed}",
                    0.9, shots_taken=taken, shots_missed=missed,
                    shots=str(self._folder.shots_dir))
        return m.MotionResult(request_id=f"{rid}-exec", command="execute", status="completed",
                              executed_targets=executed, total_targets=len(plan.q),
                              duration_s=time.perf_counter() - t0,
                              tracking_error_max_rad=worst, tracking_error_rms_rad=rms)

    def _shoot(self, targets: m.InspectionTargets, i: int, offset: int) -> None:
        """A shot at target i of `targets` (the session's target offset + i): published,
        written to the folder and kept for the coverage map; on failure reported and
        tried once more, then counted as missed."""
        from services.session.coverage import ShotDepth

        target, profile = offset + i, int(targets.profile_ids[i])
        for key in ("shots_taken", "shots_missed"):
            self.summary.setdefault(key, 0)
        t0 = time.perf_counter()
        for attempt in (1, 2):
            try:
                shot = self._take_shot(targets, i, target, attempt)
            except ShotError as exc:
                last = "retried" if attempt == 1 else "missed"
                self.bus.report_error(self.bus.keys.shot, f"shot at target {target} (profile "
                                      f"{profile}), attempt {attempt} of 2: {exc}; {last}",
                                      f"{self.request_id}-shot-{target}")
                reason = str(exc)
                continue
            self._shot_pub.put(shot)
            self._folder.add(shot)
            self._shot_depths.append(ShotDepth.of(shot))
            self.summary["shots_taken"] += 1
            self._timed("shots", t0)
            return
        self.summary["shots_missed"] += 1
        self._folder.miss(target, profile, reason)
        self._timed("shots", t0)

    @contextlib.contextmanager
    def _recording_sweep(self) -> Iterator[tuple[list, list]]:
        """The joint states and camera frames that arrive while a sweep runs."""
        if self._frame_sub is None:
            self._frame_sub = self.bus.subscribe(
                self.bus.keys.camera_frame(self.config.camera.camera_id), m.RgbdFrame,
                self._on_frame, stream=True)
        history: list = []
        frames: list = []
        self._frame_after.clear()
        self._frames_until = np.inf
        self.inbox.joint_history, self._frames = history, frames
        try:
            yield history, frames
            self._frames_until = m.now()
            self._frame_after.wait(SWEEP_TAIL_S)  # the frame of the last target's passing
        finally:
            self.inbox.joint_history, self._frames = None, None

    def _on_frame(self, frame: m.RgbdFrame) -> None:
        frames = self._frames
        if frames is not None:
            frames.append(frame)
            if m.now() > self._frames_until:
                self._frame_after.set()

    def _shoot_sweep(self, targets: m.InspectionTargets, plan: m.MotionPlan, run: np.ndarray,
                     offset: int, history: list, frames: list) -> None:
        """A shot per target of a sweep: the frame stamped nearest the time the arm came
        nearest the target's configuration, posed by the joints interpolated at its
        stamp; missed when no frame lies within a frame period of that time."""
        from common.camera import intrinsics
        from common.geometry import pose7_to_matrix
        from common.robot import CAMERA_FRAME, PandaModel
        from services.motion.sweep import interpolate_joints, nearest_frames, pass_times
        from services.session.coverage import ShotDepth
        from services.session.shots import make_shot, sweep_blur_px

        t0 = time.perf_counter()
        for key in ("shots_taken", "shots_missed"):
            self.summary.setdefault(key, 0)
        if self._panda is None:
            self._panda = PandaModel()
        cfg = self.config
        period = 1.0 / cfg.camera.fps
        frames = sorted(frames, key=lambda f: f.stamp)
        times = np.array([h[0] for h in history])
        q = np.array([h[1] for h in history]).reshape(-1, 7)
        passed = pass_times(times, q, plan.q[run]) if len(times) > 1 else np.full(len(run),
                                                                                   np.nan)
        stamps = np.array([f.stamp for f in frames])
        picked = nearest_frames(stamps, passed) if len(frames) > 1 else np.zeros(len(run), int)
        fx = intrinsics(cfg.camera)[0][0, 0]
        # the blur a real exposure would see on the arm's own clock: the simulated arm
        # plays its trajectories sim_speed times faster
        exposure_s = cfg.shots.exposure_ms * 1e-3 / (
            cfg.motion.sim_speed if cfg.motion.backend == "sim" else 1.0)
        for i, t_pass, k in zip(run, passed, picked):
            target, profile = offset + int(i), int(targets.profile_ids[i])
            if not frames or not abs(stamps[k] - t_pass) <= period:
                reason = (f"no frame within {period * 1e3:.0f} ms of the arm passing the "
                          f"target during the sweep ({len(frames)} frames)")
                self.bus.report_error(self.bus.keys.shot, f"shot at target {target} (profile "
                                      f"{profile}) in a sweep: {reason}; missed",
                                      f"{self.request_id}-shot-{target}")
                self.summary["shots_missed"] += 1
                self._folder.miss(target, profile, reason)
                continue
            frame = frames[k]
            q_frame = interpolate_joints(times, q, np.array([frame.stamp]))[0]
            shot = make_shot(frame, session_id=self.request_id, target=target,
                             profile_id=profile, attempt=1,
                             T_world_camera_planned=pose7_to_matrix(
                                 targets.camera_poses[i][None])[0],
                             q=q_frame, T_world_camera=self._panda.fk(q_frame, CAMERA_FRAME),
                             surface_point=targets.surface_points[i],
                             normal=targets.normals[i])
            blur = sweep_blur_px(self._panda, times, q, frame.stamp, shot.standoff_m, fx,
                                 exposure_s)
            self._shot_pub.put(shot)
            self._folder.add(shot)["blur_px"] = round(blur, 3)
            self._shot_depths.append(ShotDepth.of(shot))
            self.summary["shots_taken"] += 1
            self.summary["max_blur_px"] = round(max(self.summary.get("max_blur_px", 0.0),
                                                    blur), 3)
        self._timed("shots", t0)

    def _take_shot(self, targets: m.InspectionTargets, i: int, target: int,
                   attempt: int) -> m.Shot:
        """Wait for the arm to rest, then for a camera frame taken at the settled pose
        (a frame rendered or exposed before it settled is posed elsewhere)."""
        from common.geometry import pose7_to_matrix
        from common.robot import CAMERA_FRAME, PandaModel
        from services.camera.service import joint_positions
        from services.session.shots import make_shot

        cfg = self.config.shots
        state, why = self.inbox.settled(cfg.settle_velocity_rad_s, cfg.settle_timeout_s)
        if state is None:
            raise ShotError(why)
        q = joint_positions(state)
        if self._panda is None:
            self._panda = PandaModel()
        T_measured = self._panda.fk(q, CAMERA_FRAME)
        key = self.bus.keys.camera_frames_query(self.config.camera.camera_id)
        deadline = time.monotonic() + cfg.frame_timeout_s
        why = "no camera answered"
        while (left := deadline - time.monotonic()) > 0:
            request = m.CaptureRequest(request_id=f"{self.request_id}-shot-{target}-{attempt}",
                                       samples=1, camera_id=self.config.camera.camera_id,
                                       session_id=self.request_id, deadline_s=left)
            try:
                frame = self.bus.query(key, request, m.RgbdFrame, timeout=left)[-1]
            except (BusError, NoReply) as exc:  # no camera yet, or it failed: ask again
                why = str(exc)
                time.sleep(min(0.1, max(deadline - time.monotonic(), 0.0)))
                continue
            off_mm = 1e3 * float(np.linalg.norm(frame.T_world_camera[:3, 3] - T_measured[:3, 3]))
            if off_mm <= cfg.pose_tolerance_mm:
                return make_shot(frame, session_id=self.request_id, target=target,
                                 profile_id=int(targets.profile_ids[i]), attempt=attempt,
                                 T_world_camera_planned=pose7_to_matrix(
                                     targets.camera_poses[i][None])[0],
                                 q=q, T_world_camera=T_measured,
                                 surface_point=targets.surface_points[i],
                                 normal=targets.normals[i])
            why = f"the newest frame was posed {off_mm:.1f} mm from the settled arm"
        raise ShotError(f"no frame of the settled arm within {cfg.frame_timeout_s:.1f} s "
                        f"({why})")

    def map_coverage(self) -> None:
        """Fuse the shots into the object's patches: the inspected share and the gaps,
        published for the viewers and written next to the shots."""
        from services.session.coverage import coverage_map, object_patches

        t0 = time.perf_counter()
        spacing = self.config.pipeline.spacing
        points, normals = object_patches(self._object_parts, spacing)
        msg, gaps = coverage_map(self.request_id, points, normals, self._shot_depths, spacing,
                                 self.config.pipeline.z_offset, self.config.inspection)
        self._coverage = msg
        self._coverage_pub.put(msg)
        self._timed("coverage", t0)
        listing = gaps.listing()
        free = int(((msg.inspected_by == 0) & (msg.seen_through > 0)).sum())
        self.summary.update(inspected_share=round(msg.inspected_share, 3),
                            coverage_patches=len(points), patches_seen_through=free,
                            gaps=len(gaps), gap_list=listing[:5])
        if self._folder is not None:
            (self._folder.folder / "coverage.json").write_text(json.dumps({
                "session": self.request_id, "shots": msg.shots, "patches": len(points),
                "patches_seen_through": free,
                "patch_size_m": spacing, "inspected_share": msg.inspected_share,
                "criteria": dataclasses.asdict(self.config.inspection),
                "gaps": gaps.listing(limit=len(gaps))}, indent=1))
        self.report("coverage", f"{msg.inspected_share:.1%} of {len(points) - free} object "
                    f"patches inspected by {msg.shots} shots ({free} more seen through: no "
                    f"surface); {len(gaps)} gaps", 0.93,
                    inspected_share=msg.inspected_share, gaps=listing)

    def fill_gaps(self, offset: int) -> None:
        """A target per gap of the coverage map, looking along the gap's mean normal at
        its patch nearest the centroid from the standoff; the reachable ones are executed
        with their shots (target indices from `offset` on, profile -1) and the coverage
        mapped again."""
        from common.geometry import matrix_to_pose7
        from services.session.coverage import gap_targets
        from services.targets.generate import camera_transforms, tcp_from_camera

        cov = self._coverage
        surface = (cov.inspected_by > 0) | (cov.seen_through == 0)
        points, normals = gap_targets(cov.points[surface], cov.normals[surface],
                                      cov.inspected_by[surface] > 0, cov.spacing_m)
        self.summary.update(inspected_share_before_gaps=round(cov.inspected_share, 3),
                            gap_targets=len(points))
        if not len(points):
            self.report("gaps", "no gaps to fill", 0.94)
            return
        self.report("gaps", f"{len(points)} targets for the gaps", 0.94)
        T = camera_transforms(points, normals, self.config.pipeline.z_offset)
        rid = f"{self.request_id}-gaps"
        targets = m.InspectionTargets(
            request_id=rid, camera_poses=matrix_to_pose7(T),
            tcp_poses=matrix_to_pose7(tcp_from_camera(T)), surface_points=points,
            normals=normals, profile_ids=np.full(len(points), -1, np.int32),
            parameters={"fill_gaps": True}, session_id=self.request_id)
        plan = self.check_ik(targets, record=False)
        self.summary["gap_targets_reachable"] = int(plan.reachable.sum())
        if plan.reachable.any():
            self.execute(rid, plan, False, targets, offset)
        self.map_coverage()

    def save(self, targets: m.InspectionTargets, scene: str, joints: np.ndarray,
             unreachable: list[dict[str, Any]] | None = None) -> str:
        from services.targets.generate import Targets
        from services.targets.paths import SavedPath, new_metadata, save_path

        directory = Path(self.config.session.paths_directory)
        out = directory / f"path-{time.strftime('%Y%m%d-%H%M%S')}-{self.request_id[:8]}.npz"
        path = Targets(targets.camera_poses, targets.tcp_poses, targets.surface_points,
                       targets.normals, targets.profile_ids)
        # every target without a configuration, with the reason IK or the checks gave
        out = save_path(out, SavedPath(path, new_metadata(
            scene=scene, parameters=targets.parameters, unreachable=unreachable or []), joints))
        self.summary["saved_path"] = str(out)
        self.report("save", f"path saved to {out}", 0.95, path=str(out))
        return str(out)

    # -- whole sessions ----------------------------------------------------------------

    def name_inspection(self, args: dict[str, Any]) -> None:
        """The inspection folder's name under `shots.directory`, when the command gives
        one (the demo: its output folder): one plain folder name, never a path."""
        name = args.get("inspection")
        if name is None:
            return
        if (not isinstance(name, str) or name in ("", ".", "..") or "/" in name
                or "\\" in name):
            raise StepFailed("session", "session", f"inspection name {name!r} is not a plain "
                             "folder name")
        self.inspection_name = name

    def run(self, args: dict[str, Any]) -> dict[str, Any]:
        cfg = self.config
        self.name_inspection(args)
        mode = str(args.get("mode") or cfg.pipeline.profile_mode)
        samples = int(args.get("samples") or cfg.pipeline.samples)
        start_pose = str(args.get("start_pose") or cfg.session.start_pose)
        cluster_ids = args.get("cluster_ids")
        interactive = not bool(args.get("yes", False))
        iterations = int(args.get("iterations") or 1)
        do_execute = bool(args.get("execute", True))
        t_start = time.perf_counter()
        self.summary.update(mode=mode, samples=samples, start_pose=start_pose,
                            iterations=iterations)
        self.move_to(start_pose)
        targets = None
        executed = 0  # auto mode: targets of earlier iterations already visited
        joints: list[np.ndarray] = []  # per iteration, IK's configuration for each target
        unreachable: list[dict[str, Any]] = []  # {target (index in the path), reason}
        for iteration in range(iterations):
            rid = f"{self.request_id}-{iteration}"
            if iterations > 1:
                self.report("auto", f"iteration {iteration + 1}/{iterations}",
                            iteration / iterations)
            capture_began = time.monotonic()
            self.capture(rid, samples, iteration)
            chosen = self.clusters(rid, cluster_ids, interactive and iteration == 0,
                                   capture_began)
            first = (rid, chosen, self._object_parts[-1])
            if cfg.survey.enabled and cfg.camera.backend == "bag":
                self.summary["survey_skipped"] = ("camera.backend bag plays recorded frames, "
                                                  "which do not follow the arm")
            elif cfg.survey.enabled:
                capture_began = time.monotonic()
                rid, chosen = self.survey(rid, mode, chosen, samples, iteration)
            counted = {k: self.summary.get(k, 0) for k in ("profiles", "profile_points")}
            try:
                targets = self.profiles_and_targets(rid, mode, chosen, iteration,
                                                    capture_began)
            except StepFailed as exc:
                # only a refusal: after a timeout the answer may still come, and reach
                # the targets service's auto-mode path beside the first capture's
                if rid == first[0] or not exc.answered:
                    raise
                self.summary.update(counted)  # the fused cloud's profiles do not count
                rid, chosen = self._unsurveyed(exc, first)
                targets = self.profiles_and_targets(rid, mode, chosen, iteration,
                                                    capture_began)
            plan = self.check_ik(_tail(targets, executed))
            joints.append(np.where(plan.reachable[:, None], plan.q, np.nan))
            unreachable += [{"target": executed + i, "reason": r}
                            for i, r in enumerate(plan.reasons) if r]
            if do_execute:
                self.execute(rid, plan, interactive and iteration == 0,
                             _tail(targets, executed), executed)
            executed = len(targets.camera_poses)
        if self._folder is not None:
            self.map_coverage()
            if args.get("fill_gaps") and targets is not None:
                self.fill_gaps(len(targets.camera_poses))
        if targets is not None and cfg.pipeline.tgt_save and args.get("save", True):
            self.save(targets, str(args.get("scene", cfg.camera.scene)), np.vstack(joints),
                      unreachable)
        self.summary["timings_ms"]["total"] = (time.perf_counter() - t_start) * 1e3
        return self._finish_summary()

    def _finish_summary(self) -> dict[str, Any]:
        attempted = self.summary.get("shots_taken", 0) + self.summary.get("shots_missed", 0)
        if attempted:  # settling, the frame, the message: what a stop costs beyond its move
            self.summary["time_per_shot_ms"] = round(
                self.summary["timings_ms"]["shots"] / attempted, 1)
        self.summary["timings_ms"] = {k: round(v, 1) for k, v in
                                      self.summary["timings_ms"].items()}
        return self.summary

    def replay(self, args: dict[str, Any]) -> dict[str, Any]:
        """Execute a saved path again, shifted by x/y/z offsets."""
        from services.targets.paths import load_path, offset_path

        self.name_inspection(args)
        saved = load_path(Path(str(args["path"])))
        offset = np.array([float(v) for v in args.get("offset", [0.0, 0.0, 0.0])])
        t = offset_path(saved, offset).targets
        targets = m.InspectionTargets(
            request_id=self.request_id, camera_poses=t.camera_poses, tcp_poses=t.tcp_poses,
            surface_points=t.surface_points, normals=t.normals, profile_ids=t.profile_ids,
            parameters={"replay_of": str(args["path"]), "offset": offset.tolist()},
            path_length_m=t.path_length_m)
        self.summary.update(mode="replay", targets=len(targets.camera_poses),
                            path=str(args["path"]))
        self.move_to(str(args.get("start_pose") or self.config.session.start_pose))
        plan = self.check_ik(targets)
        if args.get("execute", True):
            self.execute(self.request_id, plan, not bool(args.get("yes", False)), targets)
        return self._finish_summary()


def unreachable_kind(reason: str) -> str:
    """The kind of an unreachable target's reason, for counts: its text up to the first
    colon ("out of reach", "no IK solution", "collision", ...)."""
    return reason.split(":", 1)[0].strip()


def _tail(targets: m.InspectionTargets, start: int) -> m.InspectionTargets:
    """The targets from index `start` on: what an auto-mode iteration adds to the path."""
    if start == 0:
        return targets
    return m.InspectionTargets(
        request_id=targets.request_id, camera_poses=targets.camera_poses[start:],
        tcp_poses=targets.tcp_poses[start:], surface_points=targets.surface_points[start:],
        normals=targets.normals[start:], profile_ids=targets.profile_ids[start:],
        parameters=targets.parameters, session_id=targets.session_id,
        iteration=targets.iteration)
