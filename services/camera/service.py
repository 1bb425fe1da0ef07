"""The camera service: streams RGB-D frames posed by the arm's joints when each was taken.

One render thread owns the backend (a RaycastingScene is not thread-safe): it renders
at `camera.fps` on a fixed clock, so frame k is stamped start + k / fps whatever the
render time, publishes on a stream publisher that drops under congestion (a slow
subscriber never slows it), and hands fresh frames to pending captures. The simulated
camera renders from the newest joint state, so that is its pose; a real camera's frame is
posed at its device timestamp, by the joints interpolated between the states around it
(`JointHistory`), since the arm moves between the exposure and the frame's arrival. A capture query
(CaptureRequest) is answered with the next `samples` frames, which have consecutive seq
numbers and stamps 1/fps apart, each as soon as it is rendered: the sampler turns a frame
into points while the next is rendered, instead of all of them after the last.
"""

from __future__ import annotations

import argparse
import collections
import logging
import queue
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.bus import Bus
from common.config import Config
from common.messages import CameraInfo, CaptureRequest, JointState, RgbdFrame
from common.robot import ARM_JOINTS
from common.scene import load_scene
from common.service import service_main

log = logging.getLogger("camera")

MAX_SAMPLES = 300
RESYNC_AFTER_S = 0.25  # fall this far behind the clock and it restarts from now
LOG_EVERY_S = 10.0
MOVED_RAD = 1e-4  # joints that changed more than this during a render: the arm moved


def make_backend(config: Config, backend: str, scene: str, bag_file: str) -> Any:
    if backend == "sim":
        from services.camera.sim import SimulatedCamera

        return SimulatedCamera(load_scene(scene), config.camera,
                               camera_mount=config.camera.sim_mount or None)
    from services.camera.realsense import RealSenseCamera

    return RealSenseCamera(config.camera, bag_file=bag_file if backend == "bag" else None)


def joint_positions(msg: JointState) -> np.ndarray:
    """The seven arm joints of a JointState, in ARM_JOINTS order."""
    index = {name: i for i, name in enumerate(msg.names)}
    missing = [name for name in ARM_JOINTS if name not in index]
    if missing:
        raise ValueError(f"JointState.names lacks {', '.join(missing)}")
    return msg.position[[index[name] for name in ARM_JOINTS]].astype(float)


