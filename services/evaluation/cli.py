"""`surfpath eval`: run the pipeline in simulation and score the path against the truth.

    surfpath eval --scene SCENE.yaml|NAME [--mode MODE] [--samples S] [--runs N]
                  [--seed K] [--config FILE] [--set k=v] [--json OUT.json]
    surfpath eval all [--scenes NAME ...] [--runs N] [--seed K] [--config FILE]
                  [--set k=v] [--json OUT.json]
    surfpath eval thesis-table [--runs 5] [--seed K] [--config FILE] [--set k=v]
                  [--json OUT.json]
    surfpath eval strategies [--scenes NAME ...] [--runs N] [--seed K] [--config FILE]
                  [--set k=v] [--json OUT.json]
    surfpath eval heldout --out DIR [--runs N] [--seed K] [--config FILE] [--set k=v]
                  [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import command
from common.config import add_config_args, config_from_args
from common.log import setup_logging
from common.pipeline import PerceptionError
from common.robot import select_model
from common.scene import SceneError, inspection_scene_names, load_scene
from services.evaluation.pipeline import EvaluationError, evaluate
from services.evaluation.report import plot_scene
from services.evaluation.thesis import format_table, run_table
from services.targets.generate import STRATEGIES, TargetError

# What a bad scene, mode or an empty stage raises: reported in a line, exit code 2.
USAGE_ERRORS = (SceneError, EvaluationError, PerceptionError, TargetError)  # ProfileError is one


def _write_json(path: str | None, data: dict[str, Any]) -> None:
    if path:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {out}")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _print_summary(result: dict[str, Any]) -> None:
    n, s = result["normal_error_deg"], result["standoff_error_mm"]
    t = result["timings_ms"]
    print(f"strategy {result['strategy']}: targets {result['targets']} "
          f"(runs: {', '.join(map(str, result['runs']))}), stops {result['stops']:.0f}, "
          f"reachable {result['reachable_fraction']:.3f}, coverage {result['coverage']:.3f} "
          f"of the start view, {result['object_coverage']:.3f} of the inspectable surface")
    print(f"normal error deg (reachable targets, reached poses): median {n['median']:.2f}, "
          f"p95 {n['p95']:.2f}, max {n['max']:.2f} ({result['axis_misses']} axis misses at 90, "
          f"{result['axis_from_behind']} of them from behind)")
    print(f"standoff error mm: median {s['median']:.2f}, p95 {s['p95']:.2f}, max {s['max']:.2f}")
    print(f"max joint jump {result['max_joint_jump_rad']:.3f} rad, "
          f"cycle {result['cycle_time_s']:.1f} s (swept {result['sweep_cycle_time_s']:.1f} s), "
          f"path {result['path_length_m']:.2f} m")
    print("median ms: " + ", ".join(f"{k} {v:.0f}" for k, v in t.items()))


def _parse(parser: argparse.ArgumentParser, argv: list[str], runs_help: str,
           json_help: str) -> tuple[argparse.Namespace, Any]:
    """The arguments every scoring command shares, parsed; logging set up; the config."""
    parser.add_argument("--runs", type=_positive, default=1, help=runs_help)
    parser.add_argument("--seed", type=int, default=0, help="noise seed of the first run")
    parser.add_argument("--json", metavar="OUT", help=json_help)
    add_config_args(parser)
    args = parser.parse_args(argv)
    setup_logging("eval")
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)  # IK's and the camera's arm
    return args, config


@command("surfpath eval", USAGE_ERRORS)
def eval_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="surfpath eval", description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, help="scene file, or a shipped scene name")
    parser.add_argument("--mode", help="profile mode (default: pipeline.profile_mode)")
    parser.add_argument("--samples", type=_positive, help="frames per capture (default: "
                        "pipeline.samples)")
    args, config = _parse(parser, argv, "runs, one noise seed each", "write the figures as JSON")
    t0 = time.perf_counter()
    result, _ = evaluate(args.scene, config, args.mode, args.samples, args.runs, args.seed,
                         progress=lambda line: print(line, flush=True))
    _print_summary(result)
    print(f"evaluated {args.runs} run(s) in {time.perf_counter() - t0:.1f} s")
    _write_json(args.json, result)
    return 0


@command("surfpath eval thesis-table", USAGE_ERRORS)
def thesis_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="surfpath eval thesis-table",
                                     description="the thesis' sampling experiment, s = 1, 5, 10")
    parser.add_argument("--runs", type=_positive, default=5, help="runs per s (thesis: 5)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed of the first run")
    parser.add_argument("--mode", help="profile mode (default: pipeline.profile_mode)")
    parser.add_argument("--json", metavar="OUT", help="write the table as JSON")
    add_config_args(parser)
    args = parser.parse_args(argv)
    setup_logging("eval")
    t0 = time.perf_counter()
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)
    table = run_table(config, args.runs, args.seed, args.mode,
                      progress=lambda line: print(line, flush=True))
    print(format_table(table))
    print(f"thesis table: {3 * args.runs} runs in {time.perf_counter() - t0:.1f} s")
    _write_json(args.json, table)
    return 0


def table_row(name: str, result: dict[str, Any]) -> str:
    n, s = result["normal_error_deg"], result["standoff_error_mm"]
    return (f"| {name} | {result['mode']} | {result['targets']} | "
            f"{result['reachable_fraction']:.3f} | {n['median']:.2f} / {n['p95']:.2f} | "
            f"{s['median']:.2f} / {s['p95']:.2f} | {result['coverage']:.3f} | "
            f"{result['object_coverage']:.3f} | {result['max_joint_jump_in_profile_rad']:.2f} / "
            f"{result['max_joint_jump_rad']:.2f} |")


TABLE_HEAD = ("| scene | mode | targets | reachable | normal err deg median / p95 | "
              "standoff err mm median / p95 | coverage | object_coverage | "
              "max joint jump rad in profile / any |\n|---|---|---|---|---|---|---|---|---|")


@command("surfpath eval all", USAGE_ERRORS)
def all_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="surfpath eval all",
        description="score every shipped scene (each in its own profile mode) in one run; "
                    "writes OUT.json and, beside it, OUT-<scene>.png per scene")
    parser.add_argument("--scenes", nargs="+", metavar="SCENE",
                        help="scene names or files (default: every shipped scene but "
                             "the calibration boards)")
    args, config = _parse(parser, argv, "runs per scene", "write the figures as JSON, plots beside")
    t0 = time.perf_counter()
    scenes = [load_scene(name) for name in args.scenes or inspection_scene_names()]
    results: dict[str, Any] = {}
    rows = []
    for k, scene in enumerate(scenes, 1):
        print(f"[eval all] scene {k}/{len(scenes)}: {scene.name} ({scene.mode or 'default mode'})",
              flush=True)
        try:
            summary, runs = evaluate(scene, config, scene.mode, None, args.runs, args.seed,
                                     progress=lambda line: print(line, flush=True))
        except (EvaluationError, PerceptionError, TargetError) as exc:  # the next scene runs
            print(f"[eval all] {scene.name} failed: {exc}", flush=True)
            results[scene.name] = {"mode": scene.mode, "failed": str(exc)}
            rows.append(f"| {scene.name} | {scene.mode} | failed: {exc} |")
            continue
        results[scene.name] = summary
        rows.append(table_row(scene.name, summary))
        if args.json:
            last = runs[-1]
            png = Path(args.json).with_name(f"{Path(args.json).stem}-{scene.name}.png")
            plot_scene(png, f"{scene.name}, {summary['mode']}, {args.runs} run(s)",
                       np.concatenate([r.normal_errors_deg for r in runs]),
                       last.coverage_detail, last.reached_poses)
            summary["plot"] = png.name
    print(TABLE_HEAD)
    print("\n".join(rows))
    failed = [name for name, result in results.items() if "failed" in result]
    print(f"evaluated {len(scenes)} scene(s) in {time.perf_counter() - t0:.1f} s"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    _write_json(args.json, {"scenes": results, "runs": args.runs, "seed": args.seed})
    return 1 if failed else 0


STRATEGY_HEAD = ("| scene | mode | strategy | views | stops | cycle s | sweep cycle s | "
                 "stops / sweep | object coverage | path m |\n"
                 "|---|---|---|---|---|---|---|---|---|---|")


def _times(a: float, b: float) -> str:
    return f"{a / b:.1f}x" if b else "-"


def strategy_row(name: str, result: dict[str, Any]) -> str:
    """`cycle s` with shots.execution stops, `sweep cycle s` with sweep, on the same plan."""
    return (f"| {name} | {result['mode']} | {result['strategy']} | {result['targets']} | "
            f"{result['stops']:.0f} | {result['cycle_time_s']:.1f} | "
            f"{result['sweep_cycle_time_s']:.1f} | "
            f"{_times(result['cycle_time_s'], result['sweep_cycle_time_s'])} | "
            f"{result['object_coverage']:.3f} | {result['path_length_m']:.2f} |")


def ratio_row(name: str, profiles: dict[str, Any], views: dict[str, Any]) -> str:
    """profiles / views: how many times fewer stops, shorter cycle and path; the coverage
    difference in points of the share."""
    def times(key: str) -> str:
        return _times(profiles[key], views[key])
    return (f"| {name} | | profiles / views | {times('targets')} | {times('stops')} | "
            f"{times('cycle_time_s')} | {times('sweep_cycle_time_s')} | | "
            f"{views['object_coverage'] - profiles['object_coverage']:+.3f} | "
            f"{times('path_length_m')} |")


@command("surfpath eval strategies", USAGE_ERRORS)
def strategies_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="surfpath eval strategies",
        description="each scene (in its own profile mode) under both target strategies: "
                    "views, stops, cycle time with stops and with sweeps, inspected "
                    "coverage and path length")
    parser.add_argument("--scenes", nargs="+", metavar="SCENE",
                        help="scene names or files (default: every shipped scene but "
                             "the calibration boards)")
    args, config = _parse(parser, argv, "runs per scene and strategy", "write the figures as JSON")
    t0 = time.perf_counter()
    names = args.scenes or inspection_scene_names()
    results: dict[str, Any] = {}
    rows = []
    for name in names:
        scene = load_scene(name)
        results[scene.name] = {}
        for strategy in STRATEGIES:
            print(f"[eval strategies] {scene.name}: {strategy}", flush=True)
            chosen = dataclasses.replace(
                config, pipeline=dataclasses.replace(config.pipeline, strategy=strategy))
            summary, _ = evaluate(scene, chosen, scene.mode, None, args.runs, args.seed,
                                  progress=lambda line: print(line, flush=True))
            results[scene.name][strategy] = summary
            rows.append(strategy_row(scene.name, summary))
        rows.append(ratio_row(scene.name, *(results[scene.name][s] for s in STRATEGIES)))
    print(STRATEGY_HEAD)
    print("\n".join(rows))
    print(f"evaluated {len(names)} scene(s) in {time.perf_counter() - t0:.1f} s")
    _write_json(args.json, {"scenes": results, "runs": args.runs, "seed": args.seed})
    return 0


@command("surfpath eval heldout", USAGE_ERRORS)
def heldout_main(argv: list[str]) -> int:
    """The held-out shapes (services/evaluation/heldout.py) written into --out, then
    `surfpath eval all` on them with the remaining arguments."""
    from services.evaluation.heldout import write_heldout

    parser = argparse.ArgumentParser(
        prog="surfpath eval heldout",
        description="write free-form shapes that are not shipped scenes into DIR and score "
                    "them as `surfpath eval all` does (its other options apply)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="directory for the shapes' meshes and scene files")
    args, rest = parser.parse_known_args(argv)
    scenes = write_heldout(Path(args.out))
    print(f"[eval heldout] {len(scenes)} shapes written to {args.out}", flush=True)
    return all_main(["--scenes", *map(str, scenes), *rest])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "heldout":
        return heldout_main(argv[1:])
    if argv and argv[0] == "strategies":
        return strategies_main(argv[1:])
    if argv and argv[0] == "thesis-table":
        return thesis_main(argv[1:])
    if argv and argv[0] == "all":
        return all_main(argv[1:])
    return eval_main(argv)
