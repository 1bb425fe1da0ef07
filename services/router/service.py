"""A Zenoh router session on `bus.router_listen`, so no separate broker is installed."""

from __future__ import annotations

import argparse

from common.bus import run_router
from common.cli import command
from common.config import add_config_args, config_from_args
from common.log import setup_logging
from common.service import stop_on_signals


@command("surfpath router")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="surfpath run router", description=__doc__)
    add_config_args(parser)
    args = parser.parse_args(argv)
    log = setup_logging("router")
    config = config_from_args(args)
    run_router(config, stop_on_signals(log))
    return 0
