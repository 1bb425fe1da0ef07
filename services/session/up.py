"""`surfpath up` and `surfpath status`: the services of compose.yaml under supervisord.

compose.yaml is the one source of truth: each service's command, environment,
depends_on (start order) and restart policy become a supervisord program. supervisord
restarts what fails according to the policy; readiness is every service's liveliness
token on the bus; SIGINT/SIGTERM stop everything in reverse start order within the
services' stop grace period (the recorder closes its file on SIGTERM).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from common.bus import Bus
from common.cli import command
from common.config import Config, add_config_args, config_from_args
from common.log import setup_logging

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_COMPOSE = ROOT / "compose.yaml"

# compose restart policy -> supervisord autorestart
_AUTORESTART = {"no": "false", "on-failure": "unexpected", "always": "true",
                "unless-stopped": "true"}


class ComposeError(ValueError):
    """compose.yaml asks for something `surfpath up` cannot run."""


@dataclass
class ComposeService:
    name: str
    command: list[str]
    environment: dict[str, str] = field(default_factory=dict)
    depends_on: list[str] = field(default_factory=list)
    restart: str = "no"
    stop_grace_s: float = 10.0
    profiles: list[str] = field(default_factory=list)


def _duration(text: str | int | float) -> float:
    if isinstance(text, (int, float)):
        return float(text)
    match = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", str(text).strip())
    if not match:
        raise ComposeError(f"stop_grace_period {text!r} is not a duration like 4s")
    value, unit = float(match.group(1)), match.group(2) or "s"
    return value * {"ms": 1e-3, "s": 1.0, "m": 60.0}[unit]


def _interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ${VAR:-default} and ${VAR} substitution."""
    def sub(match: re.Match) -> str:
        name, default = match.group(1), match.group(3) or ""
        return env.get(name) or default

    return re.sub(r"\$\{(\w+)(:-([^}]*))?\}", sub, value)


def load_compose(path: Path = DEFAULT_COMPOSE, env: dict[str, str] | None = None
                 ) -> dict[str, ComposeService]:
    env = dict(os.environ if env is None else env)
    if not path.is_file():
        raise ComposeError(f"{path} does not exist (pass --file)")
    doc = yaml.safe_load(path.read_text())
    services = {}
    for name, spec in (doc.get("services") or {}).items():
        command = spec.get("command")
        if isinstance(command, str):
            command = shlex.split(command)
        if not command:
            raise ComposeError(f"service {name}: no command")
        environment = spec.get("environment") or {}
        if isinstance(environment, list):
            environment = dict(item.split("=", 1) for item in environment)
        depends = spec.get("depends_on") or []
        depends = list(depends) if isinstance(depends, (list, dict)) else []
        restart = spec.get("restart", "no")
        if restart not in _AUTORESTART and not str(restart).startswith("on-failure"):
            raise ComposeError(f"service {name}: restart policy {restart!r} is not supported")
        services[name] = ComposeService(
            name=name, command=[str(c) for c in command],
            environment={k: _interpolate(str(v), env) for k, v in environment.items()
                         if v is not None},
            depends_on=depends, restart=str(restart).split(":")[0],
            stop_grace_s=_duration(spec.get("stop_grace_period", "10s")),
            profiles=list(spec.get("profiles") or []))
    for svc in services.values():
        for dep in svc.depends_on:
            if dep not in services:
                raise ComposeError(f"service {svc.name} depends on unknown service {dep!r}")
    return services


