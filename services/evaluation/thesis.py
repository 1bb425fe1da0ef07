"""The thesis' sampling experiment (tables 5.1 to 5.3) on the simulated strobe sheet.

An inclined metal sheet under a 3 Hz, 50 % duty strobe, captured with s = 1, 5 and 10
frames per capture, five runs each. Per run the thesis' columns:
- points: the object's points after voxel downsampling (the selected cluster), what the
  thesis' "points in point cloud" counts (about one per spacing^2 of the sheet);
- time_s: sampling time, (s - 1) / fps of frame arrival at 30 fps plus the sampler's
  processing of the s frames (depth to cloud, crop, count vote, merge); the rendering time
  of the simulation is not part of it, a real camera delivers frames for free;
- profile_points: points of the profile(s) in the configured profile mode;
- targets: final targets after Algorithm 2's filters and coord_skip.
The camera is the thesis' simulated one (`camera.model = "thesis"`, 69.4 deg HFOV),
whatever the config's model: its field of view sets how much of the scene a capture sees.
The thesis' pipeline had no survey: the table is of the first capture (`survey.enabled`
false), as the thesis' columns are.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from common.config import Config
from common.scene import Scene, load_scene
from services.evaluation.pipeline import Evaluator, RunResult

SCENE = "strobe_sheet"
CAMERA_MODEL = "thesis"
SAMPLES = (1, 5, 10)
COLUMNS = ("points", "time_s", "profile_points", "targets")

# Tables 5.1 to 5.3 of the thesis, per run (5 runs each).
THESIS: dict[int, dict[str, list[float]]] = {
    1: {"points": [731, 742, 737, 629, 737], "time_s": [0.477, 0.533, 0.523, 0.328, 0.555],
        "profile_points": [24, 26, 25, 25, 27], "targets": [9, 10, 9, 2, 10]},
    5: {"points": [792, 787, 799, 792, 804], "time_s": [1.44, 1.37, 1.32, 1.3, 1.34],
        "profile_points": [29, 28, 28, 28, 28], "targets": [10, 12, 11, 11, 11]},
    10: {"points": [804, 777, 767, 793, 812], "time_s": [2.05, 2.05, 1.97, 2.01, 2.09],
         "profile_points": [28, 28, 24, 29, 29], "targets": [11, 9, 10, 10, 11]},
}


def columns(result: RunResult) -> dict[str, float]:
    return {"points": result.object_points, "time_s": result.sampling_time_s,
            "profile_points": result.profile_points, "targets": result.targets}


def spread(values: list[float]) -> float:
    return float(max(values) - min(values)) if values else 0.0


def run_table(config: Config, runs: int = 5, seed: int = 0, mode: str | None = None,
              scene: str | Scene = SCENE,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """{"s1": {points, time_s, profile_points, targets: per-run lists, mean, spread,
    thesis}, "s5": ..., "s10": ...}; run i of every s uses noise seed `seed + i`."""
    if isinstance(scene, str):
        scene = load_scene(scene)
    mode = mode or config.pipeline.profile_mode
    config = dataclasses.replace(
        config, camera=dataclasses.replace(config.camera, model=CAMERA_MODEL),
        survey=dataclasses.replace(config.survey, enabled=False))
    out: dict[str, Any] = {}
    for s in SAMPLES:
        evaluator = Evaluator(scene, config, mode, s)
        table: dict[str, list[float]] = {c: [] for c in COLUMNS}
        for i in range(runs):
            result = evaluator.run(i, seed + i)
            for name, value in columns(result).items():
                table[name].append(value)
            if progress is not None:
                progress(f"[thesis] s={s} run {i + 1}/{runs}: {result.object_points} points, "
                         f"sampling {result.sampling_time_s:.3f} s, {result.profile_points} "
                         f"profile points, {result.targets} targets "
                         f"({result.strobe_lit_frames}/{s} frames lit)")
        out[f"s{s}"] = {**table,
                        "mean": {c: float(np.mean(v)) for c, v in table.items()},
                        "spread": {c: spread(v) for c, v in table.items()},
                        "thesis": THESIS[s],
                        "thesis_mean": {c: float(np.mean(v)) for c, v in THESIS[s].items()}}
    out["scene"] = str(scene.path)
    out["camera_model"] = CAMERA_MODEL
    out["mode"] = mode
    out["runs"] = runs
    out["seed"] = seed
    return out


def format_table(table: dict[str, Any]) -> str:
    """The thesis' columns per run and the means, ours next to the thesis'."""
    lines = [f"thesis experiment: {table['scene']} (mode {table['mode']}, camera "
             f"{table['camera_model']}, {table['runs']} runs)",
             "    s  run  points (thesis)  time s (thesis)  profile pts (thesis)  targets (thesis)"]
    for s in SAMPLES:
        row = table[f"s{s}"]
        thesis = row["thesis"]
        for i in range(len(row["points"])):
            ref = {c: (thesis[c][i] if i < len(thesis[c]) else float("nan")) for c in COLUMNS}
            lines.append(f"  {s:>3}  {i + 1:>3}  {row['points'][i]:>6} ({ref['points']:>4.0f})  "
                         f"{row['time_s'][i]:>8.3f} ({ref['time_s']:.3f})  "
                         f"{row['profile_points'][i]:>11} ({ref['profile_points']:>4.0f})  "
                         f"{row['targets'][i]:>9} ({ref['targets']:>3.0f})")
        mean, ref = row["mean"], row["thesis_mean"]
        lines.append(f"  {s:>3}  mean {mean['points']:>6.1f} ({ref['points']:.1f})  "
                     f"{mean['time_s']:>6.3f} ({ref['time_s']:.3f})  "
                     f"{mean['profile_points']:>9.1f} ({ref['profile_points']:.1f})  "
                     f"{mean['targets']:>7.1f} ({ref['targets']:.1f})  "
                     f"target spread {row['spread']['targets']:.0f} "
                     f"(thesis {spread(thesis['targets']):.0f})")
    return "\n".join(lines)
