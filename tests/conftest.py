"""Shared fixtures: a free loopback port per test, a real bus router on it, bus configs."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.bus import Bus, run_router
from common.config import Config, load_config

ROOT = Path(__file__).resolve().parents[1]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow end-to-end tests first: the workers (`-n`, pytest-xdist) take tests in
    this order, so the long ones run side by side rather than one of them last, alone."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bus_overrides(port: int) -> list[str]:
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    return [f"bus.router_listen={endpoint}", f"bus.connect={endpoint}"]


def bus_env(port: int) -> dict[str, str]:
    """Environment for service subprocesses that meet at the test's router."""
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    env = dict(os.environ)
    env["SURFPATH__BUS__ROUTER_LISTEN"] = endpoint
    env["SURFPATH__BUS__CONNECT"] = endpoint
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture(autouse=True)
def ordinary_scheduling():
    """No test may leave the test process real-time (libfranka raises the thread that
    connects): every later process would inherit it and starve the 2-core machine."""
    yield
    policy = os.sched_getscheduler(0)
    if policy != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        pytest.fail(f"the test left the test process with scheduling policy {policy}")


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def config(port: int) -> Config:
    return load_config(overrides=bus_overrides(port), env={})


@pytest.fixture
def router(config: Config):
    """A real Zenoh router on the test's port, in a thread."""
    stop = threading.Event()
    thread = threading.Thread(target=run_router, args=(config, stop), daemon=True)
    thread.start()
    time.sleep(0.2)
    yield config
    stop.set()
    thread.join(5)


@pytest.fixture
def make_bus(router: Config):
    """Open real bus sessions for named services; all are closed after the test."""
    opened: list[Bus] = []

    def _open(service: str, cfg: Config | None = None) -> Bus:
        bus = Bus(cfg or router, service)
        bus.announce()
        opened.append(bus)
        return bus

    yield _open
    for bus in opened:
        bus.close()


def start_service(name: str, port: int, *args: str, env: dict[str, str] | None = None):
    """Start `python -m services.NAME` against the test's router; the caller stops it."""
    full_env = bus_env(port)
    full_env.update(env or {})
    return subprocess.Popen([sys.executable, "-m", f"services.{name}", *args], cwd=ROOT,
                            env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def stop_service(proc: subprocess.Popen, timeout: float = 5.0) -> str:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read() if proc.stdout else ""


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


@pytest.fixture
def stack_factory(tmp_path: Path):
    """Start every service of compose.yaml under supervisord on a free port, with the
    given scene and extra environment; returns (stack, bus) once all are ready."""
    from services.session.up import Stack, bus_env_for, load_compose, select

    started: list[Stack] = []
    buses: list[Bus] = []

    def start(scene: str, extra: dict[str, str] | None = None):
        port = free_port()
        config = load_config(overrides=bus_overrides(port), env={})
        env = bus_env_for(config)
        env.update({"SURFPATH__CAMERA__SCENE": json.dumps(scene),
                    "SURFPATH__RECORDER__DIRECTORY": json.dumps(str(tmp_path / "rec")),
                    "SURFPATH__SESSION__PATHS_DIRECTORY": json.dumps(str(tmp_path / "paths")),
                    "SURFPATH__SHOTS__DIRECTORY": json.dumps(str(tmp_path / "inspections")),
                    "SURFPATH__SESSION__STEP_TIMEOUT_S": "20",
                    "SURFPATH__MOTION__SIM_SPEED": "5"})
        env.update(extra or {})
        stack = Stack(select(load_compose(), []), env, log_file=tmp_path / "services.log")
        stack.start()
        started.append(stack)
        bus = Bus(config, "test")
        buses.append(bus)
        missing = set(stack.services)
        deadline = time.monotonic() + 120
        while missing and time.monotonic() < deadline:
            missing = stack.wait_ready(bus, 1.0)
        assert not missing, (tmp_path / "services.log").read_text()[-4000:]
        return stack, bus

    yield start
    for bus in buses:  # an open session keeps a thread of Zenoh's that blocks the exit
        bus.close()
    for stack in started:
        stack.stop()


_EXIT_STATUS: list[int] = []
LINGER_S = 10.0  # how long the threads still running at the end get to finish


def pytest_sessionfinish(session, exitstatus) -> None:
    _EXIT_STATUS.append(int(exitstatus))


def _idle_executor_worker(thread: threading.Thread) -> bool:
    """An executor's worker waiting for work: the interpreter's exit wakes and ends it."""
    frame = sys._current_frames().get(thread.ident or -1)
    return frame is not None and frame.f_code.co_name == "_worker" and \
        frame.f_code.co_filename.endswith("concurrent/futures/thread.py")


def _lingering_threads() -> list[threading.Thread]:
    """The threads that would keep the process from exiting (non-daemon ones, executor
    workers among them) still alive after LINGER_S, each named with where it stands."""
    import traceback

    deadline = time.monotonic() + LINGER_S
    lingering = []
    for thread in threading.enumerate():
        if thread.daemon or thread is threading.main_thread() or _idle_executor_worker(thread):
            continue
        thread.join(max(0.0, deadline - time.monotonic()))
        if thread.is_alive() and not _idle_executor_worker(thread):
            lingering.append(thread)
    frames = sys._current_frames()
    for thread in lingering:
        stack = "".join(traceback.format_stack(frames[thread.ident])[-4:]) \
            if thread.ident in frames else ""
        print(f"lingering thread {thread.name}:\n{stack}", file=sys.stderr)
    return lingering


def pytest_unconfigure(config) -> None:
    """A test that leaves a thread running would hold the process after pytest has
    reported (a Zenoh session never closed did, until stack_factory closed its bus): the
    run fails naming the threads, and ends, instead of hanging CI."""
    if _EXIT_STATUS and _lingering_threads():
        print("the tests above left threads running (a bus or service not closed)",
              file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS[0] or 1)