def start_order(services: dict[str, ComposeService]) -> list[str]:
    """Dependencies first (a topological order) among the given services; a dependency
    left out of them is not started (see `left_out`). A cycle is an error naming them."""
    order: list[str] = []
    state: dict[str, str] = {}

    def visit(name: str, trail: tuple[str, ...]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            raise ComposeError(f"depends_on cycle: {' -> '.join(trail + (name,))}")
        state[name] = "visiting"
        for dep in services[name].depends_on:
            if dep in services:
                visit(dep, trail + (name,))
        state[name] = "done"
        order.append(name)

    for name in sorted(services):
        visit(name, ())
    return order


def select(services: dict[str, ComposeService], profiles: list[str],
           only: list[str] | None = None) -> dict[str, ComposeService]:
    chosen = {n: s for n, s in services.items()
              if not s.profiles or set(s.profiles) & set(profiles)}
    if only:
        unknown = set(only) - set(services)
        if unknown:
            raise ComposeError(f"unknown services: {', '.join(sorted(unknown))}")
        chosen = {n: s for n, s in services.items() if n in only}
    return chosen


def left_out(chosen: dict[str, ComposeService]) -> dict[str, list[str]]:
    """Per dependency that the chosen services name but that is not among them: which
    of them depend on it."""
    out: dict[str, list[str]] = {}
    for name in sorted(chosen):
        for dep in chosen[name].depends_on:
            if dep not in chosen:
                out.setdefault(dep, []).append(name)
    return out


def supervisord_conf(services: dict[str, ComposeService], run_dir: Path) -> str:
    order = start_order(services)
    lines = [
        "[supervisord]", "nodaemon=true", f"logfile={run_dir / 'supervisord.log'}",
        f"pidfile={run_dir / 'supervisord.pid'}", "loglevel=warn", "",
        "[unix_http_server]", f"file={run_dir / 'supervisor.sock'}", "",
        "[rpcinterface:supervisor]",
        "supervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface", "",
        "[supervisorctl]", f"serverurl=unix://{run_dir / 'supervisor.sock'}", "",
    ]
    for priority, name in enumerate(order, start=1):
        svc = services[name]
        command = [sys.executable if c == "python" else c for c in svc.command]
        env = {k: v for k, v in svc.environment.items() if v != ""}
        for key, value in env.items():
            if "'" in value:
                raise ComposeError(f"service {name}: environment {key} contains a single quote")
        env_text = ",".join(f"{k}='{v.replace('%', '%%')}'" for k, v in sorted(env.items()))
        lines += [
            f"[program:{name}]",
            f"command={shlex.join(command).replace('%', '%%')}",
            f"directory={ROOT}",
            f"priority={priority * 10}",
            "autostart=true",
            f"autorestart={_AUTORESTART[svc.restart]}",
            "exitcodes=0",
            "startsecs=1",
            "startretries=5",
            "stopsignal=TERM",
            f"stopwaitsecs={max(1, int(round(svc.stop_grace_s)))}",
            "stopasgroup=true",
            "killasgroup=true",
            "redirect_stderr=true",
            "stdout_logfile=/dev/stdout",
            "stdout_logfile_maxbytes=0",
        ]
        if env_text:
            lines.append(f"environment={env_text}")
        lines.append("")
    # One group: supervisord starts its programs in priority order and stops them all at
    # once, so a stop takes the slowest service's time, not the sum of all.
    lines += ["[group:surfpath]", f"programs={','.join(order)}", ""]
    return "\n".join(lines)


class Stack:
    """The compose services running under one supervisord, started and stopped as a unit."""

    def __init__(self, services: dict[str, ComposeService], extra_env: dict[str, str],
                 log_file: Path | None = None):
        self.services = services
        self.run_dir = Path(tempfile.mkdtemp(prefix="surfpath-up-"))
        self.conf = self.run_dir / "supervisord.conf"
        self.conf.write_text(supervisord_conf(services, self.run_dir))
        self.env = {**os.environ, **extra_env}  # the programs inherit supervisord's environment
        self.log_file = log_file
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        out = open(self.log_file, "ab") if self.log_file else None
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "supervisor.supervisord", "-c", str(self.conf)],
            cwd=ROOT, env=self.env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

    def wait_ready(self, bus: Bus, timeout: float) -> set[str]:
        return bus.wait_for_services(self.services, timeout)

    def ctl(self, *args: str) -> str:
        result = subprocess.run(
            [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(self.conf), *args],
            capture_output=True, text=True, timeout=10)
        return result.stdout

    def pid_of(self, name: str) -> int | None:
        text = self.ctl("pid", f"surfpath:{name}").strip()
        return int(text) if text.isdigit() and int(text) > 0 else None

    def stop(self, timeout: float = 5.0) -> float:
        """SIGTERM supervisord (it stops the programs in reverse order); returns seconds."""
        if self.proc is None or self.proc.poll() is not None:
            return 0.0
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        # supervisord acts on signals and child exits only when its event loop wakes, at
        # least once a second; a connection to its control socket wakes it at once.
        while self.proc.poll() is None and time.monotonic() - t0 < timeout:
            self._wake()
            time.sleep(0.05)
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        return time.monotonic() - t0

    def _wake(self) -> None:
        try:
            with socket.socket(socket.AF_UNIX) as control:
                control.settimeout(0.2)
                control.connect(str(self.run_dir / "supervisor.sock"))
        except OSError:
            pass  # not listening (yet, or any more): nothing to wake


