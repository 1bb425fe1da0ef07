"""The sampler's stages (Alg. 1 steps 3 and 4): depth frame -> cropped world cloud, vote, merge.

Each stage is a plain function over numpy arrays, run once per frame or once per capture:

    flying_pixel_mask -> depth_to_points -> crop_cloud (trim_base, robot shadow) per frame
    select_by_count_histogram over the per-frame point counts, then the kept frames'
    temporal_mean when they share one pose (a capture's do), else merge_clouds

Crop semantics (the original's bounding-box crop): the robot-shadow crop removes
`offset_y` / `offset_z` from the far (maximum) y / z edge of the frame's cloud, where the
edge is measured on the depth-truncated cloud *before* the ground is trimmed, i.e. at the
edge of the field of view where the arm's shadow falls, not at the object's own edge; it
never takes more than half the cloud's extent along its axis, so a view of nothing but the
object keeps it. `trim_base` then drops everything less than that height above the
ground plane z = 0.
`manual_offset` widens (or, negative, narrows) the depth truncation `depth_trunc`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from common.geometry import camera_rays, rigid_transform


@dataclass
class FrameCloud:
    """One frame turned into a world-frame cloud, with the counts after each stage."""

    points: np.ndarray  # (N, 3) float32, world frame
    colors: np.ndarray  # (N, 3) uint8
    valid_pixels: int  # pixels with a depth return inside the truncation
    flying_pixels: int  # of those, dropped at depth discontinuities
    dropped: int | None = None  # how many points there were, once they are dropped

    @property
    def count(self) -> int:
        return len(self.points) if self.dropped is None else self.dropped

    @property
    def has_points(self) -> bool:
        return self.dropped is None

    def counted_only(self) -> FrameCloud:
        """Its counts without its points: a capture from one pose merges the frames'
        depths, not their clouds, and needs only the counts for its vote (ten clouds of
        a 10-frame capture are about 70 MB)."""
        return FrameCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                          self.valid_pixels, self.flying_pixels, self.count)


# Pixels within this many rows or columns of a pixel are its neighbourhood for the
# flying-pixel test: two, so that a mixed pixel beside a hole still sees both sides.
FLYING_REACH_PX = 2


def flying_pixel_mask(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """True where a pixel lies more than a third of `jump_m` behind the nearest return
    within FLYING_REACH_PX along its row or column, and that neighbourhood spans a jump
    of more than `jump_m`.

    Stereo and ToF sensors interpolate across an occlusion edge, leaving "flying" points in
    mid-air between foreground and background. Those points, not truly hidden ones, are what
    hidden point removal catches on a single-viewpoint cloud; a per-frame discontinuity mask
    catches them for a few milliseconds instead of seconds. The nearest side of an edge is
    the true edge and stays; the far side next to it and the mixed pixels between go.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    valid = z > 0
    near = np.where(valid, z, np.float32(np.inf))
    far = z.copy()
    returns = near.copy()
    for k in range(1, FLYING_REACH_PX + 1):
        for a, b in (((slice(None), slice(k, None)), (slice(None), slice(None, -k))),
                     ((slice(k, None), slice(None)), (slice(None, -k), slice(None)))):
            np.minimum(near[a], returns[b], out=near[a])
            np.minimum(near[b], returns[a], out=near[b])
            np.maximum(far[a], z[b], out=far[a])
            np.maximum(far[b], z[a], out=far[b])
    return valid & (far - near > jump_m) & (z - near > jump_m / 3.0)


@functools.lru_cache(maxsize=8)
def _rays(K_bytes: bytes, shape: tuple[int, int], distortion_model: str = "none",
          distortion: tuple[float, ...] | None = None) -> np.ndarray:
    """Per-pixel ray directions with unit z in the camera frame, (H * W, 3) float32."""
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    rays = camera_rays(K, shape[1], shape[0], distortion_model,
                       None if distortion is None else np.array(distortion))
    rays.flags.writeable = False
    return rays


