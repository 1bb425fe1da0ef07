"""Recorder throughput: 30 fps 640x480 RGB-D frames over the bus into MCAP.

A real Zenoh router (in this process), the real recorder service (a subprocess, so its
CPU time is its own) and a publisher sending frames as the camera does (a dropping
stream). Prints MB/s of payload in and of file written, dropped frames (sent but not on
file), the recorder's CPU share (of one core) and the compression ratio.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common import messages as m
from common.bus import Bus, run_router
from common.config import load_config
from services.recorder.replay import RecordingReader
from services.recorder.samples import camera_K, looking_down

ROOT = Path(__file__).resolve().parents[1]
FPS = 30.0
WIDTH, HEIGHT = 640, 480


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def run(quick: bool) -> dict:
    duration_s = 5.0 if quick else 60.0
    port = _free_port()
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    config = load_config(overrides=[f"bus.router_listen={endpoint}", f"bus.connect={endpoint}"],
                         env={})
    stop_router = threading.Event()
    router = threading.Thread(target=run_router, args=(config, stop_router), daemon=True)
    router.start()
    time.sleep(0.3)
    directory = Path(tempfile.mkdtemp(prefix="surfpath-bench-recorder-"))
    env = dict(os.environ, SURFPATH__BUS__ROUTER_LISTEN=endpoint, SURFPATH__BUS__CONNECT=endpoint)
    recorder = subprocess.Popen([sys.executable, "-m", "services.recorder", "--set",
                                 f'recorder.directory="{directory}"'], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bus = Bus(config, "bench-camera")
    try:
        if bus.wait_for_services(["recorder"], timeout=30):
            raise RuntimeError("the recorder did not start: " + recorder.stdout.read())
        time.sleep(0.5)
        images = _scene_images(30, np.random.default_rng(0))
        pub = bus.publisher(bus.keys.camera_frame("d435"), m.RgbdFrame, stream=True)
        K, T = camera_K(WIDTH, HEIGHT), looking_down(np.array([0.5, 0.0, 0.45]))
        n_frames = int(duration_s * FPS)
        late = []
        cpu0, t0 = _cpu_seconds(recorder.pid), time.monotonic()
        for seq in range(n_frames):
            due = t0 + seq / FPS
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            late.append(max(0.0, time.monotonic() - due))
            depth, color = images[seq % len(images)]
            pub.put(m.RgbdFrame(camera_id="d435", seq=seq, width=WIDTH, height=HEIGHT, K=K,
                                depth=depth, depth_scale=0.001, color=color, T_world_camera=T))
            if seq and seq % int(10 * FPS) == 0:
                print(f"  {seq}/{n_frames} frames sent ({time.monotonic() - t0:.0f} s)",
                      file=sys.stderr)
        time.sleep(1.0)  # let the recorder drain its queue
        wall = time.monotonic() - t0
        cpu = _cpu_seconds(recorder.pid) - cpu0
    finally:
        bus.close()
        recorder.terminate()
        log = recorder.communicate(timeout=30)[0]
        stop_router.set()
    files = sorted(directory.glob("*.mcap"))
    recorded, payload = set(), 0
    for path in files:
        for rec in RecordingReader(path):
            recorded.add(m.RgbdFrame.decode(rec.payload).seq)
            payload += len(rec.payload)
    file_bytes = sum(p.stat().st_size for p in files)
    for path in files:
        path.unlink()
    directory.rmdir()
    queue_drops = next((line for line in log.splitlines() if "frames dropped" in line), "")
    return {
        "duration_s": round(wall, 1),
        "frames_sent": n_frames,
        "frames_recorded": len(recorded),
        "dropped": n_frames - len(recorded),
        "payload_MB_per_s": round(payload / 1e6 / wall, 1),
        "written_MB_per_s": round(file_bytes / 1e6 / wall, 1),
        "compression_ratio": round(payload / file_bytes, 2) if file_bytes else 0.0,
        "recorder_cpu_share_of_one_core": round(cpu / wall, 2),
        "publisher_late_p95_ms": round(float(np.percentile(late, 95)) * 1e3, 1),
        "files": len(files),
        "recorder_summary": queue_drops.split(": ", 2)[-1],
    }


if __name__ == "__main__":
    figures = run(quick="--quick" in sys.argv)
    for name, value in figures.items():
        print(f"{name}: {value}")
