"""`surfpath regress`: run a recording's inputs through the processing services again and
compare their outputs with the recorded ones, step by step.

The command starts router, sampler, profiler, targets and motion (as `surfpath up
--only` would) on a private loopback port with the given configuration. Then, per
recorded capture, in recorded order and as fast as the services answer, it
- answers the sampler's frame query with the frames the recorded capture merged,
  and sends the recorded capture request: the new cloud, and the profiler's clusters
  (a survey's views: their clouds; its fusion: the profiler's fused cloud and clusters);
- sends each recorded profile request: the new profiles, and the targets made from
  them. A request whose clusters were the profiler's own choice asks for the new
  clusters' choice (what `inspect --yes` does); one naming other clusters keeps them;
- moves the simulated arm to the joint state the recorded IK started from and asks
  `motion/ik` for the targets the recorded query held (an auto-mode iteration: those
  it added): the new plan's reachability.
Recorded and new outputs are compared with `services.recorder.compare`; a step the
recording ends before (a killed recorder) is listed as not recorded, profiles whose
request it lacks (cut between them) as missing their input.

Exit code 0: every compared step agrees; 1: some step differs or failed; 2: the
recording cannot be regressed (not a recording, no capture, inputs missing).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import messages as m
from common.bus import Bus, BusError
from common.cli import UsageError, command, existing_file
from common.config import Config, add_config_args, load_config
from common.keys import Keys
from common.log import setup_logging
from services.recorder import compare as c
from services.recorder.replay import RecordedCamera, RecordingError
from services.recorder.steps import CaptureStep, ProfileStep, RecordedSession, read_steps
from services.session.controller import _tail
from services.session.requests import Inbox

log = logging.getLogger("regress")

PROCESSING = ("router", "sampler", "profiler", "targets", "motion")
# The arm only moves to where a recorded IK started: fast, and the plan is independent
# of the execution speed.
SIM_SPEED = 100.0


class StepError(RuntimeError):
    """A service answered a step with an error report, or not at all."""


@dataclass
class Pair:
    """Recorded and new targets and plans of one profile step, for the Rerun view."""
    request_id: str
    mode: str
    recorded: m.InspectionTargets | None
    new: m.InspectionTargets | None
    recorded_plan: m.MotionPlan | None = None
    new_plan: m.MotionPlan | None = None
    ik_start: int = 0
    new_ik_start: int = 0


@dataclass
class Outcome:
    rows: list[c.Row] = field(default_factory=list)
    pairs: list[Pair] = field(default_factory=list)


class Regression:
    """Drives the running processing services through a recording's steps."""

    def __init__(self, bus: Bus, config: Config, recorded: RecordedSession,
                 tolerances: c.Tolerances, timeout_s: float = 60.0):
        self.bus, self.config, self.recorded = bus, config, recorded
        self.tol, self.timeout_s = tolerances, timeout_s
        self.keys = bus.keys
        self.inbox = Inbox(bus, keep_all=True)  # a private bus: every answer is regress's
        self.camera = RecordedCamera(bus, {s.request_id: s.frames for s in recorded.captures})
        self._capture = bus.publisher(self.keys.capture, m.CaptureRequest)
        self._profile = bus.publisher(self.keys.profile_request, m.ProfileRequest)
        self._motion = bus.publisher(self.keys.motion_command, m.MotionCommand)
        self.arm_q = np.array(config.start_poses[config.session.start_pose].joints, float)
        self._new_counts: dict[tuple[str, int], int] = {}  # (session, iteration) -> targets

    def run(self) -> Outcome:
        out = Outcome()
        for step in self.recorded.captures:
            self.capture(step, out)
            out.rows += unrequested_rows(step)
        return out

    def _wait(self, cls: type[m.Message], request_id: str, what: str) -> m.Message:
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            msg = self.inbox.take(cls, request_id)
            if msg is not None:
                return msg
            err = self.inbox.error(request_id)
            if err is not None:
                raise StepError(f"{err.service}: {err.reason}")
            self.inbox.wait(0.05)
        raise StepError(f"no {what} within {self.timeout_s:.0f} s")

    # -- steps ---------------------------------------------------------------------------

    def capture(self, step: CaptureStep, out: Outcome) -> None:
        rid = step.request_id
        missing = step.missing_inputs(self.keys)
        if missing:
            out.rows.append(c.Row(rid, "capture", "frames", f"{len(step.frames)}",
                                  f"{step.request.samples} needed", status=c.MISSING_INPUT))
            log.warning("capture %s: missing %s", rid, missing)
            return
        if not step.recorded_outputs:  # cut off, or it failed in the recorded session
            failed = f"error: {step.errors[0].reason}" if step.errors else "-"
            out.rows.append(c.Row(rid, "capture", "cloud points", failed, "-",
                                  status=c.NOT_RECORDED))
            return
        self._capture.put(step.request)
        name = {"view": "survey view", "fuse": "survey fusion"}.get(step.request.role,
                                                                     "capture")
        source = "profiler" if step.request.role == "fuse" else "sampler"
        try:
            cloud = self._wait(m.PointCloud, rid, f"cloud from the {source}")
        except StepError as exc:
            out.rows.append(_failed(rid, name, "cloud points", _count(step.cloud), exc))
            return
        if step.cloud is None:
            out.rows.append(c.Row(rid, name, "cloud points", "-", str(len(cloud.points)),
                                  status=c.NOT_RECORDED))
        else:
            out.rows += c.compare_cloud(rid, step.cloud, cloud, self.tol, name)
        if step.request.role == "view":  # kept for the fusion, not clustered
            return
        try:
            clusters = self._wait(m.Clusters, rid, "clusters from the profiler")
        except StepError as exc:
            out.rows.append(_failed(rid, "clusters", "clusters", _count(step.clusters), exc))
            return
        if step.clusters is None:
            out.rows.append(c.Row(rid, "clusters", "clusters", "-", str(len(clusters.ids)),
                                  status=c.NOT_RECORDED))
        else:
            out.rows += c.compare_clusters(rid, step.clusters, clusters, self.tol)
        for ps in step.profiles:
            if not self.profile(step, ps, clusters, out):
                break

    def profile(self, step: CaptureStep, ps: ProfileStep, clusters: m.Clusters,
                out: Outcome) -> bool:
        mode = ps.request.mode
        rid, name = step.request_id, f"profiles {mode}"
        targets_step, ik_step = f"targets {mode}", f"ik {mode}"
        if ps.profiles is None:
            out.rows.append(c.Row(rid, name, "profiles", "-", "-", status=c.NOT_RECORDED))
            return False
        request = ps.request
        if step.clusters is not None and request.cluster_ids == step.clusters.selected:
            request = m.ProfileRequest(**{**vars(request), "cluster_ids": list(clusters.selected)})
        answer = request.request_id  # the capture's, or the request's own (a survey's views)
        self._profile.put(request)
        try:
            profiles = self._wait(m.Profiles, answer, "profiles from the profiler")
        except StepError as exc:
            out.rows.append(_failed(rid, name, "profile points", len(ps.profiles.points), exc))
            return False
        out.rows += c.compare_profiles(rid, ps.profiles, profiles, self.tol)
        if ps.targets is None:  # cut off, or recorded without the targets service
            out.rows.append(c.Row(rid, targets_step, "targets", "-", "-",
                                  status=c.NOT_RECORDED))
            return True
        try:
            targets = self._wait(m.InspectionTargets, answer,
                                 "targets from the targets service")
        except StepError as exc:
            out.rows.append(_failed(rid, targets_step, "targets", len(ps.targets.camera_poses),
                                    exc))
            return False
        out.rows += c.compare_targets(rid, ps.targets, targets, self.tol, targets_step)
        self._new_counts[(targets.session_id, targets.iteration)] = len(targets.camera_poses)
        pair = Pair(rid, ps.request.mode, ps.targets, targets)
        out.pairs.append(pair)
        if ps.plan is None:
            out.rows.append(c.Row(rid, ik_step, "planned targets", "-", "-",
                                  status=c.NOT_RECORDED))
            return True
        if ps.seed is None:
            out.rows.append(c.Row(rid, ik_step, "arm joint state", "-", "-",
                                  status=c.MISSING_INPUT))
            log.warning("ik %s: missing the arm's joint state before the plan (%s)", rid,
                        self.keys.joint_state)
            return True
        pair.ik_start = ps.ik_start
        pair.new_ik_start = self._new_counts.get((targets.session_id, targets.iteration - 1),
                                                 ps.ik_start) if targets.iteration else 0
        pair.recorded_plan = ps.plan
        try:
            self._move_arm(ps.seed, rid)
            pair.new_plan = self.bus.query(self.keys.ik_query, _tail(targets, pair.new_ik_start),
                                           m.MotionPlan, timeout=self.timeout_s)[0]
        except (StepError, BusError) as exc:
            out.rows.append(_failed(rid, ik_step, "planned targets", len(ps.plan.q), exc))
            return True
        out.rows += c.compare_plans(rid, ps.plan, pair.new_plan, self.tol, ik_step)
        return True

    def _move_arm(self, q: np.ndarray, rid: str) -> None:
        """To where the recorded IK started; not at all when the arm is there already, so
        the seed stays bit for bit the recorded one."""
        if np.array_equal(q, self.arm_q):
            return
        cid = f"regress-{rid}-move-{time.monotonic_ns()}"
        self._motion.put(m.MotionCommand(request_id=cid, command="move_to", q=q.tolist()))
        result = self._wait(m.MotionResult, cid, "move of the simulated arm")
        if result.status != "completed":
            raise StepError(f"moving the arm to the recorded IK start: {result.status} "
                            f"{result.reason}")
        self.arm_q = np.asarray(q, float)


