"""Overload: an inspection while another client floods the command keys, against idle.

The whole stack runs as `surfpath up` runs it (every compose service under supervisord,
camera and recorder on, default configuration) on a free loopback port. The inspection
is `surfpath inspect --yes --no-execute` (centre-x), timed from the session command to
its final status. Idle: the median of `--runs` inspections on a quiet stack. Flood: a
separate client process (a bus client like any other) publishes `--captures`
CaptureRequests of 10 frames each to sampler/capture and as many ProfileRequests for
unknown captures to profiler/request as fast as it can; the inspection starts as soon as
the flood is sent. Then the same with ten times as many. The flooding client counts the
answers to its requests: every one must get a cloud or an error report naming it.

Memory: the resident set of every service (its supervisord pid, children included),
sampled every 0.1 s: its peak during `WARM_CAPTURES` captures of the flood's size with no
flood (the working set one such capture needs, which the services give back after it),
its value at rest before the floods, its peak during each flood and its value 5 s after
the flood. The bound checked: no service's peak during a flood is more than
`GROWTH_LIMIT_MB` above its peak of one such capture (or its value at rest, if higher),
and 5 s after the flood none is more than `GROWTH_LIMIT_MB` above its value at rest.

    .venv/bin/python -m benchmarks.overload [--runs 3] [--captures 2000] [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from benchmarks.soak import _free_port, rss_mb
from common import messages as m
from common.bus import Bus
from common.config import Config, load_config
from services.session.client import run_session
from services.session.up import Stack, bus_env_for, load_compose, select

GROWTH_LIMIT_MB = 50.0
SETTLE_S = 5.0
FLOOD_SAMPLES = 10
# A 10-frame cloud keeps 4 to 6 of its samples (the histogram vote on noisy counts):
# a few of them show the working set of the largest, which the flood's may be.
WARM_CAPTURES = 3
ROOT = Path(__file__).resolve().parents[1]


def flood(config: Config, captures: int, profiles: int, answer_timeout: float) -> dict[str, Any]:
    """Publish the flood, then wait for an answer to every request; the counts."""
    tag = uuid.uuid4().hex[:6]  # request ids of this flood only
    bus = Bus(config, f"flood-{tag}")
    answered: dict[str, str] = {}
    lock = threading.Lock()
    done = threading.Event()
    ids = ({f"flood-{tag}-c{i}" for i in range(captures)}
           | {f"flood-{tag}-p{i}" for i in range(profiles)})

    def note(request_id: str, how: str) -> None:
        with lock:
            if request_id in ids and request_id not in answered:
                answered[request_id] = how
                if len(answered) == len(ids):
                    done.set()

    def on_error(e: m.ErrorReport) -> None:
        for request_id in e.answers:
            note(request_id, e.refused or "error")

    bus.subscribe(bus.keys.error, m.ErrorReport, on_error)
    bus.subscribe(bus.keys.cloud, m.PointCloud, lambda c: note(c.request_id, "served"))
    capture = bus.publisher(bus.keys.capture, m.CaptureRequest)
    request = bus.publisher(bus.keys.profile_request, m.ProfileRequest)
    bus.wait_for_services(["sampler", "profiler"], 30)
    time.sleep(0.5)  # our subscriptions and publishers matched on the router
    t0 = time.monotonic()
    for i in range(max(captures, profiles)):
        if i < captures:
            capture.put(m.CaptureRequest(request_id=f"flood-{tag}-c{i}", samples=FLOOD_SAMPLES))
        if i < profiles:
            request.put(m.ProfileRequest(request_id=f"flood-{tag}-p{i}"))
    sent_s = time.monotonic() - t0
    print(json.dumps({"sent_s": round(sent_s, 3)}), flush=True)
    done.wait(answer_timeout)
    with lock:
        kinds: dict[str, int] = {}
        for how in answered.values():
            kinds[how] = kinds.get(how, 0) + 1
        unanswered = sorted(ids - set(answered))
    bus.close()
    return {"sent": len(ids), "sent_s": round(sent_s, 3), "answered": len(answered),
            "answer_s": round(time.monotonic() - t0, 1), "answers": kinds,
            "unanswered": len(unanswered), "unanswered_first": unanswered[:5]}


def _flood_main(args: argparse.Namespace) -> int:
    config = load_config(overrides=json.loads(args.flood_config), env={})
    print(json.dumps(flood(config, args.captures, args.captures, args.answer_timeout)),
          flush=True)
    return 0


class Memory:
    """RSS of every service, sampled in a thread; `peak()` since the last `reset()`."""

    def __init__(self, stack: Stack):
        self.stack = stack
        self.names = list(stack.services)
        # once: supervisorctl is a Python process of its own, too costly to run per sample
        self.pids = {name: stack.pid_of(name) for name in self.names}
        self._peak: dict[str, float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def now(self) -> dict[str, float]:
        return {name: rss_mb(pid) for name, pid in self.pids.items()}

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            sample = self.now()
            with self._lock:
                for name, mb in sample.items():
                    self._peak[name] = max(self._peak.get(name, 0.0), mb)

    def reset(self) -> None:
        with self._lock:
            self._peak = {}

    def peak(self) -> dict[str, float]:
        with self._lock:
            return dict(self._peak)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


def inspect(bus: Bus) -> tuple[float, str]:
    t0 = time.monotonic()
    try:
        final = run_session(bus, "inspect", {"yes": True, "mode": "centre-x", "execute": False},
                            timeout=120, echo=lambda s: None)
        state = final.state if final.state == "done" else f"{final.state}: {final.message}"
    except (RuntimeError, TimeoutError) as exc:
        state = f"error: {exc}"
    return time.monotonic() - t0, state


def warm_up_capture(bus: Bus) -> None:
    """One capture of the flood's size, its cloud clustered: the working set of that
    capture counts as the services' memory before the flood, not as growth."""
    got = threading.Event()
    rid = f"warm-{uuid.uuid4().hex[:6]}"
    sub = bus.subscribe(bus.keys.clusters, m.Clusters,
                        lambda c: c.request_id == rid and got.set())
    pub = bus.publisher(bus.keys.capture, m.CaptureRequest)
    time.sleep(0.5)
    pub.put(m.CaptureRequest(request_id=rid, samples=FLOOD_SAMPLES))
    if not got.wait(60):
        raise RuntimeError("the warm-up capture got no clusters")
    sub.undeclare()
    pub.undeclare()


