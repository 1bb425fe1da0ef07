"""The Zenoh bus: sessions from configuration, typed publish / subscribe / query.

Every service opens one `Bus`. By default it is a Zenoh peer listening on an ephemeral
127.0.0.1 port and connecting to the bus router at tcp/127.0.0.1:7447, where any outside
Zenoh tool can join too; multicast scouting is off. Zenoh callbacks never do work: they
hand samples to a queue that a worker thread drains, so a slow handler cannot stall the
session. Stream subscriptions use a bounded queue that drops the oldest sample and
counts the drops; other subscriptions never drop; the service's command keys go through
admission (`Bus.commands`, common/admission.py), which refuses what it cannot take, with
an answer. A payload that does not decode, or is larger than any real message on its
key can be (`admission.payload_limit`, checked before decoding), is reported on the
error key (service, key, reason) and the subscriber keeps running. Every put and query
names its sender and request id in the Zenoh attachment, for admission's fairness and
for refusing an oversized payload by name without decoding it.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from common import admission as adm
from common import messages as m
from common.config import Config
from common.keys import Keys
from common.zenoh_config import zenoh_config

log = logging.getLogger(__name__)

M = TypeVar("M", bound=m.Message)


class BusError(RuntimeError):
    """A query that got no answer, or an answer that is an error."""


class NoReply(BusError):
    """A query that got no reply at all: nobody answered, or the link went down."""


@dataclass
class QueueStats:
    received: int = 0
    dropped: int = 0
    rejected: int = 0


class _Worker:
    """A queue drained by one thread; bounded queues drop their oldest item; a fair one
    takes its items round-robin between senders."""

    def __init__(self, name: str, handle: Callable[[Any], None], maxlen: int | None,
                 fair: bool = False):
        self.stats = QueueStats()
        self._items: collections.deque[Any] | adm.FairQueue = (
            adm.FairQueue() if fair else collections.deque())
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._handle = handle
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def push(self, item: Any, sender: str = "") -> None:
        with self._cond:
            if self._maxlen is not None and len(self._items) >= self._maxlen:
                self._items.popleft()
                self.stats.dropped += 1
            if isinstance(self._items, adm.FairQueue):
                self._items.push(sender, item)
            else:
                self._items.append(item)
            self.stats.received += 1
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._closed:
                    self._cond.wait()
                if self._closed and not self._items:
                    return
                item = self._items.popleft()
            self._handle(item)

    def close(self, timeout: float = 2.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)


class Publisher:
    def __init__(self, bus: Bus, key: str, cls: type[m.Message], stream: bool):
        self.key, self.cls = key, cls
        self._sender = bus.sender
        self._pub = bus.session.declare_publisher(
            key,
            congestion_control=(zenoh.CongestionControl.DROP if stream
                                else zenoh.CongestionControl.BLOCK),
            priority=zenoh.Priority.DATA if stream else zenoh.Priority.DATA_HIGH,
            reliability=zenoh.Reliability.BEST_EFFORT if stream else zenoh.Reliability.RELIABLE,
        )

    def put(self, msg: m.Message) -> None:
        if not isinstance(msg, self.cls):
            raise TypeError(f"{self.key} carries {self.cls.TYPE}, not {type(msg).__name__}")
        self._pub.put(msg.encode(), attachment=adm.attachment(
            self._sender, getattr(msg, "request_id", "")))

    def put_encoded(self, payload: bytes) -> None:
        self._pub.put(payload, attachment=adm.attachment(self._sender, ""))

    @property
    def has_subscribers(self) -> bool:
        # zenoh's stub says bool; it returns a MatchingStatus
        return bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]

    def undeclare(self) -> None:
        self._pub.undeclare()


@dataclass(frozen=True)
class SampleInfo:
    """What a raw handler gets of a Zenoh sample besides key and payload. Holding the
    sample instead held Zenoh's receive buffers: 20 000 queued commands took 39 MB, their
    bytes 12 MB."""

    timestamp: Any  # zenoh.Timestamp or None


class Subscription:
    """`handler(msg)`, or `handler(msg, received)` with `admit` (admission's intake, fair
    between senders), or `handler((key, payload, SampleInfo))` when `raw`. A payload larger
    than its key's limit is refused before decoding: `refuse(request_id, why, reason)`
    (default: an error report) answers it. `accept(received)` False skips a sample
    unread (by the sender and request id its attachment names), and so does a key within
    `exclude` (a key expression)."""

    def __init__(self, bus: Bus, key: str, cls: type[m.Message] | None,
                 handler: Callable[..., None], stream: bool, queue_size: int,
                 raw: bool = False, admit: bool = False,
                 refuse: Callable[[str, str, str], None] | None = None,
                 accept: Callable[[adm.Received], bool] | None = None,
                 exclude: str | None = None):
        self.key = key
        self._bus, self._cls, self._handler, self._raw = bus, cls, handler, raw
        self._admit, self._accept = admit, accept
        self._exclude = zenoh.KeyExpr(exclude) if exclude is not None else None
        self._refuse = refuse or (lambda rid, why, reason: bus.report_error(
            key, reason, rid, refused=why))
        self._worker = _Worker(f"sub:{key}", self._process,
                               maxlen=queue_size if stream else None, fair=admit)
        self._sub = bus.session.declare_subscriber(key, self._on_sample)

    @property
    def stats(self) -> QueueStats:
        return self._worker.stats

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._exclude is not None and self._exclude.intersects(sample.key_expr):
            return
        key = str(sample.key_expr)
        received = adm.Received.of(sample.attachment)
        if self._accept is not None and not self._accept(received):
            return
        size, limit = len(sample.payload), self._bus.payload_limit(key)
        if limit is not None and size > limit:  # never copied out of Zenoh, never decoded
            self._worker.push((key, None, (size, limit), received), received.sender)
        else:  # never the sample itself: while it waits, it holds Zenoh's receive buffer
            self._worker.push((key, sample.payload.to_bytes(),
                               SampleInfo(sample.timestamp) if self._raw else None, received),
                              received.sender)

    def _process(self, item: tuple[str, bytes | None, Any, adm.Received]) -> None:
        key, payload, sample, received = item
        if payload is None:
            self._worker.stats.rejected += 1
            size, limit = sample
            self._refuse(received.request_id, "too_large", adm.too_large_reason(
                key, size, limit))
            return
        if self._raw:
            self._bus._call(self._handler, key, (key, payload, sample))
            return
        try:
            msg = self._cls.decode(payload) if self._cls else m.decode_any(payload)
        except m.MessageError as exc:
            self._worker.stats.rejected += 1
            self._bus.report_error(key, f"rejected payload: {exc}", received.request_id)
            return
        if self._admit:
            self._bus._call(self._handler, key, msg, received)
        else:
            self._bus._call(self._handler, key, msg)

    def undeclare(self) -> None:
        self._sub.undeclare()
        self._worker.close()


class Queryable:
    """Queries answered by `handler(request)` one at a time. With `admission`, requests
    go through it (`admission.admit(request, received, query)`) and a refusal is the
    query's error reply; a payload larger than the key's limit is refused undecoded."""

    def __init__(self, bus: Bus, key: str, cls: type[m.Message],
                 handler: Callable[[Any], Iterable[m.Message]],
                 admission: adm.Admission | None = None):
        self.key = key
        self._bus, self._cls, self._handler = bus, cls, handler
        self.admission = admission
        self._worker = _Worker(f"query:{key}", self._process, maxlen=None,
                               fair=admission is not None)
        self._q = bus.session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        received = adm.Received.of(query.attachment)
        self._worker.push((query, received), received.sender)

    def _process(self, item: tuple[zenoh.Query, adm.Received]) -> None:
        query, received = item
        key = str(query.key_expr)
        size = len(query.payload) if query.payload is not None else 0
        limit = self._bus.payload_limit(key)
        if limit is not None and size > limit:
            refuse(self._bus, query, key, received.request_id, "too_large",
                   adm.too_large_reason(key, size, limit))
            if self.admission is not None:
                self.admission.count("too_large")
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = self._cls.decode(payload)
        except m.MessageError as exc:
            self._bus.report_error(key, f"rejected query: {exc}", received.request_id)
            query.reply_err(str(exc).encode())
            query.drop()
            return
        if self.admission is not None:
            self.admission.admit(request, received, query)
        else:
            self.answer(query, request)

    def answer(self, query: zenoh.Query, request: m.Message) -> None:
        key = str(query.key_expr)
        try:
            for reply in self._handler(request):
                query.reply(key, reply.encode())
        except Exception as exc:  # the service reports and keeps serving
            log.exception("query handler on %s failed", key)
            self._bus.report_error(key, f"query failed: {exc}", getattr(request, "request_id", ""))
            query.reply_err(f"{type(exc).__name__}: {exc}".encode())
        finally:
            query.drop()

    def undeclare(self) -> None:
        self._q.undeclare()
        self._worker.close()


def refuse(bus: Bus, query: zenoh.Query, key: str, request_id: str, why: str,
           reason: str) -> None:
    """Answer a query that is not served: its error reply names why (`Refused` for the
    querier), and an error report names the request."""
    bus.report_error(key, reason, request_id, refused=why)
    query.reply_err(f"{adm.REFUSED_MARK}{why}: {reason}".encode())
    query.drop()


class Refused(BusError):
    """A query the service did not serve (not acted on): `why` is busy, duplicate,
    expired or too_large. Asking again later is safe."""

    def __init__(self, key: str, why: str, reason: str):
        self.why, self.reason = why, reason
        super().__init__(f"{key}: refused ({why}): {reason}")


class Bus:
    """One service's Zenoh session, its liveliness token and its typed endpoints."""

    def __init__(self, config: Config, service: str):
        self.config = config
        self.service = service
        self.keys = Keys(config.bus.prefix)
        try:
            self.session = zenoh.open(zenoh_config(config.bus))
        except zenoh.ZError as exc:
            bus = config.bus
            raise BusError(f"{service}: cannot open the bus ({bus.mode}, connect "
                           f"{', '.join(bus.connect) or '-'}; is the router running?): "
                           f"{str(exc).split(' at /')[0]}") from None
        self._closables: list[Any] = []
        self._closed = False
        self.instance = new_instance_id()
        self.sender = f"{service}/{self.instance}"
        self._limits = adm.payload_limits(config)
        self._error_pub = Publisher(self, self.keys.error, m.ErrorReport, stream=False)
        self._token: Any = None
        self.errors_reported = 0
        self._alive: dict[str, set[str]] | None = None  # service -> its live instances
        self._first_seen: dict[tuple[str, str], float] = {}  # (service, instance) -> when
        self._alive_lock = threading.Lock()
        self._alive_sub: Any = None

    def announce(self) -> None:
        """Declare this service alive (its liveliness token); call once it is ready."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(
                self.keys.alive(self.service, self.instance))

    def publisher(self, key: str, cls: type[m.Message], stream: bool = False) -> Publisher:
        pub = Publisher(self, key, cls, stream)
        self._closables.append(pub)
        return pub

    def subscribe(self, key: str, cls: type[M] | None, handler: Callable[[M], None],
                  stream: bool = False, queue_size: int = 4,
                  accept: Callable[[adm.Received], bool] | None = None) -> Subscription:
        """`handler(msg)` runs on the subscription's own thread. cls=None: any type.
        `accept(received)` False: the sample is skipped before it is copied or decoded."""
        sub = Subscription(self, key, cls, handler, stream, queue_size, accept=accept)
        self._closables.append(sub)
        return sub

    def subscribe_raw(self, key: str, handler: Callable[[tuple[str, bytes, Any]], None],
                      stream: bool = False, queue_size: int = 64,
                      accept: Callable[[adm.Received], bool] | None = None,
                      exclude: str | None = None) -> Subscription:
        """`handler((key, payload, SampleInfo))` for services that store bytes (the recorder);
        a sample `accept` turns down, or on a key within the key expression `exclude`, is
        not even copied out of Zenoh."""
        sub = Subscription(self, key, None, handler, stream, queue_size, raw=True,
                           accept=accept, exclude=exclude)
        self._closables.append(sub)
        return sub

    def commands(self, key: str, cls: type[M], handler: Callable[[M], None], *,
                 identity: Callable[[M], str] | None = None,
                 urgent: Callable[[M], bool] | None = None,
                 per_sender: int | None = None) -> adm.Admission:
        """A command key: `handler(request)` runs for the requests admission takes, one at
        a time on its own thread; the others are refused with an error report naming
        them (common/admission.py). `urgent` requests (a stop) skip the queue;
        `per_sender` replaces admission.per_sender."""
        admission = adm.Admission(self, key, handler, identity=identity, urgent=urgent,
                                  per_sender=per_sender)
        admission.attach(Subscription(self, key, cls, admission.admit, stream=False,
                                      queue_size=0, admit=True, refuse=admission.refuse))
        self._closables.append(admission)
        return admission

    def queryable(self, key: str, cls: type[M],
                  handler: Callable[[M], Iterable[m.Message]],
                  admission: bool = False) -> Queryable:
        """Queries answered by `handler`; with `admission`, a command query (the IK check)
        is admitted like `commands` and a refusal is its error reply."""
        gate = adm.Admission(self, key, None) if admission else None
        q = Queryable(self, key, cls, handler, gate)
        if gate is not None:
            gate.attach(q)
        self._closables.append(gate or q)
        return q

    def payload_limit(self, key: str) -> int | None:
        """The largest payload a real message on `key` can be (None: a key not ours)."""
        cls = self.keys.message_type(key)
        if cls is None and key.startswith(self.keys.prefix + "/camera/") and \
                key.endswith("/frames"):
            cls = m.CaptureRequest
        return self._limits.get(cls.TYPE) if cls is not None else None

    def query(self, key: str, request: m.Message, reply_cls: type[M],
              timeout: float = 10.0) -> list[M]:
        """Send a query and collect every reply; raises BusError on an error reply and
        NoReply on none."""
        started = time.monotonic()
        replies = self.session.get(key, payload=request.encode(), timeout=timeout,
                                   consolidation=zenoh.ConsolidationMode.NONE,
                                   target=zenoh.QueryTarget.ALL,
                                   attachment=adm.attachment(
                                       self.sender, getattr(request, "request_id", "")))
        out: list[M] = []
        for reply in replies:
            if reply.ok is None:
                err = reply.err
                text = (err.payload.to_bytes().decode(errors="replace") if err is not None
                        else "a reply with neither a value nor an error")
                if text.startswith(adm.REFUSED_MARK):
                    why, _, reason = text[len(adm.REFUSED_MARK):].partition(": ")
                    raise Refused(key, why, reason)
                raise BusError(f"{key}: {text}")
            try:
                out.append(reply_cls.decode(reply.ok.payload.to_bytes()))
            except m.MessageError as exc:
                raise BusError(f"{key}: undecodable reply: {exc}") from None
        if not out:
            raise NoReply(f"{key}: no reply after {time.monotonic() - started:.1f} s "
                          f"(of {timeout:.1f} s; is the service running?)")
        return out

    def report_error(self, key: str, reason: str, request_id: str = "",
                     refused: str = "", also: list[str] | None = None) -> None:
        """Publish an ErrorReport (for `request_id` and the requests `also` names); a
        refusal (`refused`: why) is counted and logged by admission in summary lines,
        not one log line each."""
        self.errors_reported += 1
        if not refused:
            log.warning("%s: %s", key, reason)
        try:
            self._error_pub.put(m.ErrorReport(service=self.service, key=key, reason=reason,
                                              request_id=request_id, refused=refused,
                                              request_ids=list(also or ())))
        except Exception:  # the report is also in the log; never let it take the service down
            log.exception("could not publish error report")

    def _call(self, handler: Callable[..., None], key: str, arg: Any, *more: Any) -> None:
        try:
            handler(arg, *more)
        except Exception as exc:
            log.exception("handler for %s failed", key)
            self.report_error(key, f"{type(exc).__name__}: {exc}",
                              getattr(arg, "request_id", "") if isinstance(arg, m.Message) else "")

    def track_alive(self) -> None:
        """Follow liveliness tokens as they come and go, so `alive_services` is instant."""
        if self._alive_sub is not None:
            return
        with self._alive_lock:
            alive: dict[str, set[str]] = {}
            self._alive = alive

        def on_token(sample: zenoh.Sample) -> None:
            service, instance = str(sample.key_expr).rsplit("/", 2)[-2:]
            with self._alive_lock:
                instances = alive.setdefault(service, set())
                if sample.kind == zenoh.SampleKind.DELETE:
                    instances.discard(instance)
                else:
                    instances.add(instance)
                    self._first_seen.setdefault((service, instance), time.monotonic())

        self._alive_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive(), on_token, history=True)

    def started_since(self, service: str, since: float) -> bool:
        """Whether a process of `service` first appeared after `since` (time.monotonic):
        a restart, even one no look at `alive_services` saw as a gap. The same process
        re-announcing (after a router restart) is not one."""
        if self._alive is None:
            raise BusError(f"{self.service}: started_since needs track_alive() first")
        with self._alive_lock:
            return any(name == service and seen > since
                       for (name, _), seen in self._first_seen.items())

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        if self._alive is not None:
            with self._alive_lock:
                return {name for name, instances in self._alive.items() if instances}
        names = set()
        for reply in self.session.liveliness().get(self.keys.alive(), timeout=timeout):
            if reply.ok is not None:
                names.add(str(reply.ok.key_expr).rsplit("/", 2)[-2])
        return names

    def wait_for_services(self, services: Iterable[str], timeout: float = 30.0) -> set[str]:
        """Wait until every named service holds its liveliness token; returns the missing."""
        wanted = set(services)
        deadline = time.monotonic() + timeout
        while True:
            missing = wanted - self.alive_services()
            if not missing or time.monotonic() > deadline:
                return missing
            time.sleep(0.1)

    def close(self, timeout: float = 2.0) -> None:
        """Undeclare everything and close the session; closing again does nothing."""
        if self._closed:
            return
        self._closed = True
        for item in reversed(self._closables):
            try:
                item.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._closables.clear()
        if self._alive_sub is not None:
            self._alive_sub.undeclare()
        close_session(self.session, self._token, self.service, timeout)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def new_instance_id() -> str:
    """Names one process's liveliness token: a restarted process gets a new one."""
    return f"{os.getpid()}-{uuid.uuid4().hex[:8]}"


