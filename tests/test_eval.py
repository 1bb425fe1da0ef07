"""`surfpath eval` end to end in simulation: a sheet from a mesh file anywhere on disk,
scored against its true mesh; the thesis table's structure; bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from common.cli import main as surfpath
from common.config import load_config
from common.scene import load_scene
from services.evaluation.pipeline import Evaluator
from services.evaluation.thesis import COLUMNS, SAMPLES

STAGES = ("capture", "perception", "survey", "targets", "ik", "total")
KEYS = ("targets", "reachable_fraction", "normal_error_deg", "standoff_error_mm", "coverage",
        "object_coverage", "planned_normal_error_deg", "inspection", "max_joint_jump_rad",
        "cycle_time_s", "sweep_cycle_time_s", "path_length_m", "runs", "timings_ms")


@pytest.fixture(scope="module")
def sheet_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A flat 0.30 x 0.25 m sheet read from a PLY file, tilted 10 deg, in front of the arm."""
    folder = tmp_path_factory.mktemp("sheet")
    corners = np.array([[-0.15, -0.125, 0], [0.15, -0.125, 0], [0.15, 0.125, 0],
                        [-0.15, 0.125, 0]])
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(corners),
                                     o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]]))
    o3d.io.write_triangle_mesh(str(folder / "sheet.ply"), mesh)
    scene = folder / "sheet.yaml"
    scene.write_text("objects:\n"
                     "  - name: sheet\n"
                     "    mesh: sheet.ply\n"
                     "    pose: [0.45, 0.0, 0.12, 0, 10, 0]\n"
                     "ground: true\n"
                     "start_pose: down_med\n")
    return scene


