"""The `surfpath` command: one subcommand per user task, each implemented by its service.

Subcommands are imported only when run, so `surfpath status` does not load open3d.
"""

from __future__ import annotations

import functools
import importlib
import sys
import typing
from collections.abc import Callable, Iterable
from pathlib import Path


class UsageError(Exception):
    """Bad input to a command: printed as `<prog>: <message>`, exit code 2."""


def command(prog: str, errors: Iterable[type[BaseException]] = ()
            ) -> Callable[[Callable[[list[str] | None], int]], Callable[[list[str] | None], int]]:
    """Wrap a command's main(argv) so that a UsageError, a ConfigError or one of `errors`
    becomes one line naming what is wrong and exit code 2, never a traceback."""
    from common.config import ConfigError

    caught: tuple[type[BaseException], ...] = (UsageError, ConfigError, *errors)

    def wrap(main: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                return main(argv)
            except caught as exc:
                what = "configuration error: " if isinstance(exc, ConfigError) else ""
                print(f"{prog}: {what}{exc}", file=sys.stderr)
                return 2
        return run
    return wrap


def existing_file(path: Path) -> Path:
    if not path.is_file():
        raise UsageError(f"{path} does not exist")
    return path


def known_start_pose(start_poses: Iterable[str], name: str) -> str:
    known = sorted(start_poses)
    if name not in known:
        raise UsageError(f"unknown start pose {name!r} (known: {', '.join(known)})")
    return name

# name -> (module:function taking argv and returning an exit code, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("services.session.demo:main", "full simulated inspection of the default scene"),
    "up": ("services.session.up:main", "start every service from compose.yaml"),
    "status": ("services.session.up:status_main", "list the services alive on the bus"),
    "inspect": ("services.session.client:main", "run an inspection session on running services"),
    "run": ("common.cli:run_service", "run one service in the foreground: surfpath run NAME"),
    "camera": ("services.camera.cli:main", "camera tools: render, list"),
    "calibrate": ("services.calibration.cli:main",
                  "hand-eye: measure the camera mount from views of a board"),
    "ik": ("services.motion.cli:ik_main", "check poses with inverse kinematics"),
    "path": ("services.targets.cli:main", "saved paths: show, import, export, offset"),
    "replay": ("services.recorder.replay:main", "republish an MCAP recording onto the bus"),
    "regress": ("services.recorder.regress:main",
                "replay a recording through the services and compare with what it recorded"),
    "export": ("services.recorder.export:main", "an MCAP copy: JSON channels or a Foxglove scene"),
    "view": ("services.viewer.service:view_main",
             "a file or the bus in Rerun; the bus in Foxglove"),
    "eval": ("services.evaluation.cli:main", "score planned paths against ground truth"),
    "bench": ("benchmarks.run_all:main", "run every benchmark and print the figures"),
    "config": ("common.cli:config_main", "show or check the configuration"),
}

SERVICES = ("router", "camera", "sampler", "profiler", "targets", "motion", "recorder",
            "viewer", "session")


def _load(target: str) -> Callable[[list[str]], int]:
    module, func = target.split(":")
    return typing.cast(Callable[[list[str]], int], getattr(importlib.import_module(module), func))


def run_service(argv: list[str]) -> int:
    if not argv or argv[0] not in SERVICES:
        print(f"usage: surfpath run {{{','.join(SERVICES)}}} [options]", file=sys.stderr)
        return 2
    return _load(f"services.{argv[0]}.service:main")(argv[1:])


@command("surfpath config")
def config_main(argv: list[str] | None) -> int:
    import argparse
    import json

    from common.config import add_config_args, config_from_args, to_dict

    parser = argparse.ArgumentParser(prog="surfpath config")
    parser.add_argument("action", choices=("show", "check"))
    add_config_args(parser)
    args = parser.parse_args(argv)
    config = config_from_args(args)
    if args.action == "show":
        print(json.dumps(to_dict(config), indent=2))
    else:
        print("configuration ok")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: surfpath COMMAND [ARGS]\n\ncommands:")
        for name, (_, doc) in COMMANDS.items():
            print(f"  {name:<9} {doc}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"surfpath: unknown command {name!r} (see surfpath --help)", file=sys.stderr)
        return 2
    return int(_load(COMMANDS[name][0])(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
