"""`surfpath view --foxglove`: the live bus on a Foxglove WebSocket server.

Every sample is decoded and converted by services/viewer/foxglove_scene.py (the same
conversions as `surfpath export --foxglove`) and logged with its receipt time. The server
listens on 127.0.0.1 unless `--bind` says otherwise; connect Foxglove to
ws://ADDRESS:PORT (Open connection, Foxglove WebSocket).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import foxglove
from foxglove.websocket import ServerListener

from common.bus import Bus
from services.viewer.bus_view import BusView
from services.viewer.foxglove_scene import ROBOT_TOPIC, FoxgloveScene, FoxgloveSink

log = logging.getLogger(__name__)

SERVER_NAME = "surfpath"


class _Listener(ServerListener):
    """Sends the robot's meshes again to a client that subscribes to them: a WebSocket
    has no latched messages, and the meshes go out once, with the first joint state (the
    channel exists from then on). The server calls every callback of `ServerListener`
    (on_unsubscribe when a client leaves): the others are its defaults, which do nothing."""

    def __init__(self, bridge: FoxgloveBridge):
        self.bridge = bridge

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if channel.topic == ROBOT_TOPIC:
            self.bridge.send_robot()


class FoxgloveBridge(BusView):
    """Subscribes to the whole bus and logs the converted messages to a Foxglove server.

    The server starts when the bridge is built, so a taken port or a bad address fails
    (ValueError) before the service announces itself; port 0 takes a free one."""

    def __init__(self, bus: Bus, scene: FoxgloveScene, host: str = "127.0.0.1",
                 port: int = 8765):
        if not 0 <= port <= 65535:
            raise ValueError(f"--port must be 0..65535, got {port}")
        super().__init__(bus)
        self.scene, self.host = scene, host
        self.context = foxglove.Context()  # the bridge's channels only
        self.sink = FoxgloveSink(self.context)
        try:
            self.server = foxglove.start_server(name=SERVER_NAME, host=host, port=port,
                                                context=self.context,
                                                server_listener=_Listener(self))
        except RuntimeError as exc:  # the SDK's FoxgloveError
            raise ValueError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None

    @property
    def port(self) -> int:
        return int(self.server.port)

    def start(self) -> None:
        super().start()
        log.info("serving Foxglove on ws://%s:%d", self.host, self.port)

    def stop(self) -> None:
        self.unsubscribe()
        with self._lock:
            self.sink.close()
        self.server.stop()
        log.info("converted %s", ", ".join(f"{n} {k}"
                                           for k, n in sorted(self.scene.converted.items())))

    def send_robot(self) -> None:
        with self._lock:
            for topic, message in self.scene.robot(time.time()):
                self.sink.write(topic, message, time.time_ns())

    def show(self, key: str, msg: Any, stamp: float) -> None:
        for topic, message in self.scene.convert(key, msg, stamp):
            self.sink.write(topic, message, time.time_ns())
