"""RealSense recordings: frames written as a recording of the device itself.

Simulated frames go through pyrealsense2's `software_device` and `recorder`, so that the
`bag` backend, the RealSense Viewer and any librealsense tool play them like a recording
of a D435 (`.db3` in pyrealsense2 2.59, `.bag` in older versions): a depth sensor (z16,
with its depth units) and a colour sensor (rgb8) sharing the colour intrinsics, depth
already aligned to colour (identity extrinsics). A connected device is recorded by
librealsense's own recorder.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from common.messages import RgbdFrame
from services.camera.realsense import RealSenseError, import_pyrealsense2

log = logging.getLogger(__name__)

DEVICE_NAME = "surfpath simulated D435"
RECORDING_SUFFIXES = (".db3", ".bag")


def check_recording_path(path: Path) -> None:
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise RealSenseError(f"{path}: a RealSense recording ends in "
                             f"{' or '.join(RECORDING_SUFFIXES)}")
    if not path.parent.is_dir():
        raise RealSenseError(f"{path}: folder {path.parent} does not exist")


def _intrinsics(rs: Any, frame: RgbdFrame) -> Any:
    K = frame.K
    intr = rs.intrinsics()
    intr.width, intr.height = frame.width, frame.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                            float(K[1, 2]))
    intr.model = getattr(rs.distortion, frame.distortion_model)
    intr.coeffs = ([0.0] * 5 if frame.distortion is None
                   else [float(c) for c in frame.distortion])
    return intr


def _stream(rs: Any, kind: Any, uid: int, bpp: int, fmt: Any, frame: RgbdFrame,
            fps: float) -> Any:
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps = frame.width, frame.height, int(round(fps))
    stream.bpp, stream.fmt = bpp, fmt
    stream.intrinsics = _intrinsics(rs, frame)
    return stream


def write_recording(path: str | Path, frames: Iterable[RgbdFrame], fps: float) -> int:
    """Write `frames` (one size and intrinsics) as a RealSense recording; returns how many."""
    rs = import_pyrealsense2()
    path = Path(path)
    check_recording_path(path)
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise RealSenseError("no frames to record")
    device = rs.software_device()
    device.register_info(rs.camera_info.name, DEVICE_NAME)
    depth_sensor, color_sensor = device.add_sensor("Depth"), device.add_sensor("Color")
    depth = depth_sensor.add_video_stream(
        _stream(rs, rs.stream.depth, 0, 2, rs.format.z16, first, fps))
    color = color_sensor.add_video_stream(
        _stream(rs, rs.stream.color, 1, 3, rs.format.rgb8, first, fps))
    depth_sensor.add_read_only_option(rs.option.depth_units, float(first.depth_scale))
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    depth.register_extrinsics_to(color, identity)  # depth is aligned to colour already
    device.create_matcher(rs.matchers.dlr_c)
    recorder = rs.recorder(str(path), device)
    sensors = ((depth_sensor, depth, "depth", 2), (color_sensor, color, "color", 3))
    for sensor, profile, _, _ in sensors:
        sensor.open(profile)
        sensor.start(lambda _frame: None)
    count = 0
    started = time.monotonic()
    try:
        for frame in _same_format(first, frames):
            # librealsense's recorder times a recording by when frames reach it, and plays
            # it back on that clock: they go in on their own schedule
            delay = started + (frame.stamp - first.stamp) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for sensor, profile, field, bpp in sensors:
                out = rs.software_video_frame()
                out.pixels = getattr(frame, field)
                out.stride, out.bpp = frame.width * bpp, bpp
                out.timestamp = frame.stamp * 1e3  # librealsense counts milliseconds
                out.domain = rs.timestamp_domain.system_time
                out.frame_number = frame.seq
                out.profile = profile.as_video_stream_profile()
                if field == "depth":
                    out.depth_units = float(frame.depth_scale)
                sensor.on_video_frame(out)
            count += 1
    finally:
        for sensor, _, _, _ in sensors:
            sensor.stop()
            sensor.close()
        del recorder  # the recorder writes the file out when it goes
    log.info("recorded %d frames to %s", count, path)
    return count


def lens(frame: RgbdFrame) -> tuple[str, tuple[float, ...]]:
    """A frame's distortion model and coefficients, comparable."""
    coeffs = () if frame.distortion is None else tuple(float(c) for c in frame.distortion)
    return frame.distortion_model, coeffs


def _same_format(first: RgbdFrame, rest: Iterator[RgbdFrame]) -> Iterator[RgbdFrame]:
    yield first
    for frame in rest:
        if (frame.width, frame.height) != (first.width, first.height) or not (
                frame.K == first.K).all() or frame.depth_scale != first.depth_scale or (
                lens(frame) != lens(first)):
            raise RealSenseError(f"frame {frame.seq} differs in size, intrinsics or depth "
                                 f"scale from frame {first.seq}: one recording holds one format")
        yield frame


def record_device(path: str | Path, width: int, height: int, fps: float, frames: int,
                  serial: str = "") -> int:
    """Record `frames` frames of a connected RealSense with librealsense's recorder."""
    rs = import_pyrealsense2()
    path = Path(path)
    check_recording_path(path)
    pipeline, config = rs.pipeline(), rs.config()
    if serial:
        config.enable_device(serial)
    config.enable_stream(rs.stream.depth, width, height, rs.format.z16, int(round(fps)))
    config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, int(round(fps)))
    config.enable_record_to_file(str(path))
    try:
        pipeline.start(config)
    except RuntimeError as exc:
        raise RealSenseError(f"cannot start the device: {exc}") from None
    try:
        for _ in range(frames):
            pipeline.wait_for_frames(5000)
    finally:
        pipeline.stop()
    return frames