def flooded_inspection(bus: Bus, overrides: list[str], captures: int, memory: Memory,
                       answer_timeout: float) -> dict[str, Any]:
    memory.reset()
    proc = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.overload", "--flood-config", json.dumps(overrides),
         "--captures", str(captures), "--answer-timeout", str(answer_timeout)],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    first = proc.stdout.readline()  # the flood is sent
    if not first:
        raise RuntimeError("the flooding client died before sending")
    seconds, state = inspect(bus)
    out, _ = proc.communicate(timeout=answer_timeout + 60)
    answers = json.loads(out.strip().splitlines()[-1])
    time.sleep(SETTLE_S)
    return {"inspection_s": round(seconds, 2), "state": state, "flood": answers,
            "rss_peak_mb": memory.peak(), "rss_after_mb": memory.now()}


def run(runs: int, captures: int, quick: bool) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="surfpath-overload-"))
    endpoint = f'["tcp/127.0.0.1:{_free_port()}"]'
    overrides = [f"bus.router_listen={endpoint}", f"bus.connect={endpoint}"]
    config = load_config(overrides=overrides, env={})
    env = bus_env_for(config)
    env.update({"SURFPATH__RECORDER__DIRECTORY": json.dumps(str(tmp / "rec")),
                "SURFPATH__SESSION__PATHS_DIRECTORY": json.dumps(str(tmp / "paths")),
                "SURFPATH__SHOTS__DIRECTORY": json.dumps(str(tmp / "inspections"))})
    stack = Stack(select(load_compose(), []), env, log_file=tmp / "services.log")
    bus = Bus(config, "overload")
    bus.track_alive()
    stack.start()
    memory: Memory | None = None
    try:
        missing = stack.wait_ready(bus, 120)
        if missing:
            raise RuntimeError(f"not alive: {', '.join(sorted(missing))} (see {tmp}/services.log)")
        inspect(bus)  # warm-up: every service has loaded its models and served once
        memory = Memory(stack)
        for _ in range(WARM_CAPTURES):  # and the sampler and profiler flood-sized ones
            warm_up_capture(bus)
        one_capture = memory.peak()
        idle = [inspect(bus) for _ in range(runs)]
        time.sleep(0.5)
        before = memory.now()
        floods = {}
        for factor in (1,) if quick else (1, 10):
            n = captures * factor
            floods[f"{factor}x"] = flooded_inspection(bus, overrides, n, memory,
                                                      answer_timeout=60.0 + n / 200.0)
            floods[f"{factor}x"]["captures"] = floods[f"{factor}x"]["profile_requests"] = n
        restarted = [name for name in stack.services if stack.pid_of(name) != memory.pids[name]]
        return {"idle_s": [round(s, 2) for s, _ in idle],
                "idle_states": [state for _, state in idle],
                "idle_median_s": round(statistics.median(s for s, _ in idle), 2),
                "rss_before_mb": before, "rss_one_capture_peak_mb": one_capture,
                "floods": floods, "restarted": restarted,
                "log": str(tmp / "services.log")}
    finally:
        if memory is not None:
            memory.close()
        bus.close()
        stack.stop()


