"""The stack as a user runs it: last camera frame to profiles and to the checked motion plan,
and the memory of every service, at the default configuration.

Every service of compose.yaml, the viewer included, started the way `surfpath up` starts
them (supervisord, one process each, `Stack` of services/session/up.py) on a private
loopback port; the viewer saves its Rerun recording to a file instead of streaming to a
live viewer, the recorder writes every stream (30 fps camera frames too) to MCAP. The
bench asks the session service for inspections (`surfpath inspect --yes --no-execute
--samples S`, default mode and scene): the session captures, takes the clusters, sends the
profile request when they arrive, waits for the targets and sends them to the motion
service's IK query, whose answer is the checked plan.

Clock (CLOCK_MONOTONIC, read first thing in the bench's Zenoh callbacks): it starts when
the last frame of the capture (its seq from the camera's log line `capture <id>: N frames,
seq a..b`) arrives on the camera's frame stream, which the camera publishes just before it
hands the frame to the capture query; it stops when the profiles (`perception_latency_ms`)
or the motion plan (`capture_to_plan_ms`; motion publishes it on motion/plan as it answers
the session's IK query with it) arrive. The start is one frame's bus hop late and the end
one small message's hop: the figures are short by the difference, a millisecond or two
(bench_bus). Median and p95 over the repeats, after one warm-up inspection (reported
apart); the arrival of every message in between, the session's step times and the stage
timings the services put in their messages show where the time goes.

Baseline, in the same run before the stack starts: the same stages called in this
process on frames of the same scene (`in_process_ms`; s = 1 and 5 only with --quick,
once each; else 10 repeats): frames 1..s-1 turned into clouds
before the clock starts (as a sampler could while the camera renders the next frame),
then the last frame's cloud, the merge, clusters, profiles, targets and `plan_path` with
the scene's collision checker, no bus and no other service running.

`stack_rss_mb`: resident memory of every service process (children included) after the
inspections, and the total.

The survey (`[survey]`, on by default) is off here: with it the plan follows the survey's
moves to its views and their captures (seconds of arm motion; the session's `survey` step
time), and the latency measured is that of the processing chain from one capture to its
checked plan, which the fused capture's plan goes through again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import re
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from benchmarks.bench_bus import free_port
from benchmarks.soak import rss_mb
from common import messages as m
from common.bus import Bus
from common.config import Config, load_config
from common.pipeline import Timings
from common.scene import load_scene
from services.motion.collision import CollisionChecker, load_scene_obstacles
from services.motion.ik import IkSettings, IkSolver
from services.motion.plan import plan_path
from services.motion.trajectory import Limits
from services.profiler.pipeline import process_cloud, profile
from services.sampler.pipeline import frame_cloud, merge_samples
from services.session.client import run_session
from services.session.up import Stack, bus_env_for, load_compose, select
from services.targets.generate import TargetParams, plan_targets

SAMPLES = (1, 5, 10)
PLAN_SAMPLES = (1, 5)  # capture_to_plan_ms
FRAMES_KEPT = 600
MAX_NOT_SEEN = 3  # inspections not timed because the bench missed their last frame
# Messages between the last frame and the plan, in the order a capture makes them.
STEPS = (("cloud", m.PointCloud), ("clusters", m.Clusters),
         ("profile_request", m.ProfileRequest), ("profiles", m.Profiles),
         ("targets", m.InspectionTargets), ("motion_plan", m.MotionPlan))


class Arrivals:
    """When each message of interest reached this process (monotonic ns, read first thing
    in the Zenoh callback), by request id, and when each camera frame did, by seq. The
    payloads are decoded on a worker thread, so a big one never delays the next stamp."""

    def __init__(self, bus: Bus, camera_id: str):
        self.lock = threading.Lock()
        self.frames: dict[int, int] = {}
        self.messages: dict[tuple[str, str], tuple[int, dict[str, Any]]] = {}
        self.captures: dict[str, str] = {}  # session id -> capture request id
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._worker = threading.Thread(target=self._decode, name="bench-arrivals",
                                        daemon=True)
        self._worker.start()
        k = bus.keys
        kinds = [("frame", k.camera_frame(camera_id)), ("capture", k.capture)]
        kinds += [(name, getattr(k, name)) for name, _ in STEPS]
        self._subs = [bus.session.declare_subscriber(key, self._on(name))
                      for name, key in kinds]

    def _on(self, name: str):
        def on_sample(sample: Any) -> None:
            self._queue.put((name, time.monotonic_ns(), sample.payload.to_bytes()))
        return on_sample

    def _decode(self) -> None:
        classes = {"frame": m.RgbdFrame, "capture": m.CaptureRequest, **dict(STEPS)}
        while True:
            item = self._queue.get()
            if item is None:
                return
            name, t, payload = item
            msg = classes[name].decode(payload)
            with self.lock:
                if name == "frame":
                    self.frames[msg.seq] = t
                    while len(self.frames) > FRAMES_KEPT:
                        del self.frames[next(iter(self.frames))]
                elif name == "capture":
                    self.captures[msg.session_id] = msg.request_id
                else:  # what the figures need, not the clouds
                    self.messages[(name, msg.request_id)] = (t, {
                        "timings_ms": dict(getattr(msg, "timings_ms", {})),
                        "targets": len(msg.q) if name == "motion_plan" else None,
                        "reachable": int(msg.reachable.sum()) if name == "motion_plan"
                        else None})

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._queue.put(None)
        self._worker.join(10)


class FrameNotSeen(RuntimeError):
    """The capture's last frame did not reach the bench: the stream is best effort, and
    drops under congestion (the services' messages are reliable: losing one fails)."""


def last_frame_seq(log_file: Path, capture_id: str, timeout: float = 10.0) -> int:
    """The seq of the capture's last frame, from the camera's log line."""
    pattern = re.compile(rf"capture {re.escape(capture_id)}: \d+ frames, seq \d+\.\.(\d+)")
    deadline = time.monotonic() + timeout
    while True:
        found = pattern.search(log_file.read_text(errors="replace"))
        if found:
            return int(found.group(1))
        if time.monotonic() > deadline:
            raise RuntimeError(f"the camera logged no 'capture {capture_id}: ... seq' line "
                               f"(in {log_file})")
        time.sleep(0.1)


def service_pids(stack: Stack) -> dict[str, int]:
    """Each compose service's process under the stack's supervisord, by its command."""
    pids = {}
    for child in psutil.Process(stack.proc.pid).children():
        cmd = child.cmdline()
        for name in stack.services:
            if f"services.{name}" in cmd:
                pids[name] = child.pid
    return pids


def inspect_once(bus: Bus, arrivals: Arrivals, log_file: Path, samples: int,
                 timeout: float) -> dict[str, Any]:
    """One inspection through the session; the arrivals after the capture's last frame."""
    final = run_session(bus, "inspect", {"yes": True, "execute": False, "samples": samples},
                        timeout=timeout, echo=lambda _line: None)
    if final.state != "done":
        raise RuntimeError(f"inspection with s = {samples} ended {final.state}: {final.message}")
    with arrivals.lock:
        capture_id = arrivals.captures.get(final.request_id)
    if capture_id is None:
        raise RuntimeError(f"no capture request seen for session {final.request_id}")
    seq = last_frame_seq(log_file, capture_id)
    deadline = time.monotonic() + 5.0
    while True:  # the plan's publication may trail the session's final status
        with arrivals.lock:
            t_frame = arrivals.frames.get(seq)
            got = {name: arrivals.messages.get((name, capture_id)) for name, _ in STEPS}
        if t_frame is not None and all(got.values()):
            break
        if time.monotonic() > deadline:
            lost = [n for n, v in got.items() if v is None]
            if lost:
                raise RuntimeError(f"capture {capture_id}: never received {', '.join(lost)}")
            raise FrameNotSeen(f"capture {capture_id}: frame {seq} not seen on the stream")
        time.sleep(0.05)
    after = {name: (t - t_frame) / 1e6 for name, (t, _) in got.items()}
    timings = {name: info["timings_ms"] for name, (_, info) in got.items()
               if info["timings_ms"]}
    plan = got["motion_plan"][1]
    return {"samples": samples, "after_last_frame_ms": after, "service_timings_ms": timings,
            "targets": plan["targets"], "reachable": plan["reachable"],
            "session_timings_ms": final.outcome.get("summary", {}).get("timings_ms", {})}


def _stats(values: list[float]) -> dict[str, float]:
    return {"median": round(float(np.median(values)), 1),
            "p95": round(float(np.percentile(values, 95)), 1)}


def _gaps(after: dict[str, float]) -> dict[str, float]:
    """Each message's arrival after the one before it (the first: after the last frame)."""
    names = [name for name, _ in STEPS]
    return {name: after[name] - (after[names[i - 1]] if i else 0.0)
            for i, name in enumerate(names)}


def _medians(dicts: list[dict[str, float]]) -> dict[str, float]:
    keys = dict.fromkeys(k for d in dicts for k in d)
    return {k: round(float(np.median([d[k] for d in dicts if k in d])), 2) for k in keys}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    after = [r["after_last_frame_ms"] for r in runs]
    out = {"repeats": len(runs),
           "last_frame_to_profiles_ms": _stats([a["profiles"] for a in after]),
           "last_frame_to_plan_ms": _stats([a["motion_plan"] for a in after]),
           "arrival_after_last_frame_ms_median": _medians(after),
           "gap_from_previous_ms_median": _medians([_gaps(a) for a in after]),
           "targets": runs[-1]["targets"], "reachable": runs[-1]["reachable"],
           "session_timings_ms_median": _medians([r["session_timings_ms"] for r in runs])}
    out["service_timings_ms_median"] = {
        name: _medians([r["service_timings_ms"][name] for r in runs
                        if name in r["service_timings_ms"]])
        for name in dict.fromkeys(n for r in runs for n in r["service_timings_ms"])}
    return out


def in_process(config: Config, frames: list[m.RgbdFrame], samples: tuple[int, ...],
               repeats: int) -> dict[str, Any]:
    """Last frame to profiles and to the checked plan, the stages called directly."""
    params, motion = config.pipeline, config.motion
    scene = config.camera.scene
    solver = IkSolver(IkSettings.from_config(motion),
                      collision=CollisionChecker(load_scene_obstacles(scene))
                      if motion.check_collisions else None)
    limits = Limits.scaled(motion.velocity_scale, motion.acceleration_scale)
    q_start = np.array(config.start_poses[load_scene(scene).start_pose].joints)
    target_params = TargetParams.from_config(params)

    def once(s: int) -> tuple[float, float]:
        early = Timings()
        clouds = [frame_cloud(f, params, early) for f in frames[:s - 1]]
        t0 = time.perf_counter()
        timings = Timings()
        clouds.append(frame_cloud(frames[s - 1], params, timings))
        merged = merge_samples(frames[:s], clouds, params, timings)
        result = process_cloud(merged.points, merged.viewpoint, merged.view_axis, params)
        profiles, _ = profile(result, params.profile_mode, [], params)
        t_profiles = time.perf_counter()
        points = np.concatenate([p.points for p in profiles])
        normals = np.concatenate([p.normals for p in profiles])
        ids = np.concatenate([np.full(len(p.points), i, np.int32)
                              for i, p in enumerate(profiles)])
        targets = plan_targets(points, normals, ids, target_params)
        plan_path(solver, "baseline", targets.camera_poses, q_start, limits, "camera",
                  motion.free_roll, motion.unreachable_policy, params.tgt_motion_delay)
        return (t_profiles - t0) * 1e3, (time.perf_counter() - t0) * 1e3

    once(1)  # warm-up
    out = {}
    for s in samples:
        got = [once(s) for _ in range(repeats)]
        out[f"s{s}"] = {"last_frame_to_profiles_ms": round(float(np.median(
            [g[0] for g in got])), 1), "last_frame_to_plan_ms": round(float(np.median(
                [g[1] for g in got])), 1)}
    return out


def render(config: Config, n: int) -> list[m.RgbdFrame]:
    """n frames of the configured scene from its start pose, 1/fps apart."""
    from services.camera.sim import SimulatedCamera

    scene = load_scene(config.camera.scene)
    camera = SimulatedCamera(scene, config.camera)
    q = np.array(config.start_poses[scene.start_pose].joints)
    return [camera.render(q, seq=i, stamp=1000.0 + i / config.camera.fps) for i in range(n)]


def run(quick: bool = False) -> dict[str, Any]:
    repeats = {s: 1 if quick else 10 for s in SAMPLES}
    config = load_config(env={})
    baseline_samples = PLAN_SAMPLES if quick else SAMPLES
    baseline = in_process(config, render(config, max(baseline_samples)), baseline_samples,
                          1 if quick else 10)
    tmp = Path(tempfile.mkdtemp(prefix="surfpath-bench-stack-"))
    endpoint = f'["tcp/127.0.0.1:{free_port()}"]'
    config = load_config(overrides=[f"bus.router_listen={endpoint}", f"bus.connect={endpoint}"],
                         env={})
    env = bus_env_for(config)
    env.update({"SURFPATH__RECORDER__DIRECTORY": json.dumps(str(tmp / "recordings")),
                "SURFPATH__SESSION__PATHS_DIRECTORY": json.dumps(str(tmp / "paths")),
                "SURFPATH__SHOTS__DIRECTORY": json.dumps(str(tmp / "inspections")),
                # the processing chain from one capture: a survey puts its views' moves
                # and captures between the capture and the plan (see the module docstring)
                "SURFPATH__SURVEY__ENABLED": "false",
                "SURFPATH_LOG": "INFO"})  # the camera's capture lines name the frames
    services = select(load_compose(), ["viewer"])
    viewer = services["viewer"]
    services["viewer"] = dataclasses.replace(viewer, command=[
        c for c in viewer.command if c != "--connect"] + ["--save", str(tmp / "view.rrd")])
    log_file = tmp / "services.log"
    stack = Stack(services, env, log_file=log_file)
    bus = Bus(config, "bench-stack")
    bus.track_alive()
    arrivals = Arrivals(bus, config.camera.camera_id)
    t0 = time.monotonic()
    stack.start()
    try:
        missing = stack.wait_ready(bus, 180)
        if missing:
            raise RuntimeError(f"not alive: {', '.join(sorted(missing))} (see {log_file})")
        started_s = time.monotonic() - t0
        pids = service_pids(stack)
        if set(pids) != set(services):
            raise RuntimeError(f"no process found for {sorted(set(services) - set(pids))}")
        timeout = config.session.step_timeout_s
        not_seen: list[str] = []

        def inspect(samples: int) -> dict[str, Any]:
            """An inspection; again, up to MAX_NOT_SEEN in all, when the bench missed its
            last frame (the inspection itself went well: it is only not timed)."""
            while True:
                try:
                    return inspect_once(bus, arrivals, log_file, samples, timeout)
                except FrameNotSeen as exc:
                    not_seen.append(str(exc))
                    if len(not_seen) > MAX_NOT_SEEN:
                        raise

        warm = inspect(config.pipeline.samples)
        runs: dict[int, list] = {s: [] for s in SAMPLES}
        for s in SAMPLES:
            for _ in range(repeats[s]):
                runs[s].append(inspect(s))
        now = service_pids(stack)
        restarted = sorted(n for n in pids if now.get(n) != pids[n])
        if restarted:
            raise RuntimeError(f"restarted during the bench: {', '.join(restarted)}")
        rss = {name: round(rss_mb(pid), 1) for name, pid in sorted(pids.items())}
        rss["total"] = round(sum(rss.values()), 1)
    finally:
        arrivals.close()
        bus.close()
        stack.stop()
    shutil.rmtree(tmp, ignore_errors=True)
    by_s = {f"s{s}": summarise(runs[s]) for s in SAMPLES}
    return {
        "scene": config.camera.scene, "mode": config.pipeline.profile_mode,
        "camera_fps": config.camera.fps, "services": sorted(services), "startup_s":
        round(started_s, 1), "warm_up_inspection": {
            "samples": warm["samples"],
            "last_frame_to_plan_ms": round(warm["after_last_frame_ms"]["motion_plan"], 1)},
        **by_s,
        "last_frames_not_seen": not_seen,
        "perception_latency_ms": {k: by_s[k]["last_frame_to_profiles_ms"] for k in by_s},
        "capture_to_plan_ms": {f"s{s}": by_s[f"s{s}"]["last_frame_to_plan_ms"]
                               for s in PLAN_SAMPLES},
        "stack_rss_mb": rss,
        "in_process_ms": baseline,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 repeat instead of 10")
    args = parser.parse_args(argv)
    figures = run(args.quick)
    print(json.dumps(figures, indent=2))
    for s in SAMPLES:
        f = figures[f"s{s}"]
        print(f"s = {s:>2}: last frame -> profiles {f['last_frame_to_profiles_ms']['median']:.0f} "
              f"ms (p95 {f['last_frame_to_profiles_ms']['p95']:.0f}), -> checked plan "
              f"{f['last_frame_to_plan_ms']['median']:.0f} ms "
              f"(p95 {f['last_frame_to_plan_ms']['p95']:.0f}), {f['targets']} targets")
    print(f"baseline, the stages in one process: {figures['in_process_ms']}")
    print(f"resident memory: {figures['stack_rss_mb']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
