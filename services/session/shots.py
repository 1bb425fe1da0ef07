"""Shots: the inspection images taken at the targets, their metadata and their folder.

Plain functions over arrays and one folder writer; the session's execution loop
(controller.py) settles the arm, takes the frame and calls them.

The inspection folder of a session holds `shots/NNNN_color.png` (8-bit RGB),
`shots/NNNN_depth.png` (16-bit greyscale, millimetres, 0: no return) and
`shots/index.json`, one entry per shot and per missed shot, in plain JSON so that any
tool reads the result without surfpath. NNNN is the target index.
"""

from __future__ import annotations

import json
import math
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m

# A pixel's footprint grows as 1 / cos(incidence); held at 89 deg so that a grazing (or
# back-facing) surface point still gives a finite, clearly bad figure.
GRAZING_COS = math.cos(math.radians(89.0))
PNG_COMPRESSION = 1  # zlib level: 4x faster than the default 6 for about 15 % larger files
INDEX_FORMAT = 1


class ShotError(RuntimeError):
    """A shot that could not be taken (no frame in time, the arm not settled)."""


def shot_geometry(T_world_camera: np.ndarray, K: np.ndarray, surface_point: np.ndarray,
                  normal: np.ndarray) -> tuple[float, float, float]:
    """(standoff_m, incidence_deg, mm_per_px) of a camera at T_world_camera looking at a
    surface point with outward normal `normal`.

    The standoff is the distance to the point; the incidence the angle between the ray
    back to the camera and the normal; a pixel's footprint on the surface there is
    r cos^2(a) / (f cos(incidence)) along the tilt, a being the point's angle off the
    optical axis (a pixel subtends cos^2(a) / f radians there) and f the mean focal
    length in pixels."""
    T = np.asarray(T_world_camera, dtype=float)
    ray = np.asarray(surface_point, dtype=float) - T[:3, 3]
    r = float(np.linalg.norm(ray))
    n_len = float(np.linalg.norm(normal))
    if r <= 0.0:
        raise ValueError("the camera sits on the surface point: no standoff")
    if n_len <= 0.0:
        raise ValueError("the normal has zero length")
    cos_incidence = float(np.dot(-ray / r, np.asarray(normal, dtype=float) / n_len))
    incidence = math.degrees(math.acos(min(1.0, max(-1.0, cos_incidence))))
    cos_off_axis = float(np.dot(ray / r, T[:3, 2] / np.linalg.norm(T[:3, 2])))
    f = 0.5 * (K[0, 0] + K[1, 1])
    mm_per_px = 1e3 * r * cos_off_axis ** 2 / (f * max(cos_incidence, GRAZING_COS))
    return r, incidence, mm_per_px


def arm_speed(state: m.JointState) -> float:
    """The fastest joint's speed (rad/s)."""
    return float(np.abs(state.velocity).max()) if len(state.velocity) else 0.0


def sweep_blur_px(model: Any, times: np.ndarray, q: np.ndarray, stamp: float,
                  standoff_m: float, fx: float, exposure_s: float) -> float:
    """The smear (px) of a frame exposed around `stamp` of a measured joint history:
    the camera's image-plane speed between the history's samples either side of it,
    times the exposure."""
    from common.robot import CAMERA_FRAME
    from services.motion.sweep import image_speed_per_u

    i = int(np.clip(np.searchsorted(times, stamp), 1, len(times) - 1))
    T = np.array([model.fk(q[k], CAMERA_FRAME) for k in (i - 1, i)])
    speed = image_speed_per_u(T[:, :3, 3], T[:, :3, :3], times[i - 1:i + 1], standoff_m, fx)
    return float(speed[0]) * exposure_s


def make_shot(frame: m.RgbdFrame, *, session_id: str, target: int, profile_id: int,
              attempt: int, T_world_camera_planned: np.ndarray, q: np.ndarray,
              T_world_camera: np.ndarray, surface_point: np.ndarray,
              normal: np.ndarray) -> m.Shot:
    """The Shot of a frame taken at a target; T_world_camera is the forward kinematics
    of the settled joints q."""
    standoff, incidence, mm_per_px = shot_geometry(T_world_camera, frame.K, surface_point,
                                                   normal)
    return m.Shot(
        stamp=frame.stamp, request_id=f"{session_id}-shot-{target}", session_id=session_id,
        target=target, profile_id=profile_id, attempt=attempt, camera_id=frame.camera_id,
        seq=frame.seq, width=frame.width, height=frame.height, K=frame.K, depth=frame.depth,
        depth_scale=frame.depth_scale, color=frame.color,
        T_world_camera_planned=T_world_camera_planned, T_world_camera=T_world_camera,
        q=q, surface_point=surface_point, normal=normal, standoff_m=standoff,
        incidence_deg=incidence, mm_per_px=mm_per_px, exposure_us=frame.exposure_us,
        distortion_model=frame.distortion_model, distortion=frame.distortion)


