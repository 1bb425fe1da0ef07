"""The recorder service: the bus into `McapRecorder`, with flushing and error reports."""

from __future__ import annotations

import argparse
import ctypes
import logging
import threading
import time
from typing import Any

import zenoh

from common.bus import Bus, Subscription
from common.config import Config
from common.service import service_main
from services.recorder.writer import McapRecorder, Pending, RecorderError

log = logging.getLogger(__name__)

# Frames at 30 fps x 1.5 MB: a second of them may wait while a chunk is compressed.
FRAME_QUEUE = 30
# While the file cannot be written, try a new one at most this often.
RETRY_S = 2.0
# ... and report it again this often, for the clients that joined since the first report.
REMIND_S = 5.0
# Buffers from this size up are mapped apart from the heap, and unmapped when freed.
MMAP_THRESHOLD_BYTES = 128 * 1024
M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def give_back_freed_buffers() -> bool:
    """Keep freed frames from holding memory. glibc maps a large buffer apart from its
    heap and unmaps it when freed, but after the first such free it raises the size
    from which it does so (up to 32 MB): from then on the recorder's 1.2 MB frames and
    chunks came from the heap, which keeps what a burst of them took (a flood of
    requests grew the recorder by 100 MB for good). A fixed threshold keeps them mapped;
    False where the C library is not glibc."""
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False


def sample_time_ns(sample: Any) -> int | None:
    """The Zenoh timestamp of a sample in ns since the UNIX epoch, when it has one."""
    ts = getattr(sample, "timestamp", None)
    return ts.get_time_as_ntp64().as_nanos() if ts is not None else None