def wait_for_stop(stop: threading.Event) -> None:
    """Block the main thread until `stop` is set, in short waits: Python runs a signal
    handler only between them, and a SIGTERM taken by one of Zenoh's threads does not
    wake a wait without a timeout."""
    while not stop.wait(0.2):
        pass


def close_session(session: zenoh.Session, token: Any, who: str, timeout: float) -> None:
    """Undeclare `token` and close `session`, waiting at most `timeout`: closing a Zenoh
    session while its peers leave too has hung for seconds, and a stop must stay prompt."""
    done = threading.Event()

    def _close() -> None:
        try:
            if token is not None:
                with contextlib.suppress(zenoh.ZError):  # undeclared already: close anyway
                    token.undeclare()
            session.close()
        finally:
            done.set()

    threading.Thread(target=_close, daemon=True).start()
    if not done.wait(timeout):
        log.warning("zenoh session of %s did not close within %.1f s", who, timeout)


def run_router(config: Config, stop: threading.Event) -> None:
    """Hold a Zenoh router session where the services meet, until `stop` is set."""
    session = zenoh.open(zenoh_config(config.bus, role="router"))
    token = session.liveliness().declare_token(
        Keys(config.bus.prefix).alive("router", new_instance_id()))
    log.info("bus router listening on %s", ", ".join(config.bus.router_listen))
    try:
        wait_for_stop(stop)
    finally:
        close_session(session, token, "router", 1.5)