def depth_millimetres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth in device units as uint16 millimetres (0 stays 0: no return)."""
    if depth_scale == 1e-3:
        return depth.astype(np.uint16, copy=False)
    mm = np.rint(depth.astype(np.float64) * (depth_scale * 1e3))
    return np.clip(mm, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def shot_entry(shot: m.Shot, color_file: str, depth_file: str) -> dict[str, Any]:
    """A shot's index.json entry: plain JSON numbers and lists."""
    return {
        "target": shot.target, "profile": shot.profile_id, "attempt": shot.attempt,
        "color": color_file, "depth": depth_file, "stamp": shot.stamp, "seq": shot.seq,
        "camera_id": shot.camera_id, "width": shot.width, "height": shot.height,
        "K": shot.K.tolist(), "distortion_model": shot.distortion_model,
        "distortion": None if shot.distortion is None else shot.distortion.tolist(),
        "T_world_camera_planned": shot.T_world_camera_planned.tolist(),
        "T_world_camera": shot.T_world_camera.tolist(), "q": shot.q.tolist(),
        "surface_point": shot.surface_point.tolist(), "normal": shot.normal.tolist(),
        "standoff_m": shot.standoff_m, "incidence_deg": shot.incidence_deg,
        "mm_per_px": shot.mm_per_px, "exposure_us": shot.exposure_us,
    }


class ShotFolder:
    """`<folder>/shots/`: the images of every shot and `index.json`, rewritten by
    `write_index` (the session calls it after each execution, so an interrupted
    session still leaves an index of what it took).

    The images are encoded and written on a thread of their own, while the arm moves on
    to the next target; `write_index` waits for them and raises the first error (a full
    disk), so an index never lists an image that is not there."""

    def __init__(self, folder: Path, session_id: str):
        self.folder = Path(folder)
        self.shots_dir = self.folder / "shots"
        self.shots_dir.mkdir(parents=True, exist_ok=True)
        self.session_id = session_id
        self.entries: list[dict[str, Any]] = []
        self.missed: list[dict[str, Any]] = []
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shot-writer")
        self._pending: list[Future] = []

    @property
    def index_path(self) -> Path:
        return self.shots_dir / "index.json"

    def add(self, shot: m.Shot) -> dict[str, Any]:
        color, depth = f"{shot.target:04d}_color.png", f"{shot.target:04d}_depth.png"
        self._pending.append(self._writer.submit(self._write_images, shot, color, depth))
        entry = shot_entry(shot, color, depth)
        self.entries.append(entry)
        return entry

    def _write_images(self, shot: m.Shot, color: str, depth: str) -> None:
        from PIL import Image

        Image.fromarray(shot.color).save(self.shots_dir / color, compress_level=PNG_COMPRESSION)
        Image.fromarray(depth_millimetres(shot.depth, shot.depth_scale)).save(
            self.shots_dir / depth, compress_level=PNG_COMPRESSION)  # 16-bit greyscale

    def miss(self, target: int, profile_id: int, reason: str) -> None:
        self.missed.append({"target": target, "profile": profile_id, "reason": reason})

    def write_index(self) -> Path:
        pending, self._pending = self._pending, []
        for write in pending:
            write.result()  # raises what the writer met
        index = {
            "format": INDEX_FORMAT, "session": self.session_id,
            "frames": "world: the robot base; T_world_camera maps camera coordinates to world "
                      "coordinates (4x4, metres); camera: the colour optical frame (x right, "
                      "y down, z forward); K: pixels",
            "depth": "16-bit PNG in millimetres, 0: no return",
            "taken": len(self.entries), "missed_count": len(self.missed),
            "shots": self.entries, "missed": self.missed,
        }
        tmp = self.index_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(index, indent=1))
        tmp.replace(self.index_path)  # a reader never sees half a file
        return self.index_path

    def close(self) -> None:
        self._writer.shutdown(wait=True)