def depth_to_points(depth: np.ndarray, K: np.ndarray, depth_scale: float,
                    T_world_camera: np.ndarray, depth_trunc: float,
                    flying_jump_m: float | None = None,
                    color: np.ndarray | None = None, distortion_model: str = "none",
                    distortion: np.ndarray | None = None) -> FrameCloud:
    """Back-project a uint16 depth image (0: no return) into world-frame points, each
    pixel along its ray through the lens distortion (`common.camera.undistort`).

    Depths beyond `depth_trunc` metres are dropped, as are flying pixels when
    `flying_jump_m` is given. Vectorised over the whole image.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {depth.shape}")
    if depth_trunc <= 0:
        raise ValueError(f"depth_trunc must be positive, got {depth_trunc}")
    z = depth.astype(np.float32) * np.float32(depth_scale)
    z[z > depth_trunc] = 0.0
    valid = z > 0
    n_valid = int(np.count_nonzero(valid))
    n_flying = 0
    if flying_jump_m is not None and n_valid:
        flying = flying_pixel_mask(z, flying_jump_m) & valid
        n_flying = int(np.count_nonzero(flying))
        valid &= ~flying
    idx = np.flatnonzero(valid)
    zv = z.ravel()[idx]
    coeffs = None if distortion is None else tuple(float(c) for c in distortion)
    cam = _rays(np.ascontiguousarray(K, dtype=np.float64).tobytes(), depth.shape,
                distortion_model, coeffs)[idx]
    cam *= zv[:, None]
    points = rigid_transform(T_world_camera, cam)
    colors = (color.reshape(-1, 3)[idx] if color is not None
              else np.zeros((len(zv), 3), dtype=np.uint8))
    return FrameCloud(points=points, colors=colors, valid_pixels=n_valid, flying_pixels=n_flying)


SHADOW_SHARE = 0.5  # the most of a cloud's extent a robot-shadow crop may take


def crop_mask(points: np.ndarray, trim_base: float, offset_y: float,
              offset_z: float) -> np.ndarray:
    """Points kept by the ground trim and the robot-shadow crop (see the module docstring)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    y, z = points[:, 1], points[:, 2]
    keep = z >= trim_base
    # a crop takes at most half the cloud's extent: where the view holds nothing but the
    # object (a wall seen from close by, the inside of a roll) it must not remove it
    if offset_y > 0:
        keep &= y <= y.max() - min(offset_y, SHADOW_SHARE * np.ptp(y))
    if offset_z > 0:
        keep &= z <= z.max() - min(offset_z, SHADOW_SHARE * np.ptp(z))
    return keep


def select_by_count_histogram(counts: list[int] | np.ndarray,
                              bins: int | None = None) -> list[int]:
    """Indices of the samples whose point counts fall in the most common histogram bin.

    Alg. 1 step 4: a majority vote that drops samples the sensor got badly (strobe light,
    dropouts). `bins` defaults to ceil(s / 3); ties go to the bin of larger counts, the
    more complete clouds.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.ndim != 1 or len(counts) == 0:
        raise ValueError("need at least one sample count")
    bins = bins if bins is not None else math.ceil(len(counts) / 3)
    if bins < 1:
        raise ValueError(f"bins must be at least 1, got {bins}")
    hist, edges = np.histogram(counts, bins=bins)
    best = len(hist) - 1 - int(np.argmax(hist[::-1]))
    # np.histogram's last bin is closed on the right; the others are half-open.
    which = np.clip(np.searchsorted(edges, counts, side="right") - 1, 0, bins - 1)
    return [int(i) for i in np.flatnonzero(which == best)]


SAME_POSE_M = 1e-4  # frames whose camera poses differ by less are of one viewpoint
SAME_POSE_RAD = 1e-4


def same_pose(poses: list[np.ndarray]) -> bool:
    """True when every T_world_camera is the first's within SAME_POSE_M / SAME_POSE_RAD."""
    first = poses[0]
    for T in poses[1:]:
        if np.linalg.norm(T[:3, 3] - first[:3, 3]) > SAME_POSE_M:
            return False
        cos = (np.trace(first[:3, :3].T @ T[:3, :3]) - 1.0) / 2.0
        if math.acos(max(-1.0, min(1.0, cos))) > SAME_POSE_RAD:
            return False
    return True


def temporal_mean(depths: list[np.ndarray]) -> np.ndarray:
    """Per pixel, the mean depth of the frames with a return there (0: no return), kept
    where at least half of the frames have one. The frames of one capture look from one
    pose with independent noise along each ray: averaging a pixel's depths divides it by
    the square root of their count, where concatenating their points only spreads them
    over more voxel layers."""
    stack = np.stack([np.asarray(d, dtype=np.float32) for d in depths])
    valid = stack > 0
    count = valid.sum(axis=0)
    mean = stack.sum(axis=0) / np.maximum(count, 1)
    return np.where(2 * count >= len(depths), mean, 0.0).astype(np.float32)


def merge_clouds(clouds: list[FrameCloud], kept: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate the kept samples' points and colours."""
    if not kept:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    points = np.concatenate([clouds[i].points for i in kept])
    colors = np.concatenate([clouds[i].colors for i in kept])
    return points, colors
