"""The thin loop every service runs: config, logging, bus, start, wait for a stop signal;
and the request log that lets a service answer a repeated request without acting twice."""

from __future__ import annotations

import argparse
import collections
import ctypes
import ctypes.util
import functools
import logging
import signal
import threading
import typing
from collections.abc import Callable
from typing import Any, Protocol

from common import messages as m
from common.bus import Bus, BusError, wait_for_stop
from common.cli import command
from common.config import Config, ConfigError, add_config_args, config_from_args
from common.log import setup_logging
from common.robot import select_model


class Service(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...


ServiceFactory = Callable[[Bus, Config, argparse.Namespace], Service]


def _malloc_trim() -> Callable[[], object] | None:
    try:
        return typing.cast(Callable[[], object], functools.partial(
            ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim, 0))
    except (OSError, AttributeError):  # not glibc: its allocator may return memory itself
        return None


_TRIM = _malloc_trim()


def release_freed_memory() -> None:
    """Give the heap's freed pages back to the system after a large transient working set
    (a cloud's normals, a capture's frames). glibc keeps them otherwise, so a service's
    resident memory would stay at the largest job it ever did, once per thread arena."""
    if _TRIM is not None:
        _TRIM()


def stop_on_signals(log: logging.Logger) -> threading.Event:
    """An event that SIGTERM and SIGINT set, each logged."""
    stop = threading.Event()

    def _on_signal(signum: int, _frame: Any) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    return stop


def service_main(name: str, factory: ServiceFactory, argv: list[str] | None = None,
                 add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                 description: str = "") -> int:
    @command(f"surfpath {name}")
    def run(argv: list[str] | None) -> int:
        parser = argparse.ArgumentParser(prog=f"surfpath {name}", description=description)
        add_config_args(parser)
        if add_arguments:
            add_arguments(parser)
        args = parser.parse_args(argv)
        log = setup_logging(name)
        config = config_from_args(args)
        # one arm and camera mount per process: camera, motion, viewer
        select_model(config.robot.model, config.robot.camera_mount)
        stop = stop_on_signals(log)
        try:
            bus = Bus(config, name)
        except BusError as exc:
            log.error("%s", exc)
            return 1
        try:
            try:
                service = factory(bus, config, args)
            except (ConfigError, ValueError, FileNotFoundError) as exc:
                log.error("cannot start: %s", exc)
                return 2
            service.start()
            bus.announce()
            log.info("ready")
            wait_for_stop(stop)
            service.stop()
        finally:
            bus.close()
            logging.shutdown()
        return 0

    return run(argv)


class RequestLog:
    """The answers a service sent, by request id (the newest `keep`). A request that comes
    again, because its sender lost the answer to a router restart, gets the same answer
    again, or, while the first is still being worked on, is refused as a duplicate
    (`refuse(request_id, "duplicate", reason)`): it is never acted on twice."""

    def __init__(self, name: str, publish: Callable[[Any], None], keep: int,
                 refuse: Callable[[str, str, str], None] | None = None):
        self._log = logging.getLogger(name)
        self._publish, self._keep = publish, keep
        self._refuse = refuse
        self._answers: collections.OrderedDict[str, m.Message | None] = \
            collections.OrderedDict()
        self._lock = threading.Lock()

    def repeated(self, request_id: str, key: str | None = None) -> bool:
        """True (having answered again) for a request seen before; else notes it as under
        way and returns False: the caller acts on it, then calls `answer` or `forget`.
        `key` (default the request id) is what makes two requests the same, where one id
        names several (the targets service: a capture's profiles and its survey's views)."""
        key = request_id if key is None else key
        with self._lock:
            if key not in self._answers:
                self._answers[key] = None
                while len(self._answers) > self._keep:
                    self._answers.popitem(last=False)
                return False
            answer = self._answers[key]
        if answer is None:
            self._log.info("%s again: still under way, not started twice", request_id)
            if self._refuse is not None:
                self._refuse(request_id, "duplicate", "still under way; its answer follows")
        else:
            self._log.info("%s again: sending its answer again", request_id)
            self._publish(answer)
        return True

    def answer(self, request_id: str, answer: m.Message, key: str | None = None) -> None:
        """Publish `answer` and keep it for a repeat of the request."""
        key = request_id if key is None else key
        with self._lock:
            if key in self._answers:
                self._answers[key] = answer
        self._publish(answer)

    def forget(self, request_id: str, key: str | None = None) -> None:
        """The request failed (and was reported): a repeat of it is acted on anew."""
        with self._lock:
            self._answers.pop(request_id if key is None else key, None)
