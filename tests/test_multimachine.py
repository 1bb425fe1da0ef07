"""Two machines: the workcell (router, camera, motion) and the processing PC (the rest).

Two network namespaces joined by a veth pair stand in for the two machines; every
service is a Zenoh client of the router on the workcell's address, configured only
through SURFPATH__BUS__* variables, and an inspection runs end to end across the link.
Needs root and `ip netns` (as CI has); fails without them.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from conftest import ROOT, wait_until

pytestmark = pytest.mark.slow

WORKCELL_IP, PROCESSING_IP = "10.231.7.1", "10.231.7.2"
ROUTER_PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def namespaces():
    assert os.geteuid() == 0 and shutil.which("ip"), \
        "network namespaces need root and iproute2 (ip): run the tests as root"
    tag = uuid.uuid4().hex[:6]
    workcell, processing = f"sp-cell-{tag}", f"sp-proc-{tag}"
    created: list[str] = []
    try:
        for ns in (workcell, processing):
            _ip("netns", "add", ns)
            created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", workcell, "link", "add", "veth-cell", "type", "veth", "peer", "name",
            "veth-proc", "netns", processing)
        for ns, dev, addr in ((workcell, "veth-cell", WORKCELL_IP),
                              (processing, "veth-proc", PROCESSING_IP)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        yield workcell, processing
    finally:
        for ns in created:  # deleting a namespace deletes its end of the veth pair too
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def _env(tmp: Path, extra: dict[str, str]) -> dict[str, str]:
    router = f'["tcp/{WORKCELL_IP}:{ROUTER_PORT}"]'
    env = dict(os.environ)
    env.update({"PYTHONUNBUFFERED": "1",
                "SURFPATH__BUS__MODE": '"client"',
                "SURFPATH__BUS__CONNECT": router,
                "SURFPATH__BUS__ROUTER_LISTEN": router,
                "SURFPATH__RECORDER__DIRECTORY": json.dumps(str(tmp / "rec")),
                "SURFPATH__SESSION__PATHS_DIRECTORY": json.dumps(str(tmp / "paths")),
                "SURFPATH__SHOTS__DIRECTORY": json.dumps(str(tmp / "inspections")),
                "SURFPATH__MOTION__SIM_SPEED": "20.0"})
    env.update(extra)
    return env


def test_an_inspection_across_two_machines(namespaces, tmp_path: Path):
    workcell, processing = namespaces
    procs: list[tuple[str, subprocess.Popen]] = []
    env = _env(tmp_path, {})

    def start(ns: str, name: str) -> None:
        log = open(tmp_path / f"{name}.log", "w")
        procs.append((name, subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", f"services.{name}"], cwd=ROOT,
            env=env, stdout=log, stderr=subprocess.STDOUT)))

    def logs() -> str:
        return "\n".join(f"--- {n}\n" + (tmp_path / f"{n}.log").read_text()[-1500:]
                         for n, _ in procs)

    try:
        start(workcell, "router")
        # Clients exit when the router is not there yet: wait until it accepts across the link.
        assert wait_until(lambda: subprocess.run(
            ["ip", "netns", "exec", processing, "bash", "-c",
             f"echo > /dev/tcp/{WORKCELL_IP}/{ROUTER_PORT}"], capture_output=True).returncode == 0,
            30, 0.2), logs()
        for name in ("camera", "motion"):
            start(workcell, name)
        for name in ("sampler", "profiler", "targets", "recorder", "session"):
            start(processing, name)
        # `surfpath status` on the processing PC: every service holds its token on the bus.
        assert wait_until(lambda: subprocess.run(
            ["ip", "netns", "exec", processing, sys.executable, "-m", "common.cli", "status"],
            cwd=ROOT, env=env, capture_output=True, timeout=60).returncode == 0, 150, 1.0), logs()
        out = tmp_path / "summary.json"
        result = subprocess.run(
            ["ip", "netns", "exec", processing, sys.executable, "-m", "common.cli", "inspect",
             "--yes", "--mode", "centre-x", "--timeout", "90", "--json", str(out)],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
        assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:] + logs()
        summary = json.loads(out.read_text())
        assert summary["state"] == "done"
        assert summary["summary"]["targets"] > 0 and summary["summary"]["executed_targets"] > 0
        dead = [n for n, p in procs if p.poll() is not None]
        assert not dead, f"exited: {dead}\n{logs()}"
    finally:
        for _, proc in reversed(procs):
            proc.terminate()
        for _, proc in procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert list((tmp_path / "rec").glob("*.mcap")), "the recorder on the other machine wrote"
