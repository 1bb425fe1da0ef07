"""`surfpath regress` on recordings made here by the real services, and its comparisons.

One stack of every service records two short inspections (s = 1, executed on the
simulated arm at twice real time). The first is in auto mode, two iterations (stitched
targets; the second IK starts where the first execution left the arm), and the
recorder is killed (SIGKILL) during the second iteration's execution: its file ends at
its last complete chunk, without summary or footer. The restarted recorder records the
second, centre-x, whole. The regressions run the real command.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common import messages as m
from common.bus import Bus
from common.config import load_config
from common.keys import Keys
from services.recorder import compare as c
from services.recorder.replay import RecordingReader
from services.recorder.steps import read_steps
from services.recorder.writer import McapRecorder
from services.session.client import run_session
from services.session.up import Stack, bus_env_for, load_compose, select
from tests.conftest import ROOT, bus_env, free_port, wait_until

KEYS = Keys()
INSPECTION = {"yes": True, "mode": "centre-x", "samples": 1, "scene": "default"}
AUTO = {**INSPECTION, "mode": "auto", "iterations": 2}
STEPS = {"capture", "clusters", "profiles centre-x", "targets centre-x", "ik centre-x"}
AUTO_STEPS = {"capture", "clusters", "profiles auto", "targets auto", "ik auto"}


@dataclasses.dataclass
class Recordings:
    killed: Path  # auto mode; the recorder was SIGKILLed during the second execution
    whole: Path  # centre-x


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Recordings:
    out = tmp_path_factory.mktemp("recordings")
    port = free_port()
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    config = load_config(overrides=[f"bus.router_listen={endpoint}", f"bus.connect={endpoint}"],
                         env={})
    env = {**bus_env_for(config), "SURFPATH__CAMERA__SCENE": '"default"',
           "SURFPATH__RECORDER__DIRECTORY": json.dumps(str(out)),
           "SURFPATH__RECORDER__FLUSH_INTERVAL_S": "0.2",
           "SURFPATH__SESSION__PATHS_DIRECTORY": json.dumps(str(out)),
           # the plan runs as one motion (no shots): one execution result per plan, and
           # the recorder is killed during the second
           "SURFPATH__SHOTS__ENABLED": "false",
           # one plan per iteration, the steps of one capture each (a survey's views and
           # fusion regress in test_end_to_end's demo recording)
           "SURFPATH__SURVEY__ENABLED": "false",
           "SURFPATH__MOTION__SIM_SPEED": "2"}
    stack = Stack(select(load_compose(), []), env, log_file=out / "services.log")
    stack.start()
    try:
        with Bus(config, "test-session") as bus:
            assert not stack.wait_ready(bus, 90.0), (out / "services.log").read_text()[-3000:]
            recorder_pid = stack.pid_of("recorder")
            plans = threading.Semaphore(0)
            bus.subscribe(KEYS.motion_plan, m.MotionPlan, lambda _: plans.release())
            killer = threading.Thread(target=_kill_after, args=(plans, recorder_pid, out))
            killer.start()
            auto = run_session(bus, "inspect", AUTO, timeout=90, echo=lambda s: None)
            killer.join()
            assert auto.state == "done", auto.message
            assert wait_until(lambda: stack.pid_of("recorder") not in (None, recorder_pid)
                              and "recorder" in bus.alive_services(), 30)
            time.sleep(0.5)
            centre = run_session(bus, "inspect", INSPECTION, timeout=60, echo=lambda s: None)
            assert centre.state == "done", centre.message
    finally:
        stack.stop()
    killed, whole = sorted(out.glob("*.mcap"))
    return Recordings(killed, whole)


def _kill_after(plans: threading.Semaphore, pid: int, directory: Path) -> None:
    """SIGKILL the recorder once the second plan is on disk, while the arm executes it."""
    assert plans.acquire(timeout=60) and plans.acquire(timeout=60)
    (path,) = directory.glob("*.mcap")
    assert wait_until(lambda: sum(1 for _ in RecordingReader(path, [KEYS.motion_plan])) == 2,
                      10, 0.05)
    os.kill(pid, signal.SIGKILL)


def regress(path: Path, tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    report = tmp_path / f"report-{time.monotonic_ns()}.json"
    run = subprocess.run([sys.executable, "-m", "common.cli", "regress", str(path), "--json",
                          str(report), *args], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return run, (json.loads(report.read_text()) if report.exists() else {})


def outcomes(report: dict, request_id: str | None = None) -> dict[str, str]:
    return {s["step"]: s["outcome"] for s in report["steps"]
            if request_id in (None, s["request_id"])}



def test_a_recording_regresses_to_itself_bit_for_bit(recordings, tmp_path):
    junit = tmp_path / "regress.xml"
    rrd = tmp_path / "targets.rrd"
    run, report = regress(recordings.whole, tmp_path, "--junit", str(junit), "--rrd", str(rrd))
    assert run.returncode == 0, run.stdout + run.stderr
    assert outcomes(report) == {s: "same" for s in STEPS}
    assert report["agree"] and not report["truncated"]
    # Exact inputs give the same outputs bit for bit, not merely within the tolerances.
    diffs = [r["diff"] for r in report["rows"] if r["diff"] is not None]
    assert len(diffs) >= 10 and max(diffs) == 0.0
    counts = {r["quantity"]: r for r in report["rows"]}
    assert int(counts["targets"]["recorded"]) > 5
    assert counts["targets"]["recorded"] == counts["targets"]["new"]
    assert "agree: all 5 compared steps" in run.stdout
    xml = junit.read_text()
    assert 'tests="5" failures="0" errors="0" skipped="0"' in xml
    printed = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "print",
                              str(rrd)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    for side in ("recorded", "new"):  # side by side: one 3D view of each
        assert f" - /{side}/targets - " in printed.stdout
        assert f" - /{side}/targets/axes - " in printed.stdout
    assert printed.stdout.count("ViewBlueprint:space_origin") == 2


def test_a_coarser_spacing_differs_in_profile_and_target_counts(recordings, tmp_path):
    run, report = regress(recordings.whole, tmp_path, "--set", "pipeline.spacing=0.02")
    assert run.returncode == 1, run.stdout + run.stderr
    result = outcomes(report)
    # the spacing also sets the sampler's flying-pixel jump (three voxels): the cloud differs
    assert result["capture"] == "differs"
    assert result["profiles centre-x"] == result["targets centre-x"] == "differs"
    rows = {(r["step"], r["quantity"]): r for r in report["rows"]}
    points = rows[("profiles centre-x", "profile points")]
    targets = rows[("targets centre-x", "targets")]
    # Twice the spacing: about half the profile points and targets.
    assert abs(int(points["new"]) / int(points["recorded"]) - 0.5) < 0.15
    assert int(targets["new"]) < int(targets["recorded"])
    assert f"profile points: recorded {points['recorded']}, new {points['new']}" in run.stdout
    assert f"targets: recorded {targets['recorded']}, new {targets['new']}" in run.stdout
    assert "DIFFERS" in run.stdout


def test_a_killed_recorders_file_regresses_over_its_complete_steps(recordings, tmp_path):
    reader = RecordingReader(recordings.killed)
    sent = [(msg.key, getattr(m.decode_any(msg.payload), "command", "")) for msg in reader
            if msg.key in (KEYS.motion_plan, KEYS.motion_result)]
    assert reader.truncated  # no footer: the recorder never closed it
    # Killed during the second execution: both plans are on file, one execution's result.
    assert sent.count((KEYS.motion_plan, "")) == 2
    assert sent.count((KEYS.motion_result, "execute")) == 1
    run, report = regress(recordings.killed, tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "truncated" in run.stdout and report["truncated"]
    rids = sorted({s["request_id"] for s in report["steps"]})
    assert len(rids) == 2 and all(outcomes(report, rid) == {s: "same" for s in AUTO_STEPS}
                                  for rid in rids)
    diffs = [r["diff"] for r in report["rows"] if r["diff"] is not None]
    assert len(diffs) >= 20 and max(diffs) == 0.0  # bit for bit
    rows = {(r["request_id"], r["step"], r["quantity"]): r for r in report["rows"]}
    # The second iteration stitches onto the first and checks only what it adds, from
    # where the first execution left the arm.
    first = int(rows[(rids[0], "targets auto", "targets")]["recorded"])
    stitched = int(rows[(rids[1], "targets auto", "targets")]["recorded"])
    assert stitched > first > 5
    assert int(rows[(rids[1], "ik auto", "planned targets")]["recorded"]) == stitched - first


def test_a_recording_without_the_used_frames_names_what_is_missing(recordings, tmp_path, router):
    old = tmp_path / "old"
    rec = McapRecorder(old, KEYS)
    for msg in RecordingReader(recordings.whole):
        if msg.key != KEYS.sampler_frame:
            rec.write(msg.key, msg.payload, msg.publish_time_ns, msg.log_time_ns)
    rec.close()
    path = rec.stats.files[0]
    run, _ = regress(path, tmp_path)
    assert run.returncode == 2
    (rid,) = [step.request_id for step in read_steps(path).captures]
    assert f"capture {rid}: missing the frames the sampler merged ({KEYS.sampler_frame})" \
        in run.stdout
    port = int(router.bus.connect[0].rsplit(":", 1)[1])
    replayed = subprocess.run([sys.executable, "-m", "common.cli", "replay", str(path), "--fast",
                               "--start-delay", "0", "--topics", "sampler/capture"], cwd=ROOT,
                              env=bus_env(port), capture_output=True, text=True, timeout=60)
    assert replayed.returncode == 0, replayed.stderr
    assert (f"capture {rid}: the recording holds 0 of the 1 frames it merged "
            f"({KEYS.sampler_frame})") in replayed.stderr
    assert "no camera stream" in replayed.stderr


def test_replay_feeds_the_sampler_the_recorded_frames(recordings, make_bus, router):
    """`surfpath replay` of the requests alone, from the killed recorder's file: the
    sampler and profiler (in this process) get their frames from the replay's answers
    and make the recorded profiles again."""
    from services.profiler.service import ProfilerService
    from services.recorder.replay import decode_recorded, replay
    from services.sampler.service import SamplerService

    recorded = {}
    for msg in RecordingReader(recordings.killed, [KEYS.profiles]):
        p = decode_recorded(msg)
        recorded[p.request_id] = p
    assert len(recorded) == 2
    SamplerService(make_bus("sampler"), router).start()
    ProfilerService(make_bus("profiler"), router).start()
    player = make_bus("replay")
    again: dict[str, m.Profiles] = {}
    player.subscribe(KEYS.profiles, m.Profiles, lambda p: again.setdefault(p.request_id, p))
    time.sleep(0.3)
    # on the recorded schedule: a profile request follows its capture by the capture's and
    # the clustering's time, as a session sends it (sent at once, it could overtake the
    # capture request and be answered "unknown capture", which is the profiler's contract)
    stats = replay(player, recordings.killed, topics=[KEYS.capture, KEYS.profile_request])
    assert stats.truncated
    assert wait_until(lambda: len(again) == 2, 60)
    for rid, live in recorded.items():
        assert again[rid].slice_indices == live.slice_indices
        assert np.array_equal(again[rid].points, live.points)
        assert np.array_equal(again[rid].normals, live.normals)


# -- the comparisons, without a bus ---------------------------------------------------------


def profiles(points: np.ndarray, normals: np.ndarray) -> m.Profiles:
    return m.Profiles(request_id="r", mode="centre-x", axes=["x"], slice_indices=[3],
                      points=points, normals=normals,
                      profile_ids=np.zeros(len(points), np.int32), viewpoint=np.zeros(3))


def test_comparisons_measure_positions_and_angles_against_the_tolerances():
    rng = np.random.default_rng(3)
    points = rng.uniform(-1, 1, (50, 3))
    normals = np.tile([0.0, 0.0, 1.0], (50, 1))
    tol = c.Tolerances()
    same = c.compare_profiles("r", profiles(points, normals), profiles(points.copy(), normals),
                              tol)
    assert c.agree(same) and max(r.diff for r in same if r.diff is not None) == 0.0
    moved = points.copy()
    moved[7, 2] += 2e-6
    tilted = normals.copy()
    tilted[9] = [np.sin(np.radians(0.01)), 0.0, np.cos(np.radians(0.01))]
    rows = {r.quantity: r for r in c.compare_profiles("r", profiles(points, normals),
                                                      profiles(moved, tilted), tol)}
    assert rows["profile positions"].status == c.DIFFERS
    assert rows["profile positions"].diff == pytest.approx(2e-6, rel=1e-6)
    assert rows["profile normals"].diff == pytest.approx(0.01, rel=1e-6)
    loose = c.Tolerances(position_m=1e-5, angle_deg=0.1)
    assert c.agree(c.compare_profiles("r", profiles(points, normals), profiles(moved, tilted),
                                      loose))
    fewer = c.compare_profiles("r", profiles(points, normals),
                               profiles(points[:40], normals[:40]), tol)
    assert [(r.quantity, r.recorded, r.new, r.status) for r in fewer if r.status != c.SAME] == [
        ("profile points", "50", "40", c.DIFFERS)]
    assert c.max_angle_deg(np.zeros((1, 3)), np.zeros((1, 3))) == 0.0
    assert c.max_angle_deg(np.zeros((1, 3)), np.ones((1, 3))) == 180.0


def test_a_truncated_copy_keeps_the_steps_of_its_complete_chunks(recordings, tmp_path):
    whole = read_steps(recordings.whole)
    assert len(whole.captures) == 1 and not whole.truncated
    step = whole.captures[0]
    assert len(step.frames) == 1 and step.cloud is not None and step.clusters is not None
    ps = step.profiles[0]
    assert ps.targets is not None and ps.plan is not None and ps.seed is not None
    assert len(ps.plan.q) == len(ps.targets.camera_poses) and ps.ik_start == 0
    data = recordings.whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    for fraction in (0.3, 0.6, 0.9):
        cut.write_bytes(data[: int(len(data) * fraction)])
        part = read_steps(cut)
        assert part.truncated
        for capture, same in zip(part.captures, whole.captures):  # what is there is what
            assert capture.request_id == same.request_id          # the whole file holds
            assert capture.frames == same.frames[: len(capture.frames)]
            if capture.cloud is not None:
                assert np.array_equal(capture.cloud.points, same.cloud.points)
            assert not capture.missing_inputs(KEYS)  # frames come before the cloud
    # Most of the file is the camera stream, so no fraction reliably cuts a step: this
    # copy ends inside the chunk of the IK plan, as a recorder killed while writing it.
    cut = cut_copy(recordings.whole, tmp_path / "plan", KEYS.motion_plan)
    run, report = regress(cut, tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "is truncated" in run.stdout and report["truncated"]
    assert outcomes(report) == {**{s: "same" for s in STEPS - {"ik centre-x"}},
                                "ik centre-x": "not recorded"}
    assert (f"not compared, their outputs are not in the recording (it ends before them, "
            f"or they were not recorded): ik centre-x {step.request_id}") in run.stdout


def test_profiles_whose_request_is_cut_off_are_named_not_dropped(recordings, tmp_path):
    """The recorder writes what reaches it first first, so a profile request can follow
    its profiles; a file cut between them has the answer without the question."""
    cut = cut_copy(recordings.whole, tmp_path, KEYS.targets, held=KEYS.profile_request)
    (step,) = read_steps(cut).captures
    assert step.profiles == [] and [p.mode for p in step.unrequested] == ["centre-x"]
    assert step.recorded_outputs and not step.missing_inputs(KEYS)
    run, report = regress(cut, tmp_path)
    assert run.returncode == 2, run.stdout + run.stderr
    assert outcomes(report) == {"capture": "same", "clusters": "same",
                                "profiles centre-x": "missing input"}
    (row,) = [r for r in report["rows"] if r["step"] == "profiles centre-x"]
    assert row["quantity"] == "profile request" and row["new"] == "not compared"
    assert row["recorded"] == f"{len(step.unrequested[0].points)} profile points, no request"
    assert (f"cannot regress: the recording lacks the inputs of profiles centre-x "
            f"{step.request_id}") in run.stdout


def cut_copy(path: Path, directory: Path, stop: str, held: str | None = None) -> Path:
    """A copy of a recording that ends inside the chunk holding the first message on
    `stop` (a recorder killed while writing it); messages on `held` are moved into that
    chunk, so the copy lacks them too."""
    rec = McapRecorder(directory, KEYS)
    later = []
    for msg in RecordingReader(path):
        if msg.key == held:
            later.append(msg)
            continue
        if msg.key == stop:
            rec.flush_if_due(force=True)
            complete = rec.current_path.stat().st_size
            for kept in (*later, msg):
                rec.write(kept.key, kept.payload, kept.publish_time_ns, kept.log_time_ns)
            break
        rec.write(msg.key, msg.payload, msg.publish_time_ns, msg.log_time_ns)
    rec.close()
    (copy,) = rec.stats.files
    copy.write_bytes(copy.read_bytes()[: complete + 16])
    return copy


def test_bad_input_is_named_before_any_service_starts(tmp_path, capsys):
    from services.recorder.regress import main

    def run(*args: str) -> tuple[int, str]:
        code = main(list(args))
        out = capsys.readouterr()
        return code, out.out + out.err

    code, text = run(str(tmp_path / "none.mcap"))
    assert code == 2 and "none.mcap does not exist" in text
    (tmp_path / "text.mcap").write_text("not a recording")
    code, text = run(str(tmp_path / "text.mcap"))
    assert code == 2 and "is not an MCAP file" in text
    rec = McapRecorder(tmp_path, KEYS)
    rec.write(KEYS.joint_state, m.JointState(seq=0, names=["j"], position=np.zeros(1),
                                             velocity=np.zeros(1)).encode())
    rec.close()
    code, text = run(str(rec.stats.files[0]))
    assert code == 2 and "holds no capture request" in text
    code, text = run(str(rec.stats.files[0]), "--set", "pipeline.spacingg=0.02")
    assert code == 2 and "configuration error" in text and "spacingg" in text
    code, text = run(str(rec.stats.files[0]), "--position-tol", "-1")
    assert code == 2 and "tolerances must not be negative" in text


def test_target_comparison_names_the_parameters_that_differ():
    def targets(z_offset: float) -> m.InspectionTargets:
        poses = np.array([[0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0]] * 2)
        return m.InspectionTargets(
            request_id="r", camera_poses=poses, tcp_poses=poses, surface_points=poses[:, :3],
            normals=np.tile([0, 0, 1.0], (2, 1)), profile_ids=np.zeros(2, np.int32),
            parameters={"z_offset": z_offset, "targets": 2, "removed_close": 0})

    same = c.compare_targets("r", targets(0.25), targets(0.25), c.Tolerances())
    assert c.agree(same)
    rows = {r.quantity: r for r in c.compare_targets("r", targets(0.25), targets(0.3),
                                                     c.Tolerances())}
    assert (rows["target parameters"].recorded, rows["target parameters"].new) == (
        "z_offset=0.25", "z_offset=0.3")
    assert rows["target parameters"].status == c.DIFFERS
    assert rows["filter counts"].status == c.SAME


def test_a_request_under_its_own_id_is_a_step_of_the_capture_it_names(tmp_path):
    """A survey's views are asked about capture c1 under the id c1-views: the step reader
    files that request under c1 and pairs it with the answers under c1-views (recorded
    here before the request, as services' messages may be), and the capture's own
    request with its own answers."""
    from services.recorder.fixtures import session_messages

    sent = session_messages(KEYS, "c1")
    views = [(key, dataclasses.replace(msg, request_id="c1-views",
                                       **({"mode": "multi-x"} if key == KEYS.profiles else {})))
             for key, msg in sent if key in (KEYS.profiles, KEYS.targets)]
    at = next(i for i, (key, _) in enumerate(sent) if key == KEYS.profile_request)
    asked = (KEYS.profile_request, m.ProfileRequest(request_id="c1-views", capture_id="c1",
                                                    mode="multi-x"))
    rec = McapRecorder(tmp_path / "rec", KEYS)
    for key, msg in [*sent[:at], *views, asked, *sent[at:]]:
        rec.write(key, msg.encode())
    rec.close()
    (step,) = read_steps(rec.stats.files[0], KEYS).captures
    assert step.request_id == "c1"
    first, second = step.profiles
    assert first.request.request_id == "c1-views" and first.profiles.request_id == "c1-views"
    assert first.profiles.mode == "multi-x" and first.targets.request_id == "c1-views"
    assert second.request.request_id == "c1" and second.profiles.request_id == "c1"
    assert second.profiles.mode == "centre-x" and second.targets.request_id == "c1"
    assert not step.unrequested
