"""The RealSense backend: a live D435 (depth aligned to colour) or a `.bag` recording.

Same interface as the simulated camera (`info()`, `render(q, seq, stamp)`); the frame's
pose comes from the arm's forward kinematics, since the camera is on the hand. A live
device's frame is stamped at its device timestamp when librealsense puts that on the host
clock (global or system time; a hardware clock has another origin), and posed by the
joints at that time (`render(..., joints_at=...)`, the camera service's joint history);
a recording's timestamps are from when it was recorded, so its frames are stamped and
posed on arrival. `pyrealsense2` is an optional extra (`pip install 'surfpath[realsense]'`),
imported only when a RealSense backend is used.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.config import CameraConfig
from common.messages import CameraInfo, RgbdFrame
from common.robot import CAMERA_FRAME, PandaModel, hand_camera

FRAME_TIMEOUT_MS = 5000
# how often a wait for a recording's next frame checks whether its playback has ended
PLAYBACK_POLL_MS = 50
# a device timestamp further than this from the arrival is not on the host clock
# (a clock not synchronised yet, or a recording's time): the arrival is used instead
MAX_STAMP_OFFSET_S = 1.0


class RealSenseError(RuntimeError):
    """No pyrealsense2, no device, or a bag file that cannot be played."""


def import_pyrealsense2() -> Any:
    try:
        import pyrealsense2 as rs  # optional extra
    except ImportError as exc:
        raise RealSenseError(
            "the RealSense backend needs pyrealsense2, which is not installed: "
            "pip install 'surfpath[realsense]' (or pip install pyrealsense2); "
            f"import failed with: {exc}") from None
    return rs


def lens_of(intrinsics: Any, rs: Any) -> tuple[str, np.ndarray | None]:
    """The distortion model and coefficients of a stream's intrinsics, or a RealSenseError
    for a model surfpath does not apply (a D400's colour stream has inverse Brown-Conrady
    or Brown-Conrady)."""
    names = {rs.distortion.none: "none", rs.distortion.brown_conrady: "brown_conrady",
             rs.distortion.inverse_brown_conrady: "inverse_brown_conrady"}
    name = names.get(intrinsics.model)
    if name is None:
        raise RealSenseError(f"the colour stream's distortion model {intrinsics.model} is "
                             f"not one surfpath applies ({', '.join(names.values())})")
    if name == "none":
        return name, None
    return name, np.array(intrinsics.coeffs, dtype=float)


def list_devices() -> list[dict[str, str]]:
    """Name, serial number and firmware of every connected RealSense device."""
    rs = import_pyrealsense2()
    out = []
    for dev in rs.context().query_devices():
        def info(key: Any, dev: Any = dev) -> str:
            return dev.get_info(key) if dev.supports(key) else ""
        out.append({"name": info(rs.camera_info.name),
                    "serial": info(rs.camera_info.serial_number),
                    "firmware": info(rs.camera_info.firmware_version),
                    "usb": info(rs.camera_info.usb_type_descriptor)})
    return out


def _aligned(depth: Any, color: Any) -> bool:
    """Depth already in the colour camera: the same intrinsics and lens, identity
    extrinsics."""
    d, c = depth.get_intrinsics(), color.get_intrinsics()
    same = (d.width, d.height, d.fx, d.fy, d.ppx, d.ppy, d.model, list(d.coeffs)) == (
        c.width, c.height, c.fx, c.fy, c.ppx, c.ppy, c.model, list(c.coeffs))
    extrinsics = depth.get_extrinsics_to(color)
    return same and np.allclose(extrinsics.rotation, np.eye(3).ravel()) and np.allclose(
        extrinsics.translation, 0.0)


def device_stamp(timestamp_ms: float, domain: Any, arrival: float, rs: Any) -> float:
    """When a live frame was taken (s, host clock): its device timestamp where librealsense
    gives it on the host clock and it is within MAX_STAMP_OFFSET_S of `arrival`, else the
    arrival."""
    on_host_clock = domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time)
    stamp = timestamp_ms / 1e3
    return stamp if on_host_clock and abs(stamp - arrival) <= MAX_STAMP_OFFSET_S else arrival


class RealSenseCamera:
    """A D435 streaming colour and depth at `camera.fps`, depth aligned to colour."""

    paced = True  # wait_for_frames blocks until the device delivers

    def __init__(self, camera: CameraConfig, bag_file: str | Path | None = None):
        self.camera = camera
        self.bag_file = Path(bag_file) if bag_file else None
        if self.bag_file is not None and not self.bag_file.is_file():
            raise RealSenseError(f"bag file {self.bag_file} does not exist")
        rs = import_pyrealsense2()
        self.rs = rs
        if self.bag_file is None and not list_devices():
            raise RealSenseError("no RealSense device is connected (surfpath camera list "
                                 "shows what is found); use --backend sim or --backend bag")
        self._model: PandaModel | None = None
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        if self.bag_file is not None:
            # looped here rather than by librealsense, whose repeat now and then leaves a
            # short recording stopped for good
            cfg.enable_device_from_file(str(self.bag_file), repeat_playback=False)
        else:
            if camera.serial:
                cfg.enable_device(camera.serial)
            fps = int(round(camera.fps))
            cfg.enable_stream(rs.stream.depth, camera.width, camera.height, rs.format.z16, fps)
            cfg.enable_stream(rs.stream.color, camera.width, camera.height, rs.format.rgb8, fps)
        self._config = cfg
        profile = self._start()
        self._exposure_key = rs.frame_metadata_value.actual_exposure  # microseconds
        self.depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        intr = color.get_intrinsics()
        # A recording of aligned frames (surfpath camera record) needs no alignment, which
        # would only re-project its depth with rounding at the edges.
        self.align = None if _aligned(depth, color) else rs.align(rs.stream.color)
        self.width, self.height = intr.width, intr.height
        self.K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0, 0, 1.0]])
        self.distortion_model, self.distortion = lens_of(intr, rs)
        self.model_name = profile.get_device().get_info(rs.camera_info.name)

    def _start(self) -> Any:
        try:
            profile = self.pipeline.start(self._config)
        except RuntimeError as exc:
            source = f"bag file {self.bag_file}" if self.bag_file else "the device"
            raise RealSenseError(f"cannot start streaming from {source}: {exc}") from None
        self._playback = (profile.get_device().as_playback() if self.bag_file is not None
                          else None)
        return profile

    def _wait_for_frames(self) -> Any:
        """The next frameset; a recording that has played to its end starts again."""
        if self._playback is None:
            return self.pipeline.wait_for_frames(FRAME_TIMEOUT_MS)
        deadline = time.monotonic() + FRAME_TIMEOUT_MS / 1e3
        while time.monotonic() < deadline:
            ok, frames = self.pipeline.try_wait_for_frames(PLAYBACK_POLL_MS)
            if ok:
                return frames
            if self._playback.current_status() == self.rs.playback_status.stopped:
                self.pipeline.stop()
                self._start()
        raise RuntimeError(f"Frame didn't arrive within {FRAME_TIMEOUT_MS}")

    def info(self) -> CameraInfo:
        c = self.camera
        return CameraInfo(camera_id=c.camera_id, model=self.model_name, width=self.width,
                          height=self.height, K=self.K, depth_scale=float(self.depth_scale),
                          fps=c.fps, depth_min_m=c.depth_min_m, depth_max_m=c.depth_max_m,
                          T_hand_camera=hand_camera())

    def render(self, q: np.ndarray, seq: int = 0, stamp: float | None = None,
               joints_at: Callable[[float], np.ndarray] | None = None) -> RgbdFrame:
        """The next frame, posed by `q`, or by `joints_at(its stamp)` when given."""
        try:
            frames = self._wait_for_frames()
        except RuntimeError as exc:
            raise RealSenseError(f"no frame within {FRAME_TIMEOUT_MS} ms: {exc}") from None
        arrival = time.time()
        if stamp is None:
            stamp = arrival
            if self.bag_file is None:
                stamp = device_stamp(frames.get_timestamp(), frames.get_frame_timestamp_domain(),
                                     arrival, self.rs)
        if joints_at is not None:
            q = joints_at(stamp)
        aligned = frames if self.align is None else self.align.process(frames)
        depth = np.asanyarray(aligned.get_depth_frame().get_data()).copy()
        color_frame = aligned.get_color_frame()
        color = np.asanyarray(color_frame.get_data()).copy()
        exposure = (float(color_frame.get_frame_metadata(self._exposure_key))
                    if color_frame.supports_frame_metadata(self._exposure_key) else None)
        if self._model is None:
            self._model = PandaModel()
        T = self._model.fk(np.asarray(q, dtype=float), CAMERA_FRAME)
        return RgbdFrame(camera_id=self.camera.camera_id, seq=seq,
                         stamp=stamp, width=self.width,
                         height=self.height, K=self.K, depth=depth,
                         depth_scale=float(self.depth_scale), color=color, T_world_camera=T,
                         exposure_us=exposure, distortion_model=self.distortion_model,
                         distortion=self.distortion)

    def close(self) -> None:
        self.pipeline.stop()
