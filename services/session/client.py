"""`surfpath inspect`: drive an inspection session on running services from the terminal.

Where the original asked in a GUI, the terminal asks: the choices with their sizes and
a default (Enter takes it), unless the answer is on the command line (`--clusters`) or
`--yes` takes the defaults.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

from common import messages as m
from common.bus import Bus
from common.cli import UsageError, command
from common.config import add_config_args, config_from_args
from common.log import setup_logging
from services.session.requests import LOST_SERVICE_S

# Without news this long, ask the session for its last status (one may have been lost).
STATUS_POLL_S = 5.0


def add_session_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mode", help="profile mode: centre-x, centre-y, multi-x, multi-y, "
                        "specific-x:I,J, specific-y:I,J, auto (default: pipeline.profile_mode)")
    parser.add_argument("--samples", type=int,
                        help="frames per capture (default: pipeline.samples)")
    parser.add_argument("--start-pose", help="named start pose (default: session.start_pose)")
    parser.add_argument("--clusters", help="object cluster ids, e.g. 0,2 (default: ask, or the "
                        "centred cluster with --yes)")
    parser.add_argument("--auto", type=int, metavar="N", help="auto mode: N iterations, stitched")
    parser.add_argument("--no-execute", action="store_true", help="plan and check only")
    parser.add_argument("--fill-gaps", action="store_true",
                        help="after the shots, a target per gap of the coverage map, executed "
                        "with its shots, and the coverage mapped again")
    parser.add_argument("--yes", action="store_true", help="take every default, ask nothing")


def session_args(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {"yes": bool(args.yes), "execute": not args.no_execute}
    for name in ("mode", "samples", "start_pose"):
        if getattr(args, name, None) is not None:
            out[name] = getattr(args, name)
    if args.clusters:
        try:
            out["cluster_ids"] = [int(x) for x in args.clusters.split(",")]
        except ValueError:
            raise UsageError(f"--clusters {args.clusters!r} is not a list of ids like 0,2"
                             ) from None
    if args.auto:
        out["iterations"] = args.auto
    if getattr(args, "fill_gaps", False):
        out["fill_gaps"] = True
    return out


def _prompt(status: m.SessionStatus) -> Any:
    out = status.outcome
    print(f"\n{out.get('question', status.message)}")
    for choice in out.get("choices", []):
        details = ", ".join(f"{k} {v}" for k, v in choice.items() if k != "id")
        print(f"  [{choice['id']}] {details}")
    default = out.get("default")
    text = input(f"choice (Enter for {default}): ").strip()
    if not text:
        return default
    if isinstance(default, list):
        return [int(x) for x in text.replace(" ", "").split(",")]
    return text


def run_session(bus: Bus, command: str, args: dict[str, Any], timeout: float,
                echo: Callable[[str], None] = print,
                prompt: Callable[[m.SessionStatus], Any] = _prompt) -> m.SessionStatus:
    """Send one session command and follow its statuses to the end (done or failed). A
    command the session refused as busy (admission) is sent again shortly; any other
    error report on the command key naming this session ends it."""
    request_id = uuid.uuid4().hex[:12]
    statuses: list[m.SessionStatus] = []
    errors: list[m.ErrorReport] = []
    cond = threading.Condition()

    def on_status(msg: m.SessionStatus) -> None:
        if msg.request_id == request_id:
            with cond:
                if statuses and msg == statuses[-1]:
                    return  # sent again on our asking: nothing new
                statuses.append(msg)
                cond.notify_all()

    def on_error(msg: m.ErrorReport) -> None:
        if request_id in msg.answers and msg.key == bus.keys.session_command:
            with cond:
                errors.append(msg)
                cond.notify_all()

    bus.track_alive()
    def ours(received: Any) -> bool:  # skips other sessions' statuses and errors unread
        return received.request_id in ("", request_id)

    endpoints = [bus.subscribe(bus.keys.session_status, m.SessionStatus, on_status,
                               queue_size=256, accept=ours),
                 bus.subscribe(bus.keys.error, m.ErrorReport, on_error, accept=ours)]
    commands = bus.publisher(bus.keys.session_command, m.SessionCommand)
    endpoints.append(commands)
    try:
        missing = bus.wait_for_services(["session"], timeout=15)
        if missing:
            raise RuntimeError("the session service is not running (start it with surfpath up)")
        time.sleep(0.3)  # let the session's subscription match ours
        sent = time.monotonic()
        last_sent = m.SessionCommand(request_id=request_id, command=command, args=args)
        commands.put(last_sent)
        seen = 0
        deadline = time.monotonic() + timeout
        next_check, missing_since = time.monotonic() + 1.0, None
        last_news = time.monotonic()
        while True:
            with cond:
                cond.wait_for(lambda seen=seen: len(statuses) > seen or errors, timeout=0.5)
                new, seen = statuses[seen:], len(statuses)
                refusals, errors[:] = list(errors), []
            for err in refusals:
                if err.refused == "busy":  # not acted on: safe to send again
                    time.sleep(0.2)
                    commands.put(last_sent)
                elif err.refused != "duplicate":
                    raise RuntimeError(f"the session service: {err.reason}")
            if new:
                last_news = time.monotonic()
                deadline = last_news + timeout
            for status in new:
                if status.state == "waiting":
                    answer = prompt(status)
                    last_sent = m.SessionCommand(request_id=request_id, command="answer",
                                                 args={"step": status.step, "value": answer})
                    commands.put(last_sent)
                    deadline = time.monotonic() + timeout
                    continue
                echo(f"[{status.step:<10}] {status.message}")
                if status.state in ("done", "failed"):
                    return status
            if bus.started_since("session", sent):  # a new process: it never heard of ours
                raise RuntimeError("the session service restarted during the session")
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"no session progress within {timeout:.0f} s")
            if now - last_news > STATUS_POLL_S:  # a status may have been lost: ask for the last
                last_news = now
                # none yet: the command itself may have been lost; the session runs it once
                commands.put(m.SessionCommand(request_id=request_id, command="status")
                             if statuses else last_sent)
            if now > next_check:  # gone, or the router is restarting: allow it to return
                next_check = now + 0.5
                if "session" in bus.alive_services():
                    missing_since = None
                elif missing_since is None:
                    missing_since = now
                elif now - missing_since > LOST_SERVICE_S:  # as the session allows a service
                    raise RuntimeError("the session service stopped during the session")
    finally:  # a client running many sessions keeps no endpoints of finished ones
        for endpoint in endpoints:
            endpoint.undeclare()


def print_summary(summary: dict[str, Any], echo: Callable[[str], None] = print) -> None:
    rows = [("frames", "frames"), ("points", "points in cloud"), ("clusters", "clusters"),
            ("survey_views", "survey views planned"),
            ("survey_views_reachable", "survey views reachable"),
            ("survey_views_captured", "survey views captured"),
            ("survey_skipped", "survey skipped"),
            ("profiles", "profiles"), ("profile_points", "profile points"),
            ("targets", "targets"), ("reachable", "reachable"), ("unreachable", "unreachable"),
            ("executed_targets", "executed"),
            ("shots_taken", "shots taken"), ("shots_missed", "shots missed"),
            ("sweeps_refused", "sweeps taken as stops"),
            ("time_per_shot_ms", "time per shot (ms)"),
            ("inspected_share_before_gaps", "inspected before the gaps"),
            ("gap_targets", "gap targets"), ("gap_targets_reachable", "gap targets reachable"),
            ("inspected_share", "inspected share"), ("coverage_patches", "object patches"),
            ("patches_seen_through", "patches seen through"),
            ("gaps", "gaps"),
            ("tracking_error_max_rad", "tracking error max (rad)"),
            ("tracking_error_rms_rad", "tracking error RMS (rad)"),
            ("path_length_m", "path length (m)"),
            ("cycle_time_s", "cycle time (s)"), ("max_joint_jump_rad", "largest joint jump (rad)"),
            ("max_joint_jump_in_profile_rad", "in-profile jump (rad)"),
            ("reconfigurations_in_profiles", "in-profile reconfigurations"),
            ("saved_path", "saved path"), ("inspection_folder", "inspection folder")]
    echo("\nsummary")
    for key, label in rows:
        if key in summary:
            echo(f"  {label:<26} {summary[key]}")
    for k, gap in enumerate(summary.get("gap_list", []), start=1):  # the largest first
        x, y, z = gap["centroid_m"]
        sx, sy, sz = gap["size_m"]
        echo(f"  {'gap ' + str(k):<26} {gap['area_cm2']} cm2 at ({x}, {y}, {z}) m, "
             f"{sx} x {sy} x {sz} m")
    for kind, count in sorted(summary.get("unreachable_reasons", {}).items(),
                              key=lambda item: -item[1]):
        echo(f"  {'  unreachable: ' + kind:<26} {count}")
    swings = summary.get("reconfiguration_list", [])
    for item in swings[:5]:
        echo(f"  {'  reconfiguration':<26} profile {item['profile']}: targets "
             f"{item['from_target']} -> {item['to_target']}, {item['joint_change_rad']} rad")
    if len(swings) > 5:
        echo(f"  {'  reconfiguration':<26} and {len(swings) - 5} more (--json lists all)")
    for stage, ms in summary.get("timings_ms", {}).items():
        echo(f"  {'time ' + stage + ' (ms)':<26} {ms}")


@command("surfpath inspect")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="surfpath inspect", description=__doc__.splitlines()[0])
    add_config_args(parser)
    add_session_args(parser)
    parser.add_argument("--replay", metavar="PATH_FILE", help="execute a saved path instead")
    parser.add_argument("--offset", nargs=3, type=float, default=[0.0, 0.0, 0.0],
                        metavar=("X", "Y", "Z"), help="shift a replayed path (m)")
    parser.add_argument("--json", metavar="OUT", help="write the summary as JSON")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds without progress")
    args = parser.parse_args(argv)
    setup_logging("inspect", "WARNING")
    config = config_from_args(args)
    payload = session_args(args)
    command = "inspect"
    if args.replay:
        command = "replay"
        payload.update(path=args.replay, offset=args.offset)
    with Bus(config, f"inspect-{uuid.uuid4().hex[:6]}") as bus:
        try:
            final = run_session(bus, command, payload, args.timeout)
        except (RuntimeError, TimeoutError) as exc:
            print(f"surfpath inspect: {exc}", file=sys.stderr)
            return 1
    summary = final.outcome.get("summary", {})
    print_summary(summary)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"state": final.state, "summary": summary, **final.outcome}, fh, indent=2)
    return 0 if final.state == "done" else 1
