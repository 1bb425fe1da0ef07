"""The published path quality is a regression test: `surfpath eval all` on a flat, a
curved, the default and two floor-standing scenes must not fall more than a small margin
below the figures `docs/evaluation.md` publishes (its table between the `regression`
markers, made by the same command)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "evaluation.md"
# flat, curved, the default scene, and two standing on the floor (an object's foot)
SCENES = ("bench", "sphere", "default", "stepped_block", "pipe_elbow")
# how far a figure may fall below the published one before the test fails; the runs are
# seeded, so the same code gives the same figures, and the margins only absorb
# floating-point differences between machines
MARGINS = {"reachable": 0.01, "normal_median": 0.1, "normal_p95": 0.5,
           "standoff_median": 0.1, "standoff_p95": 0.3, "coverage": 0.01,
           "object_coverage": 0.01, "joint_jump": 0.1}
LOWER_IS_BETTER = {"normal_median", "normal_p95", "standoff_median", "standoff_p95",
                   "joint_jump"}


def published() -> dict[str, dict[str, float]]:
    text = DOC.read_text()
    block = re.search(r"<!-- regression:begin -->(.*?)<!-- regression:end -->", text, re.S)
    assert block, f"{DOC} has no table between <!-- regression:begin/end --> markers"
    rows = {}
    for line in block.group(1).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 9 or not re.match(r"^\d", cells[2]):
            continue
        normal, standoff = (c.split("/") for c in (cells[4], cells[5]))
        rows[cells[0]] = {"reachable": float(cells[3]),
                          "normal_median": float(normal[0]), "normal_p95": float(normal[1]),
                          "standoff_median": float(standoff[0]),
                          "standoff_p95": float(standoff[1]), "coverage": float(cells[6]),
                          "object_coverage": float(cells[7]),
                          "joint_jump": float(cells[8].split("/")[0])}
    return rows


def measured(result: dict) -> dict[str, float]:
    n, s = result["normal_error_deg"], result["standoff_error_mm"]
    return {"reachable": result["reachable_fraction"], "normal_median": n["median"],
            "normal_p95": n["p95"], "standoff_median": s["median"], "standoff_p95": s["p95"],
            "coverage": result["coverage"], "object_coverage": result["object_coverage"],
            "joint_jump": result["max_joint_jump_in_profile_rad"]}


def worse(key: str, now: float, then: float) -> bool:
    if key in LOWER_IS_BETTER:
        return now > then + MARGINS[key]
    return now < then - MARGINS[key]


def test_worse_is_told_from_better():
    assert worse("normal_p95", 3.6, 3.0) and not worse("normal_p95", 1.0, 3.0)
    assert worse("coverage", 0.97, 0.99) and not worse("coverage", 1.0, 0.99)


@pytest.mark.slow
def test_path_quality_holds_what_the_docs_publish(tmp_path: Path):
    table = published()
    assert set(SCENES) <= set(table), f"docs publish {sorted(table)}, need {SCENES}"
    out = tmp_path / "all.json"
    run = subprocess.run([sys.executable, "-m", "common.cli", "eval", "all", "--scenes",
                          *SCENES, "--json", str(out)], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    results = json.loads(out.read_text())["scenes"]
    failures = [f"{scene} {key}: {now:.3f}, published {table[scene][key]:.3f}"
                for scene in SCENES
                for key, now in measured(results[scene]).items()
                if worse(key, now, table[scene][key])]
    assert not failures, "path quality fell below docs/evaluation.md: " + "; ".join(failures)
    for scene in SCENES:
        assert (tmp_path / f"all-{scene}.png").stat().st_size > 10_000
