"""A survey's fusion (`services.profiler.survey.fuse_survey`): wall time per call.

Inputs: the shipped sphere and default scenes, the first capture at their start pose and
the first survey round's views, rendered as `surfpath eval` renders them (seed 0, default
configuration). Each fusion is timed `REPEATS` times, median and p95 in ms.
`--baseline REV` also times the fusion as it was at git revision REV on the same inputs,
alternating with the current one in the same process, so both see the same machine.

    python -m benchmarks.bench_fusion [--baseline REV]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from common.config import load_config
from common.pipeline import Timings
from common.scene import load_scene
from services.evaluation.pipeline import Evaluator
from services.profiler import survey
from services.profiler.pipeline import process_cloud
from services.sampler.pipeline import frame_cloud, merge_samples

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("sphere", "default")
REPEATS = 15


def survey_inputs(name: str) -> tuple[Any, ...]:
    """The first capture, its first round's views and its cleaned surface and normals."""
    config = load_config(env={})
    scene = load_scene(name)
    evaluator = Evaluator(scene, config, scene.mode, config.pipeline.samples)
    params, timings = config.pipeline, Timings()
    frames, _ = evaluator.capture(0)
    merged = merge_samples(frames, [frame_cloud(f, params, timings) for f in frames], params,
                           timings)
    clusters = process_cloud(merged.points, merged.viewpoint, merged.view_axis, params)
    joints, _ = evaluator.survey_views(merged, clusters, list(clusters.selected))
    views = []
    for n, q in enumerate(joints):
        shot = [evaluator.camera.render(q, seq=0, stamp=10.0 + n)]
        view = merge_samples(shot, [frame_cloud(f, params, timings) for f in shot], params,
                             timings)
        views.append(survey.SurveyCloud.of(view.points, view.viewpoint, view.view_axis,
                                           params.spacing))
    capture = survey.SurveyCloud.of(merged.points, merged.viewpoint, merged.view_axis,
                                    params.spacing)
    return (capture, views, clusters.points, clusters.normals, params.spacing,
            config.camera.noise)


def module_at(rev: str, directory: Path) -> ModuleType:
    """`services/profiler/survey.py` as it was at git revision `rev`."""
    source = subprocess.run(["git", "show", f"{rev}:services/profiler/survey.py"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout
    path = directory / "survey_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("survey_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _ms(values: list[float]) -> dict[str, float]:
    ms = np.array(values) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2),
            "p95_ms": round(float(np.percentile(ms, 95)), 2)}


def run(baseline: str | None = None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        old = module_at(baseline, Path(tmp)) if baseline else None
        out: dict[str, Any] = {"repeats": REPEATS, "baseline": baseline}
        for name in SCENES:
            inputs = survey_inputs(name)
            times: dict[str, list[float]] = {"current": [], "baseline": []}
            for _ in range(REPEATS):  # alternating, so both see the same machine
                for label, module in (("current", survey), ("baseline", old)):
                    if module is None:
                        continue
                    t0 = time.perf_counter()
                    points, _, _ = module.fuse_survey(*inputs)
                    times[label].append(time.perf_counter() - t0)
                    out.setdefault(name, {})[f"{label}_points"] = len(points)
            out[name] = {**out.get(name, {}), "views": len(inputs[1]),
                         "current": _ms(times["current"])}
            if old is not None:
                out[name]["baseline"] = _ms(times["baseline"])
            print(f"[bench fusion] {name}: {len(inputs[1])} views, {out[name]}", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_fusion",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", metavar="REV",
                        help="also time the fusion of git revision REV, in the same run")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    print(json.dumps(run(args.baseline), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
