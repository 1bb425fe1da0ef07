"""Perception benchmark: wall time from the last of s frames to the profiles, 640x480,
default scene (the aerofoil seen from down_med), s = 1, 5, 10, with the time per stage.

Two figures per s:
- `pipeline`: the stage functions in one process. Frames 1..s-1 are turned into clouds
  before the clock starts, as the sampler does while the camera takes the next frame; the
  clock runs from the last frame to the profiles (default mode, centre-x).
- `bus`: the sampler and profiler services as their own processes on a real Zenoh bus
  (router, a camera queryable answering with pre-rendered frames at 30 fps, a session). The clock runs from the camera sending
  the last frame to the session receiving the Profiles; the ProfileRequest is sent with the
  capture, so nothing waits on the session. Includes encoding, transport and decoding of
  the merged cloud (s x ~100k points).
Target: <= 150 ms for s = 5. The machine has 2 cores shared with other work: pessimistic.

    .venv/bin/python -m benchmarks.bench_perception [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common.bus import Bus, run_router
from common.config import Config, load_config
from common.messages import CaptureRequest, ProfileRequest, Profiles, RgbdFrame
from common.scene import load_scene
from services.profiler.pipeline import process_cloud, profile
from services.sampler.pipeline import Timings, frame_cloud, merge_samples

SAMPLES = (1, 5, 10)


def render(n: int, config: Config) -> list[RgbdFrame]:
    from services.camera.sim import SimulatedCamera

    scene = load_scene("default")
    camera = SimulatedCamera(scene, config.camera)
    q = np.array(config.start_poses[scene.start_pose].joints)
    return [camera.render(q, seq=i) for i in range(n)]


def pipeline_once(frames: list[RgbdFrame], config: Config) -> tuple[float, dict[str, float]]:
    params = config.pipeline
    early = Timings()
    clouds = [frame_cloud(f, params, early) for f in frames[:-1]]
    t0 = time.perf_counter()
    timings = Timings()
    clouds.append(frame_cloud(frames[-1], params, timings))
    merged = merge_samples(frames, clouds, params, timings)
    result = process_cloud(merged.points, merged.viewpoint, merged.view_axis, params)
    profiles, profile_timings = profile(result, params.profile_mode, [], params)
    total = (time.perf_counter() - t0) * 1e3
    assert profiles and len(profiles[0].points) > 10
    return total, {**timings, **result.timings, **{f"profile_{k}": v
                                                    for k, v in profile_timings.items()}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bus_runs(frames: list[RgbdFrame], samples: tuple[int, ...], repeats: int) -> dict[int, list]:
    """The sampler and profiler as their own processes, as deployed; camera and session here."""
    port = _free_port()
    ep = f'["tcp/127.0.0.1:{port}"]'
    config = load_config(overrides=[f"bus.router_listen={ep}", f"bus.connect={ep}"], env={})
    stop = threading.Event()
    router = threading.Thread(target=run_router, args=(config, stop), daemon=True)
    router.start()
    time.sleep(0.3)
    env = {**os.environ, "SURFPATH__BUS__ROUTER_LISTEN": ep, "SURFPATH__BUS__CONNECT": ep,
           "SURFPATH_LOG": "WARNING"}
    procs = [subprocess.Popen([sys.executable, "-m", f"services.{name}"], env=env,
                              cwd=Path(__file__).resolve().parents[1])
             for name in ("sampler", "profiler")]
    buses = [Bus(config, name) for name in ("camera", "session")]
    camera_bus, session = buses
    last_sent = {}

    def answer(request: CaptureRequest):
        for i, frame in enumerate(frames[:request.samples]):
            if i:
                time.sleep(1 / 30)  # the camera's frame period
            last_sent[request.request_id] = time.perf_counter()
            yield frame

    camera_bus.queryable(camera_bus.keys.camera_frames_query("d435"), CaptureRequest, answer)
    received: dict[str, float] = {}
    done = threading.Condition()

    def on_profiles(p: Profiles) -> None:
        with done:
            received[p.request_id] = time.perf_counter()
            done.notify_all()

    session.subscribe(session.keys.profiles, Profiles, on_profiles)
    capture = session.publisher(session.keys.capture, CaptureRequest)
    request = session.publisher(session.keys.profile_request, ProfileRequest)
    out: dict[int, list] = {s: [] for s in samples}
    try:
        missing = session.wait_for_services(["sampler", "profiler"], timeout=60)
        if missing:
            raise RuntimeError(f"services did not come up: {sorted(missing)}")
        for s in samples:
            for r in range(repeats + 1):  # the first run warms up
                rid = f"bench-{s}-{r}"
                capture.put(CaptureRequest(request_id=rid, samples=s))
                request.put(ProfileRequest(request_id=rid, mode="centre-x"))
                with done:
                    if not done.wait_for(lambda rid=rid: rid in received, timeout=30):
                        raise RuntimeError(f"no profiles for {rid}")
                if r:
                    out[s].append((received[rid] - last_sent[rid]) * 1e3)
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(10)
        for bus in buses:
            bus.close()
        stop.set()
    return out


def _figures(values: list[float]) -> dict[str, float]:
    return {"median_ms": round(float(np.median(values)), 1),
            "p95_ms": round(float(np.percentile(values, 95)), 1)}


def run(quick: bool) -> dict:
    repeats = 3 if quick else 10
    config = load_config(env={})
    frames = render(max(SAMPLES), config)
    figures: dict = {"resolution": "640x480", "scene": "default", "repeats": repeats}
    for s in SAMPLES:
        totals, stages = [], {}
        pipeline_once(frames[:s], config)  # warm-up
        for _ in range(repeats):
            total, timings = pipeline_once(frames[:s], config)
            totals.append(total)
            for k, v in timings.items():
                stages.setdefault(k, []).append(v)
        figures[f"pipeline_s{s}"] = {**_figures(totals), "stages_median_ms": {
            k: round(float(np.median(v)), 2) for k, v in stages.items()}}
    for s, values in bus_runs(frames, SAMPLES, repeats).items():
        figures[f"bus_s{s}"] = _figures(values)
    figures["target_s5_ms"] = 150.0
    figures["meets_target_s5"] = figures["bus_s5"]["median_ms"] <= 150.0
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 repeats instead of 10")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.quick), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
