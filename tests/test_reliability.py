"""Faults on a whole stack: killed services, stalled subscribers, an unwritable recorder.

One stack of every compose service under supervisord (as `surfpath up` runs it), on a
free loopback port; services are killed with SIGKILL through their supervisord pids.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import psutil
import pytest

from common import messages as m
from common.bus import Bus
from common.config import Config, load_config
from conftest import ROOT, bus_overrides, free_port, wait_until
from services.recorder.replay import RecordingReader, decode_recorded
from services.session.client import run_session
from services.session.up import Stack, bus_env_for, load_compose, select

pytestmark = pytest.mark.slow

# The session step during which each service is killed: the step that needs it.
KILL_AT = {"session": "capture", "recorder": "capture", "camera": "capture",
           "sampler": "capture", "profiler": "clusters", "targets": "profiles",
           "motion": "execute", "router": "capture"}
FAIL_WITHIN_S = 10.0


def stack_env(config: Config, tmp: Path, **extra: Any) -> dict[str, str]:
    """Environment for a test stack: its own port and directories, fast simulated motion,
    and no survey (its views, captures and fusion are tested in tests/test_survey.py and
    the demo's end-to-end test; here they would only double each inspection's time)."""
    env = bus_env_for(config)
    env.update({"SURFPATH__RECORDER__DIRECTORY": json.dumps(str(tmp / "rec")),
                "SURFPATH__SESSION__PATHS_DIRECTORY": json.dumps(str(tmp / "paths")),
                "SURFPATH__SHOTS__DIRECTORY": json.dumps(str(tmp / "inspections")),
                "SURFPATH__SESSION__STEP_TIMEOUT_S": "20",
                "SURFPATH__MOTION__SIM_SPEED": "20.0",
                "SURFPATH__SURVEY__ENABLED": "false"})
    env.update({f"SURFPATH__{k.upper().replace('.', '__')}": json.dumps(v)
                for k, v in extra.items()})
    return env


def start_stack(tmp: Path, errors: list[m.ErrorReport] | None = None, mode: str = "peer",
                **extra: Any) -> tuple[Stack, Bus, Config]:
    """Every compose service, alive on the bus; the caller stops stack and bus. `errors`
    collects every error report from before the services start; `mode` is every
    session's Zenoh mode but the router's."""
    config = load_config(overrides=[*bus_overrides(free_port()), f'bus.mode="{mode}"'], env={})
    stack = Stack(select(load_compose(), []),
                  stack_env(config, tmp, **{"bus.mode": mode, **extra}),
                  log_file=tmp / "services.log")
    if mode == "peer":
        bus = Bus(config, "test")  # a peer joins the router once that is up
    else:
        stack.start()  # a client needs the router first
        assert wait_until(lambda: _router_listens(config), 30, 0.2), "the router never listened"
        bus = Bus(config, "test")
    bus.track_alive()
    if errors is not None:
        bus.subscribe(bus.keys.error, m.ErrorReport, errors.append, queue_size=1024)
    if mode == "peer":
        stack.start()
    missing = stack.wait_ready(bus, 120)
    if missing:
        bus.close()
        stack.stop()
        raise AssertionError(f"not alive: {missing}\n" + (tmp / "services.log").read_text()[-4000:])
    return stack, bus, config


def _router_listens(config: Config) -> bool:
    host, port = config.bus.connect[0].split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as probe:
        return probe.connect_ex((host, int(port))) == 0


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reliability")
    stack, bus, config = start_stack(tmp)
    yield stack, bus, tmp
    bus.close()
    stack.stop()


def inspect(bus: Bus, timeout: float = 60.0, on_step=None) -> m.SessionStatus:
    def echo(line: str) -> None:
        if on_step:
            on_step(line[1:].split("]")[0].strip())

    return run_session(bus, "inspect", {"yes": True, "mode": "centre-x"}, timeout=timeout,
                       echo=echo)


def test_every_service_listens_on_loopback_only(stack):
    stack, _, _ = stack
    for name in stack.services:
        pid = stack.pid_of(name)
        assert pid, name
        listening = [c.laddr for c in psutil.Process(pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        if name == "router":
            assert listening, "the router listens for the services"
        assert all(addr.ip == "127.0.0.1" for addr in listening), (name, listening)


def _wait_restarted(stack: Stack, bus: Bus, name: str, old_pid: int) -> None:
    assert wait_until(lambda: stack.pid_of(name) not in (None, old_pid), 30, 0.2), \
        f"{name} was not restarted"
    assert not bus.wait_for_services(stack.services, 60), f"{name} did not come back"


def test_each_killed_service_is_restarted_and_the_session_recovers_or_names_it(stack):
    stack, bus, tmp = stack
    assert inspect(bus).state == "done"  # warm: every service has served once
    outcomes: dict[str, str] = {}
    for name, step in KILL_AT.items():
        pid = stack.pid_of(name)
        assert pid, name
        reached = threading.Event()
        result: dict[str, Any] = {}

        def on_step(s: str, step: str = step) -> None:
            if s == step:
                reached.set()

        def run(result: dict[str, Any] = result, on_step=on_step) -> None:
            try:
                result["status"] = inspect(bus, on_step=on_step)
            except (RuntimeError, TimeoutError) as exc:
                result["error"] = exc
            result["at"] = time.monotonic()

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        assert reached.wait(60), f"the session never reached {step}"
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        thread.join(90)
        assert not thread.is_alive(), f"session hangs after killing {name}"
        status, error = result.get("status"), result.get("error")
        if status is not None and status.state == "done":
            outcomes[name] = "recovered"
        else:
            took = result["at"] - killed
            reason = str(error) if error else f"{status.outcome} {status.message}"
            if status is not None:
                assert status.outcome.get("service") == name, (name, reason)
            else:
                assert f"the {name} service" in reason, (name, reason)
            assert took < FAIL_WITHIN_S, f"{name}: failed after {took:.1f} s: {reason}"
            outcomes[name] = f"failed in {took:.1f} s"
        print(f"killed {name} at {step}: {outcomes[name]}", flush=True)
        _wait_restarted(stack, bus, name, pid)
    print("kill outcomes:", outcomes)
    assert inspect(bus).state == "done"  # the whole stack works again

    # The recorder was killed once: its first file has no footer, yet reads up to the kill.
    files = sorted((tmp / "rec").glob("*.mcap"))
    assert len(files) >= 2
    for path in files[:-1]:
        reader = RecordingReader(path)
        kinds = {type(decode_recorded(r)).__name__ for r in reader}
        assert "SessionStatus" in kinds, (path, kinds)


def test_a_router_restart_in_client_mode_is_ridden_out(tmp_path):
    """As clients of the router (required with access control) every session loses its
    link and its tokens when the router dies: the session waits for the same processes
    to come back and asks again, and completes."""
    stack, bus, _ = start_stack(tmp_path, mode="client")
    try:
        assert inspect(bus).state == "done"
        for step in ("capture", "profiles", "execute"):
            reached = threading.Event()
            result: dict[str, Any] = {}

            def run(step: str = step, result: dict[str, Any] = result,
                    reached: threading.Event = reached) -> None:
                result["status"] = inspect(bus, timeout=90,
                                           on_step=lambda s: s == step and reached.set())

            thread = threading.Thread(target=run, daemon=True)
            thread.start()
            assert reached.wait(60), step
            pid = stack.pid_of("router")
            os.kill(pid, signal.SIGKILL)
            thread.join(120)
            status = result.get("status")
            assert status is not None and status.state == "done", (
                step, status and status.message, status)
            print(f"router killed at {step}: the session completed")
            _wait_restarted(stack, bus, "router", pid)
    finally:
        bus.close()
        stack.stop()


STALLED_SUBSCRIBER = """
import sys, threading, time, zenoh
from common.config import load_config
from common.zenoh_config import zenoh_config
session = zenoh.open(zenoh_config(load_config().bus))
never = threading.Event()
sub = session.declare_subscriber(sys.argv[1], lambda sample: never.wait())
print("subscribed", flush=True)
time.sleep(60)
"""


def test_a_stalled_subscriber_never_stalls_the_camera_stream(stack):
    _, bus, _ = stack
    key = bus.keys.camera_frame("d435")

    def frame_rate(seconds: float) -> float:
        stamps: list[float] = []
        sub = bus.subscribe_raw(key, lambda item: stamps.append(time.monotonic()),
                                stream=True, queue_size=4)
        time.sleep(seconds)
        sub.undeclare()
        return (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 2 else 0.0

    baseline = frame_rate(2.0)
    assert baseline > 5.0
    release = threading.Event()
    # Two ways to stall: a bus handler that never returns (the bus drops its oldest frames
    # and counts them), and, in a process of its own as a stalled client would be, a raw
    # Zenoh callback that blocks its session's receive thread (in this process it would
    # hold up the Zenoh runtime this process's own subscriber shares).
    staller = Bus(bus.config, "stalled")
    blocked = staller.subscribe_raw(key, lambda item: release.wait(30), stream=True,
                                    queue_size=4)
    raw = subprocess.Popen([sys.executable, "-c", STALLED_SUBSCRIBER, key],
                           env={**os.environ, **bus_env_for(bus.config),
                                "PYTHONPATH": str(ROOT)},
                           stdout=subprocess.PIPE, text=True)
    try:
        assert raw.stdout.readline().strip() == "subscribed"
        time.sleep(1.0)
        stalled = frame_rate(3.0)
        assert blocked.stats.dropped > 0  # the stalled handler's queue dropped, not grew
    finally:
        release.set()
        raw.kill()
        raw.wait(10)
        staller.close()
    print(f"frames: {baseline:.1f} fps alone, {stalled:.1f} fps beside stalled subscribers "
          f"(stalled queue dropped {blocked.stats.dropped})")
    # the stream goes on; it does lose a quarter to a third of its rate on 2 cores beside
    # the stalled subscribers (Zenoh waits before dropping what their links cannot take)
    assert stalled > 0.5 * baseline


def test_commands_to_a_stalled_subscriber_are_never_dropped(stack):
    _, bus, _ = stack
    release = threading.Event()
    got: list[int] = []
    sink = Bus(bus.config, "slow-commands")
    key = f"{bus.keys.prefix}/bench/commands"

    def handler(msg: m.MotionCommand) -> None:
        release.wait(10)
        got.append(int(msg.request_id))

    sink.subscribe(key, m.MotionCommand, handler)
    pub = bus.publisher(key, m.MotionCommand)
    try:
        time.sleep(0.5)
        for i in range(300):
            pub.put(m.MotionCommand(request_id=str(i), command="stop"))
        time.sleep(1.0)
        release.set()
        assert wait_until(lambda: len(got) == 300, 10), f"{len(got)} of 300 commands"
        assert got == list(range(300))
    finally:
        release.set()
        pub.undeclare()
        sink.close()


def test_unwritable_recordings_are_reported_while_the_pipeline_keeps_running(tmp_path: Path):
    # Tests run as root, for whom a read-only directory is still writable: a directory
    # below a regular file can never be created.
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a regular file")
    errors: list[m.ErrorReport] = []
    stack, bus, _ = start_stack(tmp_path, errors, **{"recorder.directory": str(blocker / "rec")})
    try:
        recorder_pid = stack.pid_of("recorder")
        final = inspect(bus)
        assert final.state == "done", final.message
        assert final.outcome["summary"]["executed_targets"] > 0
        assert wait_until(lambda: any(e.service == "recorder" for e in errors), 5)
        report = next(e for e in errors if e.service == "recorder")
        assert "cannot write recording" in report.reason and "not-a-directory" in report.reason
        assert stack.pid_of("recorder") == recorder_pid  # reported, not crashed
    finally:
        bus.close()
        stack.stop()