class JointHistory:
    """The last `HISTORY_S` of joint states, to pose a frame at the time it was taken."""

    HISTORY_S = 2.0

    def __init__(self, start_q: np.ndarray):
        self._stamps: collections.deque[float] = collections.deque()
        self._q: collections.deque[np.ndarray] = collections.deque()
        self._newest = np.asarray(start_q, dtype=float)
        self._lock = threading.Lock()

    def add(self, stamp: float, q: np.ndarray) -> None:
        with self._lock:
            if self._stamps and stamp <= self._stamps[-1]:
                return  # out of order or repeated: the newer one is kept
            self._stamps.append(stamp)
            self._q.append(q)
            self._newest = q
            while self._stamps[0] < stamp - self.HISTORY_S:
                self._stamps.popleft()
                self._q.popleft()

    @property
    def newest(self) -> np.ndarray:
        with self._lock:
            return self._newest.copy()

    def at(self, stamp: float) -> np.ndarray:
        """The joints at `stamp`, linear between the states around it; outside the
        history, the nearest end's (the arm's state is all there is to go by)."""
        with self._lock:
            if len(self._stamps) < 2:
                return self._newest.copy()
            stamps = np.fromiter(self._stamps, float, len(self._stamps))
            i = int(np.searchsorted(stamps, stamp))
            if i == 0:
                return self._q[0].copy()
            if i == len(stamps):
                return self._q[-1].copy()
            w = (stamp - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
            return (1.0 - w) * self._q[i - 1] + w * self._q[i]


@dataclass
class _Capture:
    samples: int
    frames: queue.SimpleQueue[RgbdFrame] = field(default_factory=queue.SimpleQueue)
    delivered: int = 0
    # time.monotonic() when asked: a frame whose render began earlier, the arm moving
    # since, shows it on its way to where the capture was asked for
    since: float = field(default_factory=time.monotonic)


class CameraService:
    def __init__(self, bus: Bus, config: Config, backend: Any, start_q: np.ndarray):
        self.bus, self.config, self.backend = bus, config, backend
        self.camera_id = config.camera.camera_id
        self.fps = config.camera.fps
        self.joints = JointHistory(start_q)
        self._captures: list[_Capture] = []
        self._captures_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera-render", daemon=True)
        self.frames_published = 0
        self.resyncs = 0
        self.render_errors = 0

    def start(self) -> None:
        keys = self.bus.keys
        self._frame_pub = self.bus.publisher(keys.camera_frame(self.camera_id), RgbdFrame,
                                             stream=True)
        self._info_pub = self.bus.publisher(keys.camera_info(self.camera_id), CameraInfo,
                                            stream=True)
        self.bus.subscribe(keys.joint_state, JointState, self._on_joint_state, stream=True,
                           queue_size=1)
        self.bus.queryable(keys.camera_frames_query(self.camera_id), CaptureRequest,
                           self._on_capture)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        close = getattr(self.backend, "close", None)
        if close:
            close()

    @property
    def q(self) -> np.ndarray:
        return self.joints.newest

    def _on_joint_state(self, msg: JointState) -> None:
        self.joints.add(msg.stamp, joint_positions(msg))

    def _on_capture(self, request: CaptureRequest) -> Iterable[RgbdFrame]:
        if request.samples > MAX_SAMPLES:
            raise ValueError(f"CaptureRequest.samples: {request.samples} is above {MAX_SAMPLES}")
        return self._frames_of(request, _Capture(request.samples))

    def _frames_of(self, request: CaptureRequest, capture: _Capture) -> Iterator[RgbdFrame]:
        with self._captures_lock:
            self._captures.append(capture)
        first = None
        try:
            for got in range(request.samples):
                # the first frame may wait for the render clock, a later one one period
                timeout = (1 if got else request.samples) / self.fps + 10.0
                try:
                    frame = capture.frames.get(timeout=timeout)
                except queue.Empty:
                    raise TimeoutError(f"{got} of {request.samples} frames; no frame within "
                                       f"{timeout:.1f} s") from None
                first = frame.seq if first is None else first
                yield frame
        finally:
            with self._captures_lock:
                if capture in self._captures:
                    self._captures.remove(capture)
        log.info("capture %s: %d frames, seq %d..%d", request.request_id, request.samples,
                 first, frame.seq)

    def _deliver(self, frame: RgbdFrame, began: float, moved: bool) -> None:
        with self._captures_lock:
            for capture in list(self._captures):
                if capture.since > began and moved:
                    continue
                capture.frames.put(frame)
                capture.delivered += 1
                if capture.delivered >= capture.samples:
                    self._captures.remove(capture)

    def _run(self) -> None:
        period = 1.0 / self.fps
        paced = getattr(self.backend, "paced", False)
        start = time.time()
        seq = 0
        last_info = 0.0
        last_log, frames_at_log = time.monotonic(), 0
        render_ms: list[float] = []
        while not self._stop.is_set():
            stamp = start + seq * period
            if not paced:
                wait = stamp - time.time()
                if wait > 0 and self._stop.wait(wait):
                    break
                # a capture in progress keeps its frames 1/fps apart; resync after it
                with self._captures_lock:
                    capturing = bool(self._captures)
                if time.time() - stamp > RESYNC_AFTER_S and not capturing:
                    self.resyncs += 1
                    if self.resyncs == 1:  # later ones are counted in the periodic log
                        log.warning("render fell %.2f s behind the %.0f fps clock; resyncing",
                                    time.time() - stamp, self.fps)
                    start = time.time() - seq * period
                    stamp = start + seq * period
            t0, began, q_began = time.perf_counter(), time.monotonic(), self.q
            try:
                frame = (self.backend.render(self.q, seq=seq, joints_at=self.joints.at)
                         if paced else self.backend.render(self.q, seq=seq, stamp=stamp))
            except Exception as exc:  # report, keep the stream alive
                self.render_errors += 1
                self.bus.report_error(self.bus.keys.camera_frame(self.camera_id),
                                      f"render failed: {type(exc).__name__}: {exc}")
                if self._stop.wait(min(1.0, 10 * period)):
                    break
                continue
            render_ms.append((time.perf_counter() - t0) * 1e3)
            self._frame_pub.put(frame)
            self.frames_published += 1
            self._deliver(frame, began, bool(np.abs(self.q - q_began).max() > MOVED_RAD))
            seq += 1
            now = time.monotonic()
            if now - last_info >= 1.0:
                self._info_pub.put(self.backend.info())
                last_info = now
            if now - last_log >= LOG_EVERY_S:
                log.info("%d frames (%.1f fps), render median %.1f ms, %d resyncs",
                         self.frames_published,
                         (self.frames_published - frames_at_log) / (now - last_log),
                         float(np.median(render_ms)), self.resyncs)
                last_log, frames_at_log, render_ms = now, self.frames_published, []


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", help="scene file or shipped scene name (camera.scene)")
    parser.add_argument("--backend", choices=("sim", "realsense", "bag"),
                        help="camera backend (camera.backend)")
    parser.add_argument("--bag", help="RealSense .bag file to play (camera.bag_file)")


def _factory(bus: Bus, config: Config, args: argparse.Namespace) -> CameraService:
    from common.scene import SceneError
    from services.camera.realsense import RealSenseError

    backend_name = args.backend or config.camera.backend
    scene = args.scene or config.camera.scene
    try:
        backend = make_backend(config, backend_name, scene, args.bag or config.camera.bag_file)
    except (SceneError, RealSenseError) as exc:
        raise ValueError(str(exc)) from None
    pose_name = getattr(getattr(backend, "scene", None), "start_pose",
                        config.session.start_pose)
    if pose_name not in config.start_poses:
        raise ValueError(f"start pose {pose_name!r} is not one of "
                         f"{', '.join(sorted(config.start_poses))}")
    log.info("backend %s, scene %s, start pose %s, %.0f fps", backend_name,
             scene if backend_name == "sim" else "-", pose_name, config.camera.fps)
    return CameraService(bus, config, backend, np.array(config.start_poses[pose_name].joints))


def main(argv: list[str] | None = None) -> int:
    return service_main("camera", _factory, argv, _add_arguments, description=__doc__)