def unrequested_rows(step: CaptureStep) -> list[c.Row]:
    """A row per recorded profiles answer whose request is not on file: its input is
    missing, so it is not compared (and not dropped silently)."""
    rows = []
    for p in step.unrequested:
        log.warning("profiles %s (%s): missing the profile request (not on file)",
                    step.request_id, p.mode)
        rows.append(c.Row(step.request_id, f"profiles {p.mode}", "profile request",
                          f"{len(p.points)} profile points, no request", "not compared",
                          status=c.MISSING_INPUT))
    return rows


def _count(msg: m.Message | None) -> str:
    if msg is None:
        return "-"
    return str(len(msg.ids) if isinstance(msg, m.Clusters) else len(msg.points))


def _failed(rid: str, step: str, quantity: str, recorded: object, exc: Exception) -> c.Row:
    return c.Row(rid, step, quantity, str(recorded), f"error: {exc}", status=c.FAILED)


# -- the Rerun view ------------------------------------------------------------------------


def write_rrd(path: Path, pairs: list[Pair]) -> None:
    """Recorded and new targets side by side: camera positions coloured by reachability
    (green reachable, red not, grey unchecked), optical axes, surface points."""
    import rerun as rr
    import rerun.blueprint as rrb

    from services.viewer.scene import REACHABLE, TARGET_ARROW_M, UNREACHABLE

    rec = rr.RecordingStream("surfpath-regress")
    blueprint = rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(name="recorded", origin="/recorded"),
        rrb.Spatial3DView(name="new", origin="/new")), collapse_panels=True)
    rec.save(str(path), default_blueprint=blueprint)
    for side in ("recorded", "new"):
        rec.log(side, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for i, pair in enumerate(pairs):
        rec.set_time("step", sequence=i)
        for side, targets, plan, start in (
                ("recorded", pair.recorded, pair.recorded_plan, pair.ik_start),
                ("new", pair.new, pair.new_plan, pair.new_ik_start)):
            if targets is None:
                continue
            n = len(targets.camera_poses)
            colors = np.full((n, 3), 160, np.uint8)
            if plan is not None and len(plan.reachable) == n - start:
                colors[start:] = np.where(plan.reachable[:, None], REACHABLE, UNREACHABLE)
            positions = targets.camera_poses[:, :3]
            rec.log(f"{side}/targets", rr.Points3D(positions, colors=colors, radii=0.006,
                                                   labels=[str(j) for j in range(n)]))
            rec.log(f"{side}/targets/axes", rr.Arrows3D(
                origins=positions, vectors=c.camera_axes(targets.camera_poses) * TARGET_ARROW_M,
                colors=colors, radii=0.0015))
            rec.log(f"{side}/surface", rr.Points3D(targets.surface_points, radii=0.003,
                                                   colors=(250, 120, 40)))
            rec.log(f"{side}/request", rr.TextDocument(f"{pair.request_id} ({pair.mode}): "
                                                       f"{n} targets"))
    rec.flush()


# -- the command ---------------------------------------------------------------------------


def regress_config(args: argparse.Namespace, port: int, scene: str | None) -> Config:
    """The user's configuration on a private port, with the recording's scene (for the
    collision model) unless the user sets one."""
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    extra = [f"bus.router_listen={endpoint}", f"bus.connect={endpoint}",
             f"motion.sim_speed={SIM_SPEED}"]
    if scene and not any(o.startswith("camera.scene=") for o in args.overrides):
        import json

        extra.append(f"camera.scene={json.dumps(scene)}")
    return load_config(args.config, [*extra, *args.overrides])


def service_env(args: argparse.Namespace, config: Config) -> dict[str, str]:
    import json

    from services.session.up import bus_env_for, override_env

    env = {**bus_env_for(config), **override_env(args.config, args.overrides),
           "SURFPATH__MOTION__SIM_SPEED": str(SIM_SPEED),
           "SURFPATH__CAMERA__SCENE": json.dumps(config.camera.scene)}
    return env


@command("surfpath regress", (RecordingError, FileNotFoundError))
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="surfpath regress", description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n")[-1])
    parser.add_argument("file", type=Path, help="MCAP recording")
    add_config_args(parser)
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the rows as JSON")
    parser.add_argument("--junit", type=Path, metavar="OUT.xml",
                        help="write a JUnit report: one test case per step")
    parser.add_argument("--rrd", type=Path, metavar="OUT.rrd",
                        help="write a Rerun recording: recorded and new targets side by side")
    parser.add_argument("--position-tol", type=float, default=c.Tolerances.position_m,
                        metavar="M", help="largest position difference that agrees (m)")
    parser.add_argument("--angle-tol", type=float, default=c.Tolerances.angle_deg,
                        metavar="DEG", help="largest normal or axis difference that agrees")
    parser.add_argument("--joint-tol", type=float, default=c.Tolerances.joint_rad,
                        metavar="RAD", help="largest IK joint difference that agrees")
    parser.add_argument("--details", action="store_true",
                        help="print every compared quantity, not one line per step")
    parser.add_argument("--timeout", type=float, default=60.0, metavar="S",
                        help="longest wait for one service answer")
    args = parser.parse_args(argv)
    setup_logging("regress")
    existing_file(args.file)
    if min(args.position_tol, args.angle_tol, args.joint_tol) < 0:
        raise UsageError("tolerances must not be negative")
    tol = c.Tolerances(args.position_tol, args.angle_tol, args.joint_tol)
    from services.session.demo import _free_port
    from services.session.up import Stack, load_compose, select

    probe = load_config(args.config, args.overrides)  # a typo fails here, before any start
    recorded = read_steps(args.file, Keys(probe.bus.prefix))
    if recorded.truncated:
        print(f"{args.file} is truncated ({recorded.truncation_reason}): regressing the steps "
              f"of its {recorded.messages} messages up to its last complete chunk")
    if not recorded.captures:
        raise UsageError(f"{args.file} holds no capture request ({probe.bus.prefix}/sampler/"
                         "capture): nothing to regress")
    lacking = [(s.request_id, s.missing_inputs(Keys(probe.bus.prefix)))
               for s in recorded.captures]
    if all(why for _, why in lacking):
        for rid, why in lacking:
            print(f"capture {rid}: missing {why}")
        print(f"cannot regress {args.file}: no capture has its inputs")
        return 2
    config = regress_config(args, _free_port(), recorded.scene)
    print(f"collision scene: {config.camera.scene} ("
          f"{'from the recording' if recorded.scene else 'from the configuration'})")
    services = select(load_compose(), [], list(PROCESSING))
    logs = Path(tempfile.mkdtemp(prefix="surfpath-regress-")) / "services.log"
    stack = Stack(services, service_env(args, config), log_file=logs)
    t0 = time.monotonic()
    stack.start()
    try:
        with Bus(config, "regress") as bus:
            missing = stack.wait_ready(bus, 90.0)
            if missing:
                print(f"surfpath regress: services not alive after 90 s: "
                      f"{', '.join(sorted(missing))} (log: {logs})")
                return 2
            log.info("services alive in %.1f s", time.monotonic() - t0)
            regression = Regression(bus, config, recorded, tol, args.timeout)
            time.sleep(0.3)  # its subscriptions and queryable, and the services', are known
            outcome = regression.run()
    finally:
        stack.stop()
    rows = outcome.rows
    print(c.details(rows) if args.details else c.table(rows))
    report = {"recording": str(args.file), "overrides": args.overrides,
              "tolerances": vars(tol), "truncated": recorded.truncated,
              "steps": [{"request_id": r, "step": s, "outcome": o}
                        for r, s, o, _ in c.step_summary(rows)]}
    if args.json:
        c.write_json(args.json, report, rows)
    if args.junit:
        c.write_junit(args.junit, f"surfpath regress {args.file.name}", rows)
    if args.rrd:
        write_rrd(args.rrd, outcome.pairs)
    steps = c.step_summary(rows)
    differ = [f"{s} {r}" for r, s, o, _ in steps if o in (c.DIFFERS, c.FAILED)]
    lacking = [f"{s} {r}" for r, s, o, _ in steps if o == c.MISSING_INPUT]
    compared = [s for s in steps if s[2] in (c.SAME, c.DIFFERS, c.FAILED)]
    cut = [f"{s} {r}" for r, s, o, _ in steps if o == c.NOT_RECORDED]
    if cut:
        print(f"not compared, their outputs are not in the recording (it ends before them, "
              f"or they were not recorded): {', '.join(cut)}")
    if differ:
        print(f"DIFFERS: {len(differ)} of {len(compared)} steps: {', '.join(differ)} "
              f"(service log: {logs})")
        return 1
    if lacking:
        print(f"cannot regress: the recording lacks the inputs of {', '.join(lacking)}")
        return 2
    if not compared:
        print("nothing compared: the recording holds the outputs of no step")
        return 2
    print(f"agree: all {len(compared)} compared steps within tolerance")
    shutil.rmtree(logs.parent, ignore_errors=True)  # kept when something differs
    return 0
