"""Recorder throughput: 640x480 RGB-D frames over the bus into MCAP, at the camera's 30 fps
and stepped up to find the highest rate it sustains without a drop.

A router process and the real recorder service (a subprocess, so its CPU time is its own),
both started as `surfpath up` starts them, default configuration (lz4, 1 MiB chunks), on
a private loopback port; the bench publishes frames as the camera does (its frame
publisher: best effort, dropping under congestion). A frame is dropped when it was sent
but is not in the MCAP files afterwards, wherever it was lost (the publisher's
congestion, the recorder's bounded frame queue).

- `load_30fps`: frames at 30 fps for 60 s (with --quick: the ladder's first step, 1 s):
  payload MB/s, drops, the recorder's CPU time per second of wall time (share of one
  core); the compression ratio over all frames recorded.
- `capacity_mb_per_s`: the offered load stepped up (30, 60, 90, ... fps for 10 s each;
  30, 90, 270 fps for 1 s with --quick), each step on its own key so its frames are counted apart,
  the recorder given time to go idle between steps. The figure is the payload MB/s
  actually offered at the highest step that, like every step below it, lost no frame.
  When even the top step lost none, `capacity_is_lower_bound` is true.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from benchmarks.bench_bus import free_port, start_router
from common import messages as m
from common.bus import Bus
from common.config import load_config
from services.recorder.fixtures import camera_K, looking_down
from services.recorder.replay import RecordingReader

ROOT = Path(__file__).resolve().parents[1]
FPS = 30.0
WIDTH, HEIGHT = 640, 480
STEPS_FPS = (30, 60, 90, 120, 180, 240, 360, 480)
QUICK_STEPS_FPS = (30, 90, 270)


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _scene_images(n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Depth of a tilted plane with sensor noise, colour with texture: like a D435 frame."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    out = []
    for i in range(n):
        depth = 450 + 0.2 * u + 0.1 * v + 3 * np.sin(i / 5) + rng.normal(0, 2.0, (HEIGHT, WIDTH))
        color = np.stack([(u + 3 * i) % 256, (v + i) % 256, (u // 4 + v // 4) % 256], -1)
        color = color + rng.integers(0, 8, color.shape)
        out.append((depth.astype(np.uint16), np.clip(color, 0, 255).astype(np.uint8)))
    return out


class Load:
    """Frames offered to the recorder on one camera key at a fixed rate."""

    def __init__(self, bus: Bus, camera_id: str, images: list):
        self.camera_id = camera_id
        self.key = bus.keys.camera_frame(camera_id)
        self.pub = bus.publisher(self.key, m.RgbdFrame, stream=True)
        K, T = camera_K(WIDTH, HEIGHT), looking_down(np.array([0.5, 0.0, 0.45]))
        # encoded ahead, so the sender can offer rates far above what the camera renders
        self.payloads = [m.RgbdFrame(camera_id=camera_id, seq=i, width=WIDTH, height=HEIGHT,
                                     K=K, depth=d, depth_scale=0.001, color=c,
                                     T_world_camera=T).encode()
                         for i, (d, c) in enumerate(images)]

    def offer(self, fps: float, seconds: float, recorder_pid: int) -> dict:
        n = int(round(fps * seconds))
        late = []
        cpu0, t0 = _cpu_seconds(recorder_pid), time.monotonic()
        for i in range(n):
            due = t0 + i / fps
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            late.append(max(0.0, time.monotonic() - due))
            self.pub.put_encoded(self.payloads[i % len(self.payloads)])
        sent_s = time.monotonic() - t0
        _wait_idle(recorder_pid)
        wall = time.monotonic() - t0
        return {"fps": fps, "frames_sent": n, "sent_s": sent_s,
                "offered_MB_per_s": n * len(self.payloads[0]) / 1e6 / sent_s,
                "recorder_cpu_share_of_one_core": (_cpu_seconds(recorder_pid) - cpu0) / wall,
                "sender_late_p95_ms": float(np.percentile(late, 95)) * 1e3,
                "payload_bytes": n * len(self.payloads[0])}


def _wait_idle(pid: int, timeout: float = 10.0) -> None:
    """Until the recorder has written what it holds: under 5 % of a core for 0.3 s, and at
    least a flush interval (0.5 s by default) since the last frame."""
    time.sleep(0.6)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c0 = _cpu_seconds(pid)
        time.sleep(0.3)
        if _cpu_seconds(pid) - c0 < 0.015:
            return


def run(quick: bool = False) -> dict:
    step_s = 1.0 if quick else 10.0
    steps = QUICK_STEPS_FPS if quick else STEPS_FPS
    port = free_port()
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    config = load_config(overrides=[f"bus.router_listen={endpoint}", f"bus.connect={endpoint}"],
                         env={})
    router = start_router(port)
    directory = Path(tempfile.mkdtemp(prefix="surfpath-bench-recorder-"))
    env = dict(os.environ, SURFPATH__BUS__ROUTER_LISTEN=endpoint, SURFPATH__BUS__CONNECT=endpoint,
               SURFPATH__RECORDER__DIRECTORY=f'"{directory}"', OPENBLAS_NUM_THREADS="1")
    recorder = subprocess.Popen([sys.executable, "-m", "services.recorder"], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bus = Bus(config, "bench-camera")
    results: list[tuple[str, dict]] = []
    try:
        if bus.wait_for_services(["recorder"], timeout=60):
            recorder.kill()
            raise RuntimeError("the recorder did not start: " + recorder.communicate()[0])
        images = _scene_images(30, np.random.default_rng(0))
        loads = [Load(bus, f"step{fps}", images) for fps in steps]
        if not quick:
            loads.insert(0, Load(bus, "load30", images))
        deadline = time.monotonic() + 10.0
        while not all(load.pub.has_subscribers for load in loads):
            if time.monotonic() > deadline:
                raise RuntimeError("the recorder's frame subscription never matched")
            time.sleep(0.05)
        if not quick:
            results.append(("load30", loads.pop(0).offer(FPS, 60.0, recorder.pid)))
        for fps, load in zip(steps, loads):
            results.append((load.camera_id, load.offer(fps, step_s, recorder.pid)))
            if results[-1][1]["offered_MB_per_s"] < 0.8 * fps * len(load.payloads[0]) / 1e6:
                break  # the sender cannot offer more: higher steps would measure it
    finally:
        bus.close()
        recorder.terminate()
        log = recorder.communicate(timeout=30)[0]
        router.terminate()
        router.wait(10)
    files = sorted(directory.glob("*.mcap"))
    recorded: Counter = Counter()
    file_bytes = sum(p.stat().st_size for p in files)
    for path in files:
        for rec in RecordingReader(path):
            recorded[rec.key] += 1
        path.unlink()
    directory.rmdir()
    for camera_id, r in results:
        r["frames_recorded"] = recorded[bus.keys.camera_frame(camera_id)]
        r["dropped"] = r["frames_sent"] - r["frames_recorded"]
    load = results[0][1]
    ladder = results if quick else results[1:]
    capacity, lower_bound = 0.0, False
    for i, (_, r) in enumerate(ladder):
        if r["dropped"]:
            break
        capacity = r["offered_MB_per_s"]
        lower_bound = i == len(ladder) - 1
    all_payload = sum(r["payload_bytes"] for _, r in results)
    summary = next((line for line in log.splitlines() if "frames dropped" in line), "")

    def rounded(r: dict) -> dict:
        return {k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()
                if k != "payload_bytes"}

    return {
        "load_30fps": {**rounded(load), "duration_s": round(load["sent_s"], 1),
                       "payload_MB_per_s": round(load["offered_MB_per_s"], 1)},
        "compression_ratio": round(all_payload / file_bytes, 2) if file_bytes else 0.0,
        "steps": [rounded(r) for _, r in ladder],
        "step_s": step_s,
        "capacity_mb_per_s": round(capacity, 1),
        "capacity_is_lower_bound": lower_bound,
        "files": len(files),
        "recorder_summary": summary.split(": ", 2)[-1],
    }


if __name__ == "__main__":
    figures = run(quick="--quick" in sys.argv)
    for name, value in figures.items():
        print(f"{name}: {value}")
