"""The thin loop every service runs: config, logging, bus, start, wait for a stop signal."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from typing import Any, Callable, Protocol

from common.bus import Bus, BusError, wait_for_stop
from common.config import Config, ConfigError, add_config_args, config_from_args
from common.log import setup_logging


class Service(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...


ServiceFactory = Callable[[Bus, Config, argparse.Namespace], Service]


def service_main(name: str, factory: ServiceFactory, argv: list[str] | None = None,
                 add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                 description: str = "") -> int:
    parser = argparse.ArgumentParser(prog=f"surfpath {name}", description=description)
    add_config_args(parser)
    if add_arguments:
        add_arguments(parser)
    args = parser.parse_args(argv)
    log = setup_logging(name)
    try:
        config = config_from_args(args)
    except ConfigError as exc:
        print(f"surfpath {name}: configuration error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum: int, _frame: Any) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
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