def verdict(figures: dict[str, Any]) -> list[str]:
    problems = [f"restarted during the floods: {name}" for name in figures["restarted"]]
    idle = figures["idle_median_s"]
    for name, f in figures["floods"].items():
        if f["state"] != "done":
            problems.append(f"{name}: the inspection did not complete: {f['state']}")
        if f["inspection_s"] > idle + 1.0:
            problems.append(f"{name}: the inspection took {f['inspection_s']} s, more than 1 s "
                            f"over idle ({idle} s)")
        if f["flood"]["unanswered"]:
            problems.append(f"{name}: {f['flood']['unanswered']} flood requests got no answer "
                            f"(first: {f['flood']['unanswered_first']})")
        for service, before in figures["rss_before_mb"].items():
            working = max(before, figures["rss_one_capture_peak_mb"].get(service, before))
            for when, base in (("rss_peak_mb", working), ("rss_after_mb", before)):
                grew = f[when].get(service, base) - base
                if grew > GROWTH_LIMIT_MB:
                    problems.append(f"{name}: {service} grew by {grew:.0f} MB ({when})")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="idle inspections (median)")
    parser.add_argument("--captures", type=int, default=2000,
                        help="CaptureRequests (and as many ProfileRequests) in the 1x flood")
    parser.add_argument("--quick", action="store_true", help="the 1x flood only")
    parser.add_argument("--flood-config", help=argparse.SUPPRESS)
    parser.add_argument("--answer-timeout", type=float, default=60.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.flood_config:
        return _flood_main(args)
    figures = run(args.runs, args.captures, args.quick)
    idle = figures["idle_median_s"]
    print(f"inspection (--yes --no-execute, centre-x), idle: median {idle} s of "
          f"{figures['idle_s']}")
    for name, f in figures["floods"].items():
        fl = f["flood"]
        print(f"flood {name}: {f['captures']} CaptureRequests ({FLOOD_SAMPLES} frames) + "
              f"{f['profile_requests']} ProfileRequests (unknown captures) sent in "
              f"{fl['sent_s']} s; inspection {f['inspection_s']} s ({f['state']}), "
              f"{f['inspection_s'] - idle:+.2f} s against idle; answers to the flood: "
              f"{fl['answered']} of {fl['sent']} within {fl['answer_s']} s {fl['answers']}")
    names = list(figures["rss_before_mb"])
    header = "".join(f" {name + ' peak':>12} {'after':>7}" for name in figures["floods"])
    print(f"{'service':<10} {'capture peak':>12} {'at rest':>7}{header}  (RSS, MB)")
    for service in names:
        row = "".join(f" {f['rss_peak_mb'].get(service, float('nan')):>12.1f} "
                      f"{f['rss_after_mb'].get(service, float('nan')):>7.1f}"
                      for f in figures["floods"].values())
        print(f"{service:<10} {figures['rss_one_capture_peak_mb'].get(service, 0.0):>12.1f} "
              f"{figures['rss_before_mb'][service]:>7.1f}{row}")
    print(f"memory bound: every service's peak during a flood within {GROWTH_LIMIT_MB:.0f} MB "
          f"of its peak in one {FLOOD_SAMPLES}-frame capture without one, and 5 s after the "
          "flood within it of its resident memory at rest before")
    problems = verdict(figures)
    for problem in problems:
        print(f"FAIL: {problem}")
    if not problems:
        print("OK: every flooded inspection completed within 1 s of idle, every flood "
              "request was answered, memory within the bound")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