@pytest.fixture(scope="module")
def sheet_result(sheet_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("out") / "eval.json"
    code = surfpath(["eval", "--scene", str(sheet_scene), "--mode", "multi-x", "--runs", "2",
                     "--seed", "4", "--json", str(out)])
    assert code == 0
    return json.loads(out.read_text())


def test_eval_writes_every_key_with_sane_values(sheet_result: dict):
    r = sheet_result
    assert all(key in r for key in KEYS)
    assert len(r["runs"]) == 2 and r["targets"] == r["runs"][-1] > 0
    assert 0.0 <= r["reachable_fraction"] <= 1.0
    # a flat sheet: the optical axes meet it square and at the standoff
    for key in ("normal_error_deg", "standoff_error_mm"):
        assert set(r[key]) == {"median", "p95", "max"}
        assert 0.0 <= r[key]["median"] <= r[key]["p95"] <= r[key]["max"]
    assert r["normal_error_deg"]["median"] < 5.0
    assert r["standoff_error_mm"]["median"] < 10.0
    assert 0.0 < r["coverage"] <= 1.0
    assert r["max_joint_jump_rad"] >= 0.0 and r["cycle_time_s"] > 0.0
    # the same plan with each profile swept (not shorter yet, docs/evaluation.md#strategies)
    assert r["sweep_cycle_time_s"] > 0.0
    # a multi-x path over a 0.25 m sheet runs back and forth: longer than one sweep
    assert r["path_length_m"] > 0.25
    t = r["timings_ms"]
    assert all(t[k] > 0 for k in STAGES)
    assert t["total"] >= max(t[k] for k in STAGES[:-1])


def test_runs_differ_by_noise_seed(sheet_result: dict, sheet_scene: Path, tmp_path: Path):
    first, second = sheet_result["per_run"]
    assert (first["seed"], second["seed"]) == (4, 5)
    assert first["cloud_points"] != second["cloud_points"]
    # run 1 of seed 4 is run 0 of seed 5: the same noise, the same plan
    out = tmp_path / "again.json"
    assert surfpath(["eval", "--scene", str(sheet_scene), "--mode", "multi-x", "--seed", "5",
                     "--json", str(out)]) == 0
    again = json.loads(out.read_text())["per_run"][0]
    for key in ("cloud_points", "object_points", "profile_points", "targets"):
        assert again[key] == second[key], key


def test_thesis_table_structure(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "thesis.json"
    assert surfpath(["eval", "thesis-table", "--runs", "1", "--json", str(out)]) == 0
    table = json.loads(out.read_text())
    assert table["camera_model"] == "thesis"  # the thesis' 69.4 deg camera, not the default
    for s in SAMPLES:
        row = table[f"s{s}"]
        for column in COLUMNS:
            assert isinstance(row[column], list) and len(row[column]) == 1
        assert row["points"][0] > 0 and row["profile_points"][0] > 0
        assert len(row["thesis"]["targets"]) == 5
    # beyond the (s - 1) / 30 s of frame arrival, the sampler's own processing of s frames:
    # ten frames take longer to turn into clouds and merge than one
    processing = {s: table[f"s{s}"]["time_s"][0] - (s - 1) / 30.0 for s in SAMPLES}
    assert 0.0 < processing[1] < processing[10]
    printed = capsys.readouterr().out
    assert "(715.2)" in printed and "[thesis] s=10 run 1/1" in printed


@pytest.mark.parametrize("argv, message", [
    (["--scene", "no_such_scene"], "no shipped scene"),
    (["--scene", "sphere", "--mode", "diagonal"], "profile mode 'diagonal'"),
    (["--scene", "sphere", "--set", "pipeline.spacing=-1"], "pipeline.spacing"),
])
def test_bad_input_is_named(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]):
    assert surfpath(["eval", *argv]) == 2
    assert message in capsys.readouterr().err


def test_figures_count_only_what_the_robot_can_visit(tmp_path: Path):
    """A sheet reaching beyond the arm at a 0.6 m standoff: its far targets are
    unreachable and listed with their reasons; normals and coverage are scored at the
    poses the arm reaches (forward kinematics of the solved joints), for those only."""
    scene = tmp_path / "long.yaml"
    scene.write_text("objects:\n"
                     "  - name: long_sheet\n"
                     "    primitive: plane\n"
                     "    size: [0.5, 0.2]\n"
                     "    pose: [0.7, 0.0, 0.05, 0, 0, 0]\n"
                     "ground: true\n"
                     "start_pose: down_high\n")
    # the figures' bookkeeping, on the first capture's plan (a survey moves its far end)
    config = load_config(env={}, overrides=["pipeline.z_offset=0.6", "survey.enabled=false"])
    evaluator = Evaluator(load_scene(scene), config, "centre-y", 1)
    r = evaluator.run(0, 0)
    assert 0.0 < r.reachable_fraction < 1.0
    reachable = np.setdiff1d(np.arange(r.targets), [u["target"] for u in r.unreachable])
    assert len(r.reached_poses) == len(reachable) == len(r.normal_errors_deg)
    assert all(u["reason"].startswith(("out of reach", "no IK solution")) for u in r.unreachable)
    # the reached poses are near the planned ones, but not the planned ones (free roll)
    planned = r.planned_poses[reachable]
    assert np.abs(r.reached_poses[:, :3, 3] - planned[:, :3, 3]).max() < 2e-3
    assert not np.allclose(r.reached_poses, planned, atol=1e-6)
    scorer, z = evaluator.scorer, config.pipeline.z_offset
    again = scorer.coverage(r.reached_poses, evaluator.T_start_camera, z,
                            evaluator.score_camera, config.inspection,
                            evaluator.coverage_samples, 0)
    assert (r.coverage, r.object_coverage) == (again.fraction, again.object_fraction)
    errors = scorer.axis_errors(r.reached_poses, z).normal_error_deg
    assert np.array_equal(errors, r.normal_errors_deg)


def test_eval_all_reports_a_scene_that_fails_and_scores_the_next(
        sheet_scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A ball out of view, with no floor, gives no depth: its row and JSON entry name why,
    the sheet after it is scored, and the exit status says that one failed."""
    ball = tmp_path / "ball.yaml"
    ball.write_text("objects:\n  - name: ball\n    primitive: sphere\n    radius: 0.05\n"
                    "    pose: [0.45, 3.0, 0.12, 0, 0, 0]\nground: false\n"
                    "start_pose: down_med\n")
    out = tmp_path / "all.json"
    code = surfpath(["eval", "all", "--scenes", str(ball), str(sheet_scene), "--json",
                     str(out)])
    printed = capsys.readouterr().out
    assert code == 1 and "failed: ball" in printed
    scenes = json.loads(out.read_text())["scenes"]
    assert "no valid depth" in scenes["ball"]["failed"]
    assert scenes["sheet"]["targets"] > 0
    assert "| ball | None | failed: " in printed


def test_the_held_out_shapes_are_written_as_loadable_scenes(tmp_path):
    """`surfpath eval heldout` scores shapes that are not shipped: each is written as a
    fine STL and a scene file that loads, with one object to inspect, in the arm's view."""
    from common.scene import load_scene, scene_names
    from services.evaluation.heldout import SHAPES, write_heldout

    scenes = write_heldout(tmp_path)
    assert [s.stem for s in scenes] == list(SHAPES)
    assert not set(SHAPES) & set(scene_names())
    for path in scenes:
        scene = load_scene(path)
        (target,) = [o for o in scene.objects if o.role == "object"]
        assert len(target.mesh.triangles) >= 1000 or path.stem == "turned_box", path
        lo, hi = target.mesh.get_min_bound(), target.mesh.get_max_bound()
        assert 0.25 < (lo[0] + hi[0]) / 2 < 0.6 and lo[2] >= -1e-6, (path, lo, hi)
