"""Admission of requests on command keys: bounded, fair between senders, never silent.

A command key (`Bus.commands`, or `Bus.queryable(..., admission=True)` for the IK query)
hands its service one request at a time, from a queue of at most `admission.queue`
requests of which at most `admission.per_sender` come from one sender (the bus names
the sender in every sample's attachment; a sender that names none, a plain Zenoh
client, counts as one: "anonymous"). Waiting requests are served round-robin between
senders, so one sender's flood delays another's request by at most the one in hand and
one of the flood's. A request that is not served is refused, with an answer naming it
and why (`ErrorReport.refused`; a query's error reply as well):

- busy: the queue, or the sender's share of it, is full;
- duplicate: a request with its id is waiting or in hand (the service's `RequestLog`
  refuses one still under way after that);
- expired: its deadline (`deadline_s` from its arrival; 0: the session's step timeout)
  passed before its turn;
- too_large: its payload is larger than any real message of its type can be
  (`payload_limits`), refused before it is copied out of Zenoh or decoded.

A refused request was not acted on, so sending it again is always safe. Refusals are
counted per reason (`Admission.counts`) and summed up in a log line at most every
`REPORT_S` while they happen. A sender's first refusal for a reason is answered at once
by a report of its own; more of its requests refused for that reason within `BURST_S` of
it are answered together, by one report naming them all (`ErrorReport.request_ids`), so a
flood of 20 000 requests does not make every subscriber of the error key (the session,
the recorder, the viewer) handle 20 000 reports while an inspection runs.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from common import messages as m
from common.config import Config

log = logging.getLogger(__name__)

REFUSED_MARK = "refused "  # how a query's error reply says it was refused
REPORT_S = 5.0
BURST_S = 0.05  # a sender's refusals for one reason within this go out as one report
BURST_MOST = 1000  # request ids in one report (a few tens of kB)
ANONYMOUS = "anonymous"
# Headroom for the fields of a message that are not per-point arrays (maps, strings).
SMALL_BYTES = 256 * 1024


def payload_limits(config: Config) -> dict[str, int]:
    """Message type -> the largest payload a real one can be, in bytes.

    A frame holds the configured camera's pixels (uint16 depth, RGB). A merged cloud is
    at most every pixel of `admission.max_samples` frames (it concatenates the kept
    samples); clusters, profiles and targets have at most one row per cloud point, a
    plan's targets and trajectory samples too, a coverage map's patches and gaps too. A
    shot holds a frame's pixels. Everything else (requests, results, statuses, joint
    states) is small."""
    cam = config.camera
    pixels = cam.width * cam.height
    points = config.admission.max_samples * pixels
    per_point = {
        "PointCloud": 12 + 12 + 3,  # float32 xyz, normals, uint8 colours
        "Clusters": 12 + 12 + 4,  # points, normals, labels (per-cluster rows are fewer)
        "Profiles": 24 + 24 + 4,
        "InspectionTargets": 56 + 56 + 24 + 24 + 4,
        "MotionPlan": 56 + 1 + 8 + 8 + 4 + 8 + 64 + 56 + 8,  # targets (reason text) + samples
        # patches (points, normals, counts) and at most as many gaps (centroid, extent,
        # area, patches)
        "CoverageMap": 24 + 24 + 4 + 24 + 24 + 8 + 4,
    }
    limits = {name: SMALL_BYTES for name in m.REGISTRY}
    limits["RgbdFrame"] = pixels * (2 + 3) + SMALL_BYTES
    limits["Shot"] = pixels * (2 + 3) + SMALL_BYTES  # a frame's images and its metadata
    limits.update({name: points * size + SMALL_BYTES for name, size in per_point.items()})
    return limits


def too_large_reason(key: str, size: int, limit: int) -> str:
    return (f"payload of {size} bytes on {key} is larger than any real one can be "
            f"({limit} bytes); not decoded")


def request_id_of(request: m.Message) -> str:
    """Every command carries a request id; other messages have none."""
    return str(getattr(request, "request_id", ""))


def attachment(sender: str, request_id: str) -> bytes:
    return typing.cast(bytes, msgpack.packb({"from": sender, "id": request_id}))


@dataclass(frozen=True)
class Received:
    """Who sent a sample, the request id it names (read without decoding it), and when."""

    sender: str
    request_id: str
    arrived: float  # time.monotonic()

    @classmethod
    def of(cls, att: Any) -> Received:
        sender, request_id = ANONYMOUS, ""
        if att is not None:
            try:
                meta = msgpack.unpackb(att.to_bytes())
                sender = str(meta.get("from") or ANONYMOUS)
                request_id = str(meta.get("id") or "")
            except (ValueError, TypeError, AttributeError, msgpack.ExtraData):
                pass  # another tool's attachment: an anonymous sender
        return cls(sender, request_id, time.monotonic())


class FairQueue:
    """Items by sender; the next item is the oldest of the sender served least recently
    (one never served first). A sender that was just served goes behind every other
    waiting sender, even one whose request came later."""

    KEEP_SENDERS = 1024  # senders whose last turn is remembered

    def __init__(self) -> None:
        self._by: dict[str, collections.deque[Any]] = {}
        self._served: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._n = 0
        self._seq = 0

    def __len__(self) -> int:
        return self._n

    def count(self, sender: str) -> int:
        return len(self._by.get(sender, ()))

    def push(self, sender: str, item: Any) -> None:
        self._seq += 1
        self._by.setdefault(sender, collections.deque()).append((self._seq, item))
        self._n += 1

    def popleft(self) -> Any:
        sender = min(self._by, key=lambda s: (self._served.get(s, -1), self._by[s][0][0]))
        items = self._by[sender]
        _, item = items.popleft()
        if not items:
            del self._by[sender]
        self._n -= 1
        self._seq += 1
        self._served[sender] = self._seq
        self._served.move_to_end(sender)
        while len(self._served) > self.KEEP_SENDERS:
            self._served.popitem(last=False)
        return item


@dataclass
class _Waiting:
    request: m.Message
    identity: str
    received: Received
    query: Any  # the Zenoh query to answer, for a queryable


class Admission:
    """The bounded, fair queue of one command key and the thread that serves it."""

    def __init__(self, bus: Any, key: str, handler: Callable[[Any], None] | None, *,
                 identity: Callable[[Any], str] | None = None,
                 urgent: Callable[[Any], bool] | None = None, per_sender: int | None = None):
        self._bus, self.key, self._handler = bus, key, handler
        self._identity = identity or request_id_of
        self._urgent = urgent
        limits = bus.config.admission
        self.queue = limits.queue
        self.per_sender = limits.per_sender if per_sender is None else per_sender
        self.default_deadline_s = bus.config.session.step_timeout_s
        self.counts: collections.Counter[str] = collections.Counter()
        self.served = 0
        # the sender of the request being served: its handler runs on this one thread
        self.serving: Received | None = None
        self._waiting = FairQueue()
        self._ids: set[str] = set()  # waiting or in hand
        self._cond = threading.Condition()
        self._closed = False
        self._endpoint: Any = None
        self._reported_at = 0.0
        self._reported: collections.Counter[str] = collections.Counter()
        # per (sender, why): when its last refusal was answered alone, and the ids
        # refused since, waiting for one report
        self._answered_alone: collections.OrderedDict[tuple[str, str], float] = (
            collections.OrderedDict())
        self._bursts: dict[tuple[str, str], tuple[list[str], str]] = {}
        self._thread = threading.Thread(target=self._serve, name=f"admit:{key}", daemon=True)
        self._thread.start()

    def attach(self, endpoint: Any) -> None:
        """The subscription or queryable that feeds `admit`."""
        self._endpoint = endpoint

    @property
    def refused(self) -> int:
        return sum(self.counts.values())

    @property
    def waiting(self) -> int:
        with self._cond:
            return len(self._waiting)

    def admit(self, request: m.Message, received: Received, query: Any = None) -> None:
        """Queue `request`, or refuse it at once with its answer."""
        if self._urgent is not None and self._urgent(request):
            self._run(_Waiting(request, "", received, query))
            return
        identity = self._identity(request)
        with self._cond:
            sender_waiting = self._waiting.count(received.sender)
            if identity in self._ids:
                why, reason = "duplicate", (f"{request_id_of(request)!r} is already waiting "
                                            "or under way")
            elif len(self._waiting) >= self.queue:
                why, reason = "busy", (f"{len(self._waiting)} requests wait on {self.key} "
                                       f"(admission.queue {self.queue}); ask again later")
            elif sender_waiting >= self.per_sender:
                why, reason = "busy", (f"{sender_waiting} requests of {received.sender} wait on "
                                       f"{self.key} (at most {self.per_sender} per sender); "
                                       "ask again later")
            else:
                self._ids.add(identity)
                self._waiting.push(received.sender, _Waiting(request, identity, received, query))
                self._cond.notify()
                return
        self.refuse(request_id_of(request), why, reason, query, received.sender)

    def refuse(self, request_id: str, why: str, reason: str, query: Any = None,
               sender: str = "") -> None:
        """Answer a request that is not served, and count it: a query by its error reply,
        else by an error report (of its own, or of the `sender`'s burst)."""
        if query is not None:
            from common.bus import refuse
            refuse(self._bus, query, self.key, request_id, why, reason)
        elif not sender or not self._into_burst(sender, why, request_id, reason):
            self._bus.report_error(self.key, f"refused ({why}): {reason}", request_id,
                                   refused=why)
        self.count(why)

    def _into_burst(self, sender: str, why: str, request_id: str, reason: str) -> bool:
        """False: answer the request alone now; True: it joined (or began) its sender's
        burst, answered when the burst ends."""
        what = (sender, why)
        full = None
        with self._cond:
            burst = self._bursts.get(what)
            if burst is not None:
                burst[0].append(request_id)
                if len(burst[0]) >= BURST_MOST:
                    full = self._bursts.pop(what)
            elif time.monotonic() - self._answered_alone.get(what, -BURST_S) >= BURST_S:
                self._answered_alone[what] = time.monotonic()
                self._answered_alone.move_to_end(what)
                while len(self._answered_alone) > FairQueue.KEEP_SENDERS:
                    self._answered_alone.popitem(last=False)
                return False
            else:
                self._bursts[what] = ([request_id], reason)
                timer = threading.Timer(BURST_S, self._end_burst, (what,))
                timer.daemon = True
                timer.start()
        if full is not None:
            self._report_burst(what, *full)
        return True

    def _end_burst(self, what: tuple[str, str]) -> None:
        with self._cond:
            burst = self._bursts.pop(what, None)
            self._answered_alone[what] = time.monotonic()
        if burst is not None:
            self._report_burst(what, *burst)

    def _report_burst(self, what: tuple[str, str], ids: list[str], reason: str) -> None:
        sender, why = what
        self._bus.report_error(
            self.key, f"refused ({why}): {reason}; {len(ids)} requests of {sender} refused "
            f"alike within {BURST_S * 1e3:.0f} ms", ids[0], refused=why, also=ids[1:])

    def count(self, why: str) -> None:
        with self._cond:
            self.counts[why] += 1
            now = time.monotonic()
            if now - self._reported_at < REPORT_S:
                return
            self._reported_at = now
            new = self.counts - self._reported
            self._reported = collections.Counter(self.counts)
            waiting, served = len(self._waiting), self.served
        log.warning("%s: refused %d since the last report (%s); %d refused in all (%s); "
                    "served %d, %d waiting", self.key, sum(new.values()), _text(new),
                    self.refused, _text(self.counts), served, waiting)

    def deadline_of(self, item: _Waiting) -> float:
        return item.received.arrived + (getattr(item.request, "deadline_s", 0.0)
                                        or self.default_deadline_s)

    def _serve(self) -> None:
        while True:
            with self._cond:
                while not self._waiting and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                item = self._waiting.popleft()
            try:
                late = time.monotonic() - self.deadline_of(item)
                if late > 0:
                    self.refuse(item.request.request_id, "expired",
                                f"its deadline passed {late:.1f} s before its turn", item.query,
                                item.received.sender)
                else:
                    self._run(item)
            finally:
                with self._cond:
                    self._ids.discard(item.identity)

    def _run(self, item: _Waiting) -> None:
        self.serving = item.received
        try:
            if item.query is not None:
                self._endpoint.answer(item.query, item.request)
            else:
                self._bus._call(self._handler, self.key, item.request)
        finally:
            self.serving = None
        with self._cond:
            self.served += 1

    def undeclare(self) -> None:
        if self._endpoint is not None:
            self._endpoint.undeclare()
        for what in list(self._bursts):
            self._end_burst(what)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(2.0)


def _text(counts: collections.Counter[str]) -> str:
    return ", ".join(f"{why} {counts[why]}" for why in m.ErrorReport.REFUSALS
                     if counts[why]) or "none"
