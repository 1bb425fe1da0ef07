"""Every `surfpath` command meets bad input with one line naming it and exit code 2."""

from __future__ import annotations

import io
import logging
import sys
from pathlib import Path

import pytest

from common.cli import main as surfpath
from common.log import setup_logging

# Each: argv, and what the one-line error must name. None of these opens a bus.
BAD = [
    (["config", "check", "--set", "camera.fsp=30"], "camera.fsp"),
    (["replay", "nowhere.mcap"], "nowhere.mcap does not exist"),
    (["replay", "{mcap}", "--rate", "0"], "--rate must be positive"),
    (["replay", "{mcap}"], "rec.mcap is not an MCAP file"),
    (["view", "nowhere.mcap"], "nowhere.mcap does not exist"),
    (["export", "nowhere.mcap", "--json", "out.mcap"], "nowhere.mcap does not exist"),
    (["export", "poses.json", "--json", "out.mcap"], "poses.json is not an MCAP file"),
    (["replay", "poses.json"], "poses.json is not an MCAP file"),
    (["view", "poses.json"], "poses.json is not an MCAP file"),
    (["path", "show", "nowhere.npz"], "nowhere.npz"),
    (["ik", "--poses", "nowhere.json", "--json", "out.json"], "nowhere.json does not exist"),
    (["ik", "--poses", "{poses}", "--json", "out.json", "--seed", "upside_down"],
     "unknown start pose 'upside_down'"),
    (["ik", "--poses", "{poses}", "--json", "out.json", "--scene", "nonesuch"], "nonesuch"),
    (["camera", "render", "--out", "frames", "--scene", "nonesuch"], "nonesuch"),
    (["eval", "--scene", "default", "--set", "pipeline.samples=-1"], "pipeline.samples"),
    (["up", "--file", "nowhere.yaml"], "nowhere.yaml"),
    (["status", "--set", "bus.conect=[]"], "bus.conect"),
    (["inspect", "--clusters", "zero"], "--clusters 'zero'"),
    (["demo", "--set", "motion.sim_sped=2"], "motion.sim_sped"),
]


@pytest.mark.parametrize("argv,named", BAD, ids=[" ".join(a[:2]) for a, _ in BAD])
def test_bad_input_is_one_line_naming_it(argv: list[str], named: str, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "rec.mcap").write_bytes(b"")
    (tmp_path / "poses.json").write_text("[[0.4, 0, 0.4, 1, 0, 0, 0]]")
    argv = [a.format(mcap="rec.mcap", poses="poses.json") for a in argv]
    assert surfpath(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and named in err[-1], err
    assert not any("Traceback" in line for line in err), err


def test_a_command_logs_to_the_stderr_it_runs_under(monkeypatch: pytest.MonkeyPatch):
    """A command run in-process after another, whose stderr (a test's capture) is closed
    since, logs to its own (CI failed on `eval` logging into the closed one)."""
    earlier, now = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", earlier)
    setup_logging("earlier")
    earlier.close()
    monkeypatch.setattr(sys, "stderr", now)
    logging.getLogger("surfpath.test").warning("said after the earlier stderr closed")
    assert "said after the earlier stderr closed" in now.getvalue()
    assert "Logging error" not in now.getvalue()
