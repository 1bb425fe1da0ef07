"""Simulated D435 frame rate: 640x480 RGB-D frames per second with noise on, on one core.

Scenes: the shipped default (aerofoil demo) and the shipped `car` (the Subaru car mesh of
the original experiments, about 23k triangles, scale 0.008, at (0.5, 0, 0.15)), each from
its own start pose (down_med, down_high). The process is pinned to one CPU and open3d
casts on one thread. Figures: median and p95 wall time per frame, fps from the median; the
CPU time of the process per frame (all its threads) and the fps it allows (the
machine is shared, so wall time includes waiting for the core);
the exact (one ray per pixel) renderer for comparison, and the encode time of a frame.

The headline frames are taken with the arm moving (joint 1 turning 3 mrad per frame, about
5 deg/s at 30 fps), so each is cast anew. `still` is the same with the arm at rest, as
during a capture or a shot: the renderer reuses the pose's cast and shading, and only the
noise is drawn anew.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from common.config import Config
from common.scene import load_scene
from services.camera.sim import SimulatedCamera

MOVING_RAD_PER_FRAME = 0.003


def _time(camera: SimulatedCamera, q: np.ndarray, frames: int,
          moving: bool = True) -> dict[str, float]:
    camera.render(q)  # warm-up
    times, cpu, encode = [], [], []
    step = np.array([MOVING_RAD_PER_FRAME if moving else 0.0, 0, 0, 0, 0, 0, 0])
    for i in range(frames):
        c0 = time.process_time()
        t0 = time.perf_counter()
        frame = camera.render(q + (i + 1) * step, seq=i, stamp=i / 30.0)
        t1 = time.perf_counter()
        cpu.append(time.process_time() - c0)
        frame.encode()
        encode.append(time.perf_counter() - t1)
        times.append(t1 - t0)
    ms, cpu_ms = np.array(times) * 1e3, np.array(cpu) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2),
            "p95_ms": round(float(np.percentile(ms, 95)), 2),
            "fps": round(1000.0 / float(np.median(ms)), 1),
            "cpu_median_ms": round(float(np.median(cpu_ms)), 2),
            "fps_cpu": round(1000.0 / float(np.median(cpu_ms)), 1),
            "encode_median_ms": round(float(np.median(encode)) * 1e3, 2)}


def run(quick: bool = False) -> dict:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    config = Config()
    frames = 10 if quick else 60
    scenes = {name: load_scene(name) for name in ("default", "car")}
    out: dict = {"frames": frames, "width": config.camera.width,
                 "height": config.camera.height, "noise": True, "cores": 1}
    for name, scene in scenes.items():
        q = np.array(config.start_poses[scene.start_pose].joints)
        camera = SimulatedCamera(scene, config.camera, nthreads=1)
        out[name] = _time(camera, q, frames)
        out[name]["triangles"] = sum(len(o.mesh.triangles) for o in scene.objects)
        out[name]["stages_ms"] = {k: round(getattr(camera.stats, k), 2)
                                  for k in ("cast_ms", "links_ms", "shade_ms", "noise_ms")}
        out[name]["still"] = _time(camera, q, frames, moving=False)
        exact = SimulatedCamera(scene, config.camera, nthreads=1, adaptive=False)
        out[name]["exact"] = _time(exact, q, max(5, frames // 4))
    return out


if __name__ == "__main__":
    print(json.dumps(run(quick=bool(os.environ.get("QUICK"))), indent=2))
