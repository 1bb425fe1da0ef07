"""The session's requests to the services: send, wait for the answer, and ride out what
goes wrong on the way.

A step waits for its result by request id. It fails at once on an ErrorReport for that
request, unless the report is admission's refusal (common/admission.py): a request
refused as busy was not acted on and is sent again shortly, one refused as a duplicate
is already under way and its answer is awaited; expired or too large fails. It fails
naming the service when the service's liveliness token is gone for longer than
`LOST_SERVICE_S` (it is re-asked if the service comes back, e.g. restarted by the
process manager), and fails naming the service when no answer comes in time.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import messages as m
from common.bus import Bus
from common.config import Config
from services.session.shots import arm_speed

log = logging.getLogger("services.session.controller")

# a router restart under supervisord, with every client reconnecting, outlasted 6 s on a
# slow 2-core machine (the client-mode restart test failed at 6 s and passes at 15 s)
LOST_SERVICE_S = 15.0
ARM_QUIET_S = 2.0  # an execution still waits this long after the arm was last seen moving
BUSY_RETRY_S = 0.2  # a request refused as busy is sent again after this
# A request not answered this long, its service alive, is sent again: a router restart
# shorter than the liveliness lease loses it (or its answer) without the service ever
# being seen gone. The services answer a request they have seen with the same answer (a
# motion still under way: refused as a duplicate, which the wait skips).
REASK_S = 10.0
SETTLE_WINDOW_S = 0.05  # the settle check's speed: over at least this much of the positions
INBOX_SIZE = 64  # results nobody took (other clients' sessions, replays) are forgotten


def _trim(items: dict) -> None:
    """Drop the oldest entries (dicts keep insertion order) beyond INBOX_SIZE."""
    while len(items) > INBOX_SIZE:
        del items[next(iter(items))]


class StepFailed(RuntimeError):
    """A step that failed; `answered`: the service refused the request, naming why (not a
    timeout or a lost service, after which its answer may still come)."""

    def __init__(self, step: str, service: str, reason: str, answered: bool = False):
        self.step, self.service, self.reason, self.answered = step, service, reason, answered
        super().__init__(f"{step}: {service}: {reason}")


class Cancelled(RuntimeError):
    pass


@dataclass
class Inbox:
    """Results from the bus, kept by (type, request id) until a step takes them. Only the
    results of the sessions `expect`ed are kept; others' (a flood's clouds and refusals)
    are skipped unread when their attachment names their request. With `keep_all` (a
    private bus with no other client) every result is kept."""

    bus: Bus
    keep_all: bool = False
    _items: dict[tuple[str, str], m.Message] = field(default_factory=dict)
    _errors: dict[str, m.ErrorReport] = field(default_factory=dict)
    _cond: threading.Condition = field(default_factory=threading.Condition)
    _expected: tuple[str, ...] = ()  # session request ids; replaced whole, read unlocked

    def __post_init__(self) -> None:
        k = self.bus.keys
        for key, cls in ((k.cloud, m.PointCloud), (k.clusters, m.Clusters),
                         (k.profiles, m.Profiles), (k.targets, m.InspectionTargets),
                         (k.motion_result, m.MotionResult)):
            self.bus.subscribe(key, cls, self._put, queue_size=256, accept=self._wanted)
        self.bus.subscribe(k.error, m.ErrorReport, self._put_error, queue_size=256,
                           accept=self._wanted)
        # When the arm was last seen moving: a real arm's execution takes as long as it takes.
        self.arm_moving_at = 0.0
        self.joint_state: m.JointState | None = None  # the newest, for the settle check
        # (stamp, positions) of the last SETTLE_WINDOW_S and a little more: the settle
        # check's speed, from positions (a reported velocity can be stale at rest:
        # franky-sim's FR3 reports joint 7 at 0.077 rad/s while it stands still)
        self._recent: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self.joint_history: list | None = None  # (stamp, q) while a sweep records them
        self._joint_cond = threading.Condition()
        self.bus.subscribe(k.joint_state, m.JointState, self._put_joint_state, stream=True)

    def _put_joint_state(self, msg: m.JointState) -> None:
        if msg.moving:
            self.arm_moving_at = time.monotonic()
        history = self.joint_history
        if history is not None:
            history.append((msg.stamp, msg.position[:7].astype(float)))
        with self._joint_cond:
            self.joint_state = msg
            recent = self._recent
            recent.append((msg.stamp, msg.position.astype(float)))
            while len(recent) > 2 and recent[1][0] <= msg.stamp - SETTLE_WINDOW_S:
                recent.popleft()
            self._joint_cond.notify_all()

    def measured_speed(self) -> float | None:
        """The fastest joint's speed (rad/s) from the positions of the last
        SETTLE_WINDOW_S; None until the joint states span that long."""
        recent = self._recent
        if len(recent) < 2 or recent[-1][0] - recent[0][0] < SETTLE_WINDOW_S:
            return None
        (t0, q0), (t1, q1) = recent[0], recent[-1]
        return float(np.abs(q1 - q0).max() / (t1 - t0))

    def settled(self, max_speed: float, timeout: float) -> tuple[m.JointState | None, str]:
        """The newest joint state once the arm rests (not moving, no joint faster than
        `max_speed` over the last SETTLE_WINDOW_S of positions, or by the reported
        velocity before the states span that long), or None and why not after
        `timeout`."""

        def speed(js: m.JointState) -> float:
            measured = self.measured_speed()
            return arm_speed(js) if measured is None else measured

        def rests() -> bool:
            js = self.joint_state
            return js is not None and not js.moving and speed(js) <= max_speed

        with self._joint_cond:
            if self._joint_cond.wait_for(rests, timeout):
                return self.joint_state, ""
            js = self.joint_state
            fastest = None if js is None else speed(js)
        if js is None:
            return None, f"no joint state within {timeout:.1f} s"
        return None, (f"the arm did not settle within {timeout:.1f} s (moving: {js.moving}, "
                      f"fastest joint {fastest:.3f} rad/s over its positions)")

    def expect(self, session_id: str) -> None:
        """Keep the results of requests of this session (their ids start with its id)."""
        with self._cond:
            self._expected = (*self._expected, session_id)

    def done(self, session_id: str) -> None:
        with self._cond:
            self._expected = tuple(s for s in self._expected if s != session_id)
            for item in [i for i in self._items if i[1].startswith(session_id)]:
                del self._items[item]

    def _wanted(self, received: Any) -> bool:
        """A request id of an expected session, or none named (read the message)."""
        rid = received.request_id
        return not rid or self._wanted_id(rid)

    def _put(self, msg: m.Message) -> None:
        if not self._wanted_id(msg.request_id):
            return
        with self._cond:
            self._items[(msg.TYPE, msg.request_id)] = msg
            _trim(self._items)
            self._cond.notify_all()

    def _wanted_id(self, request_id: str) -> bool:
        return self.keep_all or any(request_id.startswith(s) for s in self._expected)

    def _put_error(self, msg: m.ErrorReport) -> None:
        wanted = [rid for rid in msg.answers if self._wanted_id(rid)]
        if wanted:
            with self._cond:
                self._errors.update(dict.fromkeys(wanted, msg))
                _trim(self._errors)
                self._cond.notify_all()

    def take(self, cls: type[m.Message], request_id: str) -> m.Message | None:
        with self._cond:
            return self._items.pop((cls.TYPE, request_id), None)

    def error(self, request_id: str) -> m.ErrorReport | None:
        with self._cond:
            return self._errors.pop(request_id, None)

    def wait(self, timeout: float) -> None:
        with self._cond:
            self._cond.wait(timeout)


Reporter = Callable[[str, str, float], None]  # (step, message, progress)


class RequestClient:
    """A session's request client: `call` sends a request and returns its answer."""

    def __init__(self, bus: Bus, config: Config, inbox: Inbox, cancelled: threading.Event,
                 report: Reporter):
        self.bus, self.config, self.inbox = bus, config, inbox
        self.cancelled, self._report = cancelled, report

    def call(self, step: str, service: str, cls: type[m.Message], request_id: str,
               send: Callable[[], None], resend: bool = True,
               timeout: float | None = None, progress: float = 0.0,
               since: float | None = None, again: Callable[[], None] | None = None,
               while_moving: bool = False) -> Any:
        """Send, then wait for the result. A process of `service` started since the step
        began (or since `since`: the step that fed it) has lost what it held: the request
        is sent again when that is safe (`resend`; never a motion), else the step fails
        naming it. The same process back after a loss (a router restart, which may have
        lost the request or its answer) is always asked again: the services answer a
        request id they have seen with the same answer (`RequestLog`), so nothing is
        done twice. Asking again calls `again` (default `send`). With `while_moving`, the
        timeout does not end the wait while the arm is seen moving."""
        since = time.monotonic() if since is None else since
        again = again or send
        # a service not up when the request went out, that comes up later, never held it:
        # its first process is an arrival, not a restart
        absent = service not in self.bus.alive_services()
        send()
        timeout = timeout or self.config.session.step_timeout_s
        started = time.monotonic()
        deadline = started + timeout
        lost_since: float | None = None
        next_check = started + 0.5
        next_heartbeat = started + 5.0
        reask_at = started + REASK_S
        retry_at: float | None = None
        while True:
            if self.cancelled.is_set():
                raise Cancelled(step)
            msg = self.inbox.take(cls, request_id)
            if msg is not None:
                return msg
            err = self.inbox.error(request_id)
            now = time.monotonic()
            if err is not None and err.refused == "busy":
                log.info("[%s] %s is busy (%s); asking again", step, err.service, err.reason)
                retry_at = now + BUSY_RETRY_S
            elif err is not None and err.refused != "duplicate":
                raise StepFailed(step, err.service, err.reason, answered=True)
            if retry_at is not None and now >= retry_at:
                retry_at = None
                again()
            if now >= reask_at:
                reask_at = now + REASK_S
                if (service in self.bus.alive_services()
                        and not self.bus.started_since(service, since)):
                    log.info("[%s] no answer from %s in %.0f s; asking again", step, service,
                             REASK_S)
                    again()
            if now >= next_heartbeat:  # long steps (execution) still show progress
                next_heartbeat = now + 5.0
                self._report(step, f"waiting for {service} ({now - started:.0f} s)", progress)
            if now >= next_check:
                next_check = now + 0.5
                alive = service in self.bus.alive_services()
                restarted = self.bus.started_since(service, since)
                if alive and absent and restarted:
                    log.info("[%s] %s is up; sending the request again", step, service)
                    since, lost_since, deadline = now, None, now + timeout
                    again()
                elif not alive and lost_since is None:
                    lost_since = now
                    log.warning("[%s] %s is not alive; waiting for it to come back", step, service)
                elif restarted:
                    if not resend:
                        raise StepFailed(step, service, f"service {service} restarted during "
                                         f"the step; not repeating it")
                    log.warning("[%s] %s restarted; asking again", step, service)
                    since, lost_since, deadline = now, None, now + timeout
                    again()
                elif alive and lost_since is not None:
                    log.warning("[%s] %s is back (the same process); asking again",
                                step, service)
                    lost_since, deadline = None, now + timeout
                    again()
                absent = absent and not alive
                # one not up yet (`surfpath up` still starting it) has the step's time
                if lost_since is not None and now - lost_since > (timeout if absent
                                                                  else LOST_SERVICE_S):
                    raise StepFailed(step, service, f"service {service} is not running "
                                     f"({'never came up' if absent else 'gone'} for "
                                     f"{now - lost_since:.0f} s)")
            if now > deadline and while_moving and now - self.inbox.arm_moving_at < ARM_QUIET_S:
                deadline = now + ARM_QUIET_S
            if now > deadline:
                raise StepFailed(step, service, f"no answer from {service} within "
                                 f"{timeout:.0f} s")
            self.inbox.wait(0.05)

    def comes_back(self, service: str, deadline: float) -> bool:
        """Wait (at most LOST_SERVICE_S, and not past `deadline`) until `service` is alive."""
        until = min(time.monotonic() + LOST_SERVICE_S, deadline)
        while service not in self.bus.alive_services():
            if time.monotonic() >= until or self.cancelled.is_set():
                return False
            time.sleep(0.1)
        time.sleep(0.3)  # its queryable declared anew on the router too
        return True
