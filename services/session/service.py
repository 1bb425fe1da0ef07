"""The session service: one inspection at a time, questions answered over the bus."""

from __future__ import annotations

import argparse
import collections
import logging
import threading
from typing import Any

from common import messages as m
from common.bus import Bus
from common.config import Config
from common.service import service_main
from services.session.controller import InspectionSession
from services.session.requests import Cancelled, Inbox, StepFailed

log = logging.getLogger(__name__)

ANSWER_TIMEOUT_S = 600.0
STATUSES_KEPT = 64


class SessionService:
    def __init__(self, bus: Bus, config: Config):
        self.bus, self.config = bus, config
        self._lock = threading.Lock()
        self._running: threading.Thread | None = None
        self._cancelled = threading.Event()
        self._answers: dict[str, Any] = {}
        self._answer_cond = threading.Condition()
        # The last status of recent sessions: a client that lost some (a router restart)
        # asks for it again with the "status" command.
        self._last: collections.OrderedDict[str, m.SessionStatus] = collections.OrderedDict()
        # Sessions started, by request id: a client that heard nothing sends its command
        # again (the first may have been lost), which must not start the session twice.
        self._started: collections.OrderedDict[str, None] = collections.OrderedDict()

    def start(self) -> None:
        self.bus.track_alive()
        self.inbox = Inbox(self.bus)
        self._status_pub = self.bus.publisher(self.bus.keys.session_status, m.SessionStatus)
        # A command is one request per (session, command, step): a client's "answer" and
        # "status" carry its session's id. A cancel skips the queue.
        self.admission = self.bus.commands(
            self.bus.keys.session_command, m.SessionCommand, self.on_command,
            identity=lambda c: f"{c.request_id}/{c.command}/{c.args.get('step', '')}",
            urgent=lambda c: c.command == "cancel")

    def stop(self) -> None:
        self._cancelled.set()
        if self._running is not None:
            self._running.join(3.0)

    def _status(self, status: m.SessionStatus) -> None:
        with self._lock:
            self._last[status.request_id] = status
            self._last.move_to_end(status.request_id)
            while len(self._last) > STATUSES_KEPT:
                self._last.popitem(last=False)
        self._status_pub.put(status)

    def on_command(self, cmd: m.SessionCommand) -> None:
        if cmd.command == "status":
            with self._lock:
                last = self._last.get(cmd.request_id)
            if last is None:
                self.bus.report_error(self.bus.keys.session_command,
                                      f"no session {cmd.request_id!r} here", cmd.request_id)
            else:
                self._status_pub.put(last)
            return
        if cmd.command == "answer":
            with self._answer_cond:
                self._answers[str(cmd.args.get("step", ""))] = cmd.args.get("value")
                self._answer_cond.notify_all()
            return
        if cmd.command == "cancel":
            self._cancelled.set()
            return
        if cmd.command not in ("inspect", "replay"):
            self.bus.report_error(self.bus.keys.session_command,
                                  f"unknown session command {cmd.command!r} "
                                  "(inspect, replay, answer, cancel, status)", cmd.request_id)
            return
        with self._lock:
            if cmd.request_id in self._started:  # sent again, its statuses lost: not rerun
                last = self._last.get(cmd.request_id)
                if last is not None:
                    self._status_pub.put(last)
                return
            if self._running is not None and self._running.is_alive():
                self.bus.report_error(self.bus.keys.session_command,
                                      "a session is already running", cmd.request_id)
                return
            self._started[cmd.request_id] = None
            while len(self._started) > STATUSES_KEPT:
                self._started.popitem(last=False)
            self._cancelled.clear()
            self._running = threading.Thread(target=self._run, args=(cmd,), daemon=True,
                                             name=f"session-{cmd.request_id}")
            self._running.start()

    def _ask(self, session: InspectionSession):
        def ask(step: str, question: str, choices: list[dict[str, Any]], default: Any) -> Any:
            with self._answer_cond:
                self._answers.pop(step, None)
            session.report(step, question, 0.0, state="waiting", question=question,
                           choices=choices, default=default)
            with self._answer_cond:
                got = self._answer_cond.wait_for(
                    lambda: step in self._answers or self._cancelled.is_set(), ANSWER_TIMEOUT_S)
                if self._cancelled.is_set():
                    raise Cancelled(step)
                if not got:
                    raise StepFailed(step, "session", "no answer from the operator")
                answer = self._answers.pop(step)
            return default if answer is None else answer
        return ask

    def _run(self, cmd: m.SessionCommand) -> None:
        session = InspectionSession(self.bus, self.config, self.inbox, cmd.request_id,
                                    self._status, lambda *a: None, self._cancelled)
        session._ask = self._ask(session)
        self.inbox.expect(cmd.request_id)
        try:
            summary = session.replay(cmd.args) if cmd.command == "replay" else session.run(cmd.args)
        except StepFailed as exc:
            session.report(exc.step, f"failed: {exc.reason} (service {exc.service})", 1.0,
                           state="failed", service=exc.service, error=exc.reason,
                           summary=session.summary)
            return
        except Cancelled as exc:
            session.report(str(exc), "cancelled", 1.0, state="failed", service="session",
                           error="cancelled")
            return
        except Exception as exc:
            log.exception("session %s crashed", cmd.request_id)
            session.report("session", f"failed: {type(exc).__name__}: {exc}", 1.0,
                           state="failed", service="session", error=str(exc))
            return
        finally:
            self.inbox.done(cmd.request_id)
            session.close()
        session.report("done", "inspection complete", 1.0, state="done", summary=summary)


def _factory(bus: Bus, config: Config, _args: argparse.Namespace) -> SessionService:
    return SessionService(bus, config)


def main(argv: list[str] | None = None) -> int:
    return service_main("session", _factory, argv, description=__doc__)