class RecorderService:
    """Subscribes to the recorded keys and writes each sample, reporting failures.

    While the disk fails (full, unwritable) every message but camera frames is held in
    memory, up to `recorder.backlog_mb`, and written first once a file can be written
    again; frames, and messages beyond the budget, are counted as lost."""

    def __init__(self, bus: Bus, config: Config, recorder: McapRecorder | None = None):
        self.bus = bus
        self.keys = bus.keys
        self.recorder = recorder or McapRecorder.from_config(config.recorder, bus.keys)
        self.patterns = [zenoh.KeyExpr(f"{self.keys.prefix}/{k}") for k in config.recorder.keys]
        self._frames = zenoh.KeyExpr(self.keys.camera_frame("*"))
        self._backlog_budget = int(config.recorder.backlog_mb * 1e6)
        self._subs: list[Subscription] = []
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._flush_loop, name="recorder-flush",
                                       daemon=True)
        self._reported: set[str] = set()
        self._backlog: list[Pending] = []
        self._backlog_bytes = 0
        self.lost = 0  # messages that never reached a file
        self._failing_since: float | None = None
        self._failure_reported = 0.0  # time.monotonic() of the last report of the episode
        self._closed = False  # after stop: a late message is counted lost, not a new file
        self._last_attempt = 0.0
        self._lock = threading.Lock()  # one writer at a time, so the backlog stays in order

    def start(self) -> None:
        for pattern in self.patterns:
            # Reliable and never dropping: commands and results must all be on file. The
            # frames have their own bounded queue: copied into this one too, they piled
            # up unbounded (1.2 MB each at 30 fps) whenever the writer fell behind.
            self._subs.append(self.bus.subscribe_raw(str(pattern), self._record,
                                                     exclude=str(self._frames)))
        if any(p.intersects(self._frames) for p in self.patterns):
            self._subs.append(self.bus.subscribe_raw(str(self._frames), self._on_frame,
                                                     stream=True, queue_size=FRAME_QUEUE))
        self._timer.start()

    def stop(self) -> None:
        self._stop.set()
        self._timer.join(2.0)
        for sub in self._subs:
            sub.undeclare()
        with self._lock:
            self._closed = True
            try:
                self._write_all([])
                self.recorder.close()
            except RecorderError as exc:
                self._hold(exc.unwritten)
                self.lost += len(self._backlog)
                self.bus.report_error(self.keys.everything, f"{exc}; {len(self._backlog)} "
                                      f"messages not recorded")
        log.info("recorded %d messages in %d file(s); %d frames dropped from the queue, "
                 "%d lost to write errors", self.recorder.stats.messages,
                 len(self.recorder.stats.files), self.frames_dropped, self.lost)

    @property
    def frames_dropped(self) -> int:
        return sum(s.stats.dropped for s in self._subs)

    def _on_frame(self, item: tuple[str, bytes, Any]) -> None:
        if any(p.intersects(item[0]) for p in self.patterns):
            self._record(item)

    def _record(self, item: tuple[str, bytes, Any]) -> None:
        key, payload, sample = item
        message = (key, payload, sample_time_ns(sample), time.time_ns())
        with self._lock:
            if self._closed:
                self.lost += 1
                return
            if (self._failing_since is not None
                    and time.monotonic() - self._last_attempt < RETRY_S):
                self._hold([message])
                return
            skipped = self._attempt([message])
        for key in skipped:
            if key not in self._reported:
                self._reported.add(key)
                self.bus.report_error(key, "no message type for this key: not recorded")

    def _attempt(self, messages: list[Pending]) -> list[str]:
        """Write the backlog and `messages` (lock held); returns the keys with no type."""
        try:
            skipped = self._write_all(messages)
            if self._failing_since is not None:  # recovered only once it is on disk
                self.recorder.flush_if_due(force=True)
        except RecorderError as exc:
            self._failed(exc)
            return []
        if self._failing_since is not None:
            log.info("recording again after %.1f s of write errors; wrote the messages "
                     "held meanwhile", time.monotonic() - self._failing_since)
            self._failing_since = None
        return skipped

    def _write_all(self, messages: list[Pending]) -> list[str]:
        """Write the backlog, then `messages`; returns the keys with no message type. On a
        failure the backlog is everything not on disk, in order, and the error is raised."""
        pending, self._backlog, self._backlog_bytes = self._backlog + messages, [], 0
        skipped = []
        for i, (key, payload, stamp, received) in enumerate(pending):
            try:
                if not self.recorder.write(key, payload, stamp, received):
                    skipped.append(key)
            except RecorderError as exc:
                exc.unwritten += pending[i + 1:]
                raise
        return skipped

    def _hold(self, messages: list[Pending]) -> None:
        for message in messages:
            size = len(message[1])
            if (self._frames.intersects(message[0])
                    or self._backlog_bytes + size > self._backlog_budget):
                self.lost += 1
            else:
                self._backlog.append(message)
                self._backlog_bytes += size

    def _failed(self, exc: RecorderError) -> None:
        """Called with the lock held."""
        self._hold(exc.unwritten)
        now = time.monotonic()
        first = self._failing_since is None
        if first:
            self._failing_since = now
        self._last_attempt = now
        # one report per failing episode, not one per message, and again every REMIND_S
        if first or now - self._failure_reported >= REMIND_S:
            self._failure_reported = now
            since = "" if first else f" (failing for {now - self._failing_since:.0f} s)"
            self.bus.report_error(self.keys.everything, f"{exc}; holding messages in "
                                  f"memory (frames are dropped) until it can write again"
                                  f"{since}")

    def _flush_loop(self) -> None:
        interval = self.recorder.flush_interval_s / 2
        while not self._stop.wait(interval):
            with self._lock:
                if self._failing_since is not None:
                    if time.monotonic() - self._last_attempt >= RETRY_S and self._backlog:
                        self._attempt([])
                    continue
                try:
                    self.recorder.flush_if_due()
                except RecorderError as exc:
                    self._failed(exc)


def _factory(bus: Bus, config: Config, args: argparse.Namespace) -> RecorderService:
    if not give_back_freed_buffers():
        log.info("not glibc: the C library's own malloc settings hold")
    return RecorderService(bus, config)


def main(argv: list[str] | None = None) -> int:
    return service_main("recorder", _factory, argv, description=__doc__)