def bus_env_for(config: Config) -> dict[str, str]:
    """Environment that makes every service meet where this command's config says."""
    import json

    return {"SURFPATH__BUS__ROUTER_LISTEN": json.dumps(config.bus.router_listen),
            "SURFPATH__BUS__CONNECT": json.dumps(config.bus.connect),
            "SURFPATH__BUS__PREFIX": json.dumps(config.bus.prefix)}


def override_env(config_file: str | None, overrides: list[str]) -> dict[str, str]:
    """Environment that gives every service this command's --config and --set values."""
    env = {}
    if config_file:
        env["SURFPATH_CONFIG"] = str(Path(config_file).resolve())
    for item in overrides:
        key, value = item.split("=", 1)
        env["SURFPATH__" + key.upper().replace(".", "__")] = value
    return env


def _parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    add_config_args(parser)
    parser.add_argument("--file", type=Path, default=DEFAULT_COMPOSE, help="compose file")
    return parser


def up_parser() -> argparse.ArgumentParser:
    parser = _parser("surfpath up")
    parser.add_argument("--viewer", action="store_true", help="also start the Rerun viewer")
    parser.add_argument("--only", nargs="+", metavar="SERVICE", help="start only these")
    parser.add_argument("--ready-timeout", type=float, default=60.0)
    return parser


def plan(args: argparse.Namespace) -> tuple[dict[str, ComposeService], list[str]]:
    """The services `surfpath up` starts for its arguments, and what it says before it
    starts them: their order, and each dependency `--only` leaves out (a user sees why a
    service waits for one that is not there)."""
    services = select(load_compose(args.file), ["viewer"] if args.viewer else [], args.only)
    lines = [f"starting {len(services)} services from {args.file}: "
             f"{', '.join(start_order(services))}"]
    for dep, users in left_out(services).items():
        lines.append(f"not starting {dep}, which {', '.join(users)} "
                     f"depend{'s' if len(users) == 1 else ''} on (left out by --only)")
    return services, lines


@command("surfpath up", (ComposeError,))
def main(argv: list[str] | None = None) -> int:
    args = up_parser().parse_args(argv)
    log = setup_logging("up")
    config = config_from_args(args)
    services, lines = plan(args)
    extra = {**bus_env_for(config), **override_env(args.config, args.overrides)}
    stack = Stack(services, extra)
    stopping = False

    def on_signal(signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    for line in lines:
        log.info(line)
    stack.start()
    with Bus(config, "up") as bus:
        t0 = time.monotonic()
        missing = set(services)
        while missing and not stopping and time.monotonic() - t0 < args.ready_timeout:
            missing = stack.wait_ready(bus, 0.5)
        if missing and not stopping:
            log.error("not alive after %.0f s: %s", args.ready_timeout, ", ".join(sorted(missing)))
        elif not stopping:
            log.info("ready: all %d services alive on the bus (%.1f s)", len(services),
                     time.monotonic() - t0)
        while not stopping and stack.proc.poll() is None:
            time.sleep(0.2)
    took = stack.stop()
    log.info("stopped in %.1f s", took)
    return 0


@command("surfpath status", (ComposeError,))
def status_main(argv: list[str] | None = None) -> int:
    parser = _parser("surfpath status")
    args = parser.parse_args(argv)
    setup_logging("status", "WARNING")
    config = config_from_args(args)
    services = load_compose(args.file)
    with Bus(config, f"status-{os.getpid()}") as bus:
        time.sleep(0.5)
        alive = bus.alive_services(timeout=2.0)
    for name in start_order(services):
        state = "alive" if name in alive else "not running"
        if services[name].profiles and name not in alive:
            state += f" (started with: surfpath up --{services[name].profiles[0]})"
        print(f"  {name:<10} {state}")
    others = sorted(a for a in alive if a not in services and not a.startswith("status-"))
    if others:
        print(f"  also on the bus: {', '.join(others)}")
    return 0 if {n for n, s in services.items() if not s.profiles} <= alive else 1
