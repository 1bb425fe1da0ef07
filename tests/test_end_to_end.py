"""End to end: every service of compose.yaml under supervisord, real inspections.

These start the real processes the way users do (`surfpath up` / `surfpath demo`), on a
free loopback port, and check the summary and the recorded MCAP.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.stream_reader import StreamReader

from conftest import ROOT
from services.session.client import run_session
from services.targets.paths import load_path

pytestmark = pytest.mark.slow


def _channels_and_counts(mcap: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    channels: dict[int, str] = {}
    with open(mcap, "rb") as fh:
        for record in StreamReader(fh, skip_magic=False).records:
            kind = type(record).__name__
            if kind == "Channel":
                channels[record.id] = record.topic
            elif kind == "Message":
                topic = channels[record.channel_id]
                counts[topic] = counts.get(topic, 0) + 1
    return counts


DEMO_TIMEOUT_S = 400  # about 180 s beside another worker; more on a loaded machine


# the suite's 300 s per test would kill the worker before the demo's own timeout names it
@pytest.mark.timeout(DEMO_TIMEOUT_S + 60)
def test_demo_command_runs_a_full_inspection(tmp_path: Path):
    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "common.cli", "demo", "--out", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=DEMO_TIMEOUT_S)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    text = result.stdout
    for label in ("frames", "points in cloud", "clusters", "profiles", "targets", "reachable",
                  "path length (m)", "cycle time (s)", "time capture (ms)", "shots taken",
                  "shots missed", "inspected share", "gaps", "in-profile jump (rad)",
                  "in-profile reconfigurations"):
        assert label in text, text
    counts = _channels_and_counts(next(out.glob("*.mcap")))
    for key in ("sampler/cloud", "profiler/clusters", "profiler/profiles", "targets/targets",
                "motion/plan", "motion/result", "session/status", "robot/joint_state",
                "session/shot", "session/coverage"):
        assert counts.get(f"surfpath/{key}", 0) > 0, (key, counts)
    # a shot at every executed target, recorded and in DIR/shots/ with its index
    executed = int(re.search(r"executed +(\d+)", text).group(1))
    index = json.loads((out / "shots" / "index.json").read_text())
    assert index["taken"] + index["missed_count"] == executed > 0
    assert counts["surfpath/session/shot"] == index["taken"]
    assert len(list((out / "shots").glob("*_depth.png"))) == index["taken"]
    share = float(re.search(r"inspected share +([\d.]+)", text).group(1))
    assert share == round(json.loads((out / "coverage.json").read_text())["inspected_share"], 3)
    rrd = out / "session.rrd"
    verify = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify",
                             str(rrd)], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert verify.returncode == 0, verify.stdout + verify.stderr
    # The demo's recording is a regression test of its own: bit for bit with the
    # parameters it ran with, and a coarser spacing changes its profile and target counts
    # (each regress starts the processing services again: about 9 s).
    run, report = _regress(next(out.glob("*.mcap")), tmp_path / "same.json")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert {s["outcome"] for s in report["steps"]} == {"same"}
    # the first capture and its survey's two rounds (each: its views' plan, the views'
    # clouds, their fusion, unless the second finds no view not taken already), and the
    # fused capture's clusters, profiles, targets and plan
    names = [s["step"] for s in report["steps"]]
    assert names.count("ik multi-x") == 3 and names.count("survey fusion") in (1, 2)
    assert names.count("survey view") == int(re.search(r"survey views captured +(\d+)",
                                                       text).group(1)) > 0
    assert max(r["diff"] for r in report["rows"] if r["diff"] is not None) == 0.0
    run, report = _regress(next(out.glob("*.mcap")), tmp_path / "coarse.json",
                           "--set", "pipeline.spacing=0.02")
    assert run.returncode == 1, run.stdout[-3000:] + run.stderr[-3000:]
    rows = {(r["step"], r["quantity"]): r for r in report["rows"]}
    points = rows[("profiles multi-x", "profile points")]
    targets = rows[("targets multi-x", "targets")]
    assert int(points["new"]) < int(points["recorded"])
    assert int(targets["new"]) < int(targets["recorded"])
    assert f"profile points: recorded {points['recorded']}, new {points['new']}" in run.stdout
    assert f"targets: recorded {targets['recorded']}, new {targets['new']}" in run.stdout


def _regress(mcap: Path, report: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    run = subprocess.run([sys.executable, "-m", "common.cli", "regress", str(mcap), "--json",
                          str(report), *args], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return run, (json.loads(report.read_text()) if report.exists() else {})


def test_session_on_a_second_scene_and_recovery_from_a_killed_service(stack_factory,
                                                                      tmp_path: Path):
    stack, bus = stack_factory("sphere")
    final = run_session(bus, "inspect", {"yes": True, "mode": "multi-y", "samples": 3},
                        timeout=120, echo=lambda s: None)
    assert final.state == "done", final.message
    summary = final.outcome["summary"]
    assert summary["targets"] > 0 and summary["reachable"] > 0 and summary["profiles"] >= 2
    saved = load_path(summary["saved_path"])  # with the configuration IK found per target
    assert len(saved) == summary["targets"]
    assert int(np.isfinite(saved.joints).all(axis=1).sum()) == summary["reachable"]
    # every target without a configuration is listed in the file with its reason
    listed = {u["target"]: u["reason"] for u in saved.metadata["unreachable"]}
    assert sorted(listed) == np.flatnonzero(np.isnan(saved.joints).all(axis=1)).tolist()
    assert all(listed.values())
    assert sum(summary["unreachable_reasons"].values()) == summary["unreachable"] == len(listed)

    # SIGKILL the profiler mid-session: it is restarted by supervisord and the session
    # either completes or fails within 10 s naming the profiler; it never hangs.
    pid = stack.pid_of("profiler")
    assert pid
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    final = run_session(bus, "inspect", {"yes": True, "mode": "centre-x"}, timeout=60,
                        echo=lambda s: None)
    took = time.monotonic() - t0
    if final.state == "failed":
        assert final.outcome.get("service") == "profiler" and took < 10 + 20, final.outcome
    else:
        assert final.state == "done"
    assert stack.pid_of("profiler") not in (None, pid)  # restarted

    bus.close()
    took = stack.stop()
    assert took < 5.0
    recordings = list((tmp_path / "rec").glob("*.mcap"))
    assert recordings
    counts = _channels_and_counts(recordings[0])
    assert counts.get("surfpath/session/status", 0) > 5
