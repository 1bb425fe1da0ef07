"""`surfpath run viewer` (the bus, live, into Rerun) and `surfpath view [FILE.mcap]`.

Both take Rerun's usual flags: `--headless`, `--connect [URL]`, `--serve`, `--save OUT.rrd`
(default: spawn a native viewer), plus `--debug` to show every pipeline stage's cloud.
`--serve` starts the `rerun` command's gRPC and web servers bound to `--bind` (default
127.0.0.1: the Python API's own servers listen on every interface and take no address),
then streams to it; open http://ADDRESS:9090 (`--web-port`) in a browser.

`--foxglove` serves the live bus to Foxglove instead: a Foxglove WebSocket server on
`--bind` (default 127.0.0.1) and `--port` (8765); in Foxglove open the connection
ws://ADDRESS:PORT. For a recording, `surfpath export --foxglove IN.mcap OUT.mcap` writes
the same scene to a file.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import rerun as rr

from common import messages as m
from common.bus import Bus, wait_for_stop
from common.cli import UsageError, command, existing_file
from common.config import Config, add_config_args, config_from_args
from common.keys import Keys
from common.log import setup_logging
from common.robot import select_model
from common.service import service_main, stop_on_signals
from services.recorder.replay import RecordingError, RecordingReader, decode_recorded
from services.viewer.bus_view import BusView
from services.viewer.scene import Scene, blueprint

if TYPE_CHECKING:
    from services.viewer.foxglove_bridge import FoxgloveBridge

log = logging.getLogger(__name__)

APPLICATION_ID = "surfpath"


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true",
                        help="log every pipeline stage's intermediate cloud (debug/<stage>)")
    parser.add_argument("--max-frame-hz", type=float, default=5.0,
                        help="camera frames shown per second (0: all)")
    rr.script_add_args(parser)
    parser.add_argument("--bind", default="127.0.0.1", metavar="ADDRESS",
                        help="address --serve and --foxglove listen on (default 127.0.0.1; "
                             "0.0.0.0 opens it to the network)")
    parser.add_argument("--web-port", type=int, default=9090, help="--serve's web viewer port")
    parser.add_argument("--foxglove", action="store_true",
                        help="serve the live bus on a Foxglove WebSocket instead of Rerun")
    parser.add_argument("--port", type=int, default=8765,
                        help="--foxglove's WebSocket port (default 8765)")


def _free_port(address: str) -> int:
    with socket.socket() as s:
        s.bind((address, 0))
        return s.getsockname()[1]


def serve(rec: rr.RecordingStream, address: str, web_port: int) -> subprocess.Popen:
    """The `rerun` command's gRPC and web servers on `address`, with `rec` streaming to
    them. The caller stops the process."""
    grpc_port = _free_port(address)
    rerun = str(Path(sys.executable).with_name("rerun"))
    server = subprocess.Popen([rerun, "--serve-web", "--bind", address, "--port", str(grpc_port),
                               "--web-viewer-port", str(web_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and server.poll() is None:
        try:
            socket.create_connection((address if address != "0.0.0.0" else "127.0.0.1",
                                      grpc_port), timeout=0.2).close()
            break
        except OSError:
            time.sleep(0.1)
    else:
        server.kill()
        raise RuntimeError(f"rerun --serve-web on {address}:{grpc_port} did not start")
    host = "127.0.0.1" if address == "0.0.0.0" else address
    rec.connect_grpc(f"rerun+http://{host}:{grpc_port}/proxy", default_blueprint=blueprint())
    log.info("serving the Rerun web viewer on http://%s:%d (gRPC %s:%d)", address, web_port,
             address, grpc_port)
    return server


class ViewerService(BusView):
    """Decodes every sample on the bus and logs it to the Rerun recording."""

    def __init__(self, bus: Bus, scene: Scene, rec: rr.RecordingStream,
                 server: subprocess.Popen | None = None):
        super().__init__(bus)
        self.scene, self.rec = scene, rec
        self.server = server  # the `rerun` web server of --serve, stopped with the service

    def stop(self) -> None:
        self.unsubscribe()
        self.rec.flush(timeout_sec=30.0)
        log.info("logged %s", ", ".join(f"{n} {k}" for k, n in sorted(self.scene.logged.items())))
        if self.server is not None:
            stop_server(self.server)

    def show(self, key: str, msg: Any, stamp: float) -> None:
        self.scene.log(key, msg, stamp)


def stop_server(server: subprocess.Popen) -> None:
    """Stop the `rerun` server and what it started (the command is a wrapper that runs the
    viewer binary as its child): the whole process group of its own session."""
    try:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _setup(args: argparse.Namespace, keys: Keys
           ) -> tuple[rr.RecordingStream, Scene, subprocess.Popen | None]:
    server = None
    if args.serve:
        rec = rr.RecordingStream(APPLICATION_ID)
        server = serve(rec, args.bind, args.web_port)
    else:
        rec = rr.script_setup(args, APPLICATION_ID, default_blueprint=blueprint())
    return rec, Scene(rec, keys, debug=args.debug, max_frame_hz=args.max_frame_hz), server


def _factory(bus: Bus, config: Config, args: argparse.Namespace
             ) -> ViewerService | FoxgloveBridge:
    if args.foxglove:
        if args.serve or args.connect or args.save:
            raise ValueError("--foxglove serves a Foxglove WebSocket: it does not combine "
                             "with Rerun's --serve, --connect or --save")
        from services.viewer.foxglove_bridge import FoxgloveBridge  # the SDK only when used
        from services.viewer.foxglove_scene import FoxgloveScene

        return FoxgloveBridge(bus, FoxgloveScene(bus.keys, debug=args.debug,
                                                 max_frame_hz=args.max_frame_hz),
                              host=args.bind, port=args.port)
    rec, scene, server = _setup(args, bus.keys)
    return ViewerService(bus, scene, rec, server)


def main(argv: list[str] | None = None) -> int:
    return service_main("viewer", _factory, argv, add_arguments=add_view_arguments,
                        description=__doc__)


def view_file(path: Path, rec: rr.RecordingStream, scene: Scene, keys: Keys) -> dict[str, int]:
    """Log a whole recording; returns counts of read, shown and rejected messages."""
    reader = RecordingReader(path)
    counts = {"read": 0, "shown": 0, "rejected": 0}
    started = time.monotonic()
    for recorded in reader:
        counts["read"] += 1
        try:
            msg = decode_recorded(recorded, keys)
        except m.MessageError as exc:
            counts["rejected"] += 1
            log.warning("%s: message %d not shown: %s", recorded.key, recorded.sequence, exc)
            continue
        counts["shown"] += scene.log(recorded.key, msg, recorded.log_time_ns / 1e9)
        if counts["read"] % 1000 == 0:
            log.info("%d messages read (%.1f s)", counts["read"], time.monotonic() - started)
    if reader.truncated:
        log.warning("%s is truncated (%s): shown up to its last complete chunk", path,
                    reader.truncation_reason)
    rec.flush(timeout_sec=30.0)
    log.info("%s: %d messages read, %d shown, %d rejected in %.1f s", path, counts["read"],
             counts["shown"], counts["rejected"], time.monotonic() - started)
    return counts


@command("surfpath view", (RecordingError,))
def view_main(argv: list[str] | None = None) -> int:
    """`surfpath view [FILE.mcap]`: a recording without the bus, or the live bus."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="surfpath view", description=__doc__)
    parser.add_argument("file", nargs="?", type=Path, help="MCAP recording (none: live bus)")
    add_config_args(parser)
    add_view_arguments(parser)
    args = parser.parse_args(argv)
    if args.file is None:
        return main(argv)
    if args.foxglove:
        raise UsageError("--foxglove serves the live bus; for a recording write a Foxglove "
                         f"file: surfpath export --foxglove {args.file} OUT.mcap")
    setup_logging("view")
    RecordingReader(existing_file(args.file))  # an MCAP file, before a viewer opens
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)
    keys = Keys(config.bus.prefix)
    stop = stop_on_signals(log) if args.serve else None  # before the server is up
    rec, scene, server = _setup(args, keys)
    counts = view_file(args.file, rec, scene, keys)
    if args.save:
        rec.disconnect()
    if server is not None and stop is not None:
        log.info("serving until Ctrl-C or SIGTERM")
        wait_for_stop(stop)
        stop_server(server)
    else:
        rr.script_teardown(args)
    return 0 if counts["read"] else 1
