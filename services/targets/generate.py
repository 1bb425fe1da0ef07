"""Algorithm 2: camera and TCP poses for the points of ordered surface profiles.

A target's camera looks along the inward normal (Profiles' normals face the camera,
outward from the surface) from `z_offset` out along the normal. Its orientation is the
shortest rotation that turns a reference camera orientation's optical axis onto that
direction (the thesis' axis-angle construction); the roll about the optical axis is then
a smooth function of the normal alone, so it agrees between neighbours within a profile
and between profiles, with no 180 deg flips anywhere except looking straight opposite the
reference (straight up for the default, which no target on an object below the arm asks).
The TCP pose follows through the camera mount: T_world_tcp = T_world_camera @ T_camera_tcp.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.config import PipelineConfig
from common.geometry import matrix_to_pose7, pose7_to_matrix
from common.robot import tcp_camera
from services.targets import filters, ordering

log = logging.getLogger(__name__)

# Camera looking straight down with its image x axis along world -y: the camera of the
# original's down-looking start poses (TCP x along world x, TCP z down).
R_WORLD_CAMERA_DOWN = np.array([[0.0, -1.0, 0.0],
                                [-1.0, 0.0, 0.0],
                                [0.0, 0.0, -1.0]])

ORDERS = ("serpentine", "profile")
STRATEGIES = ("profiles", "views")


class TargetError(ValueError):
    """Profile input that cannot become targets (empty, NaN, zero-length normals)."""


@dataclass(frozen=True)
class TargetParams:
    """The parameters of Algorithm 2 (the thesis' names; defaults are the config's own)."""

    spacing: float = PipelineConfig.spacing
    z_offset: float = PipelineConfig.z_offset
    coord_skip: int = PipelineConfig.coord_skip
    tgt_reverse: bool = PipelineConfig.tgt_reverse
    tgt_final_trim: float = PipelineConfig.tgt_final_trim
    vote_tolerance: float | None = None  # m; None: spacing / 4
    order: str = "serpentine"
    strategy: str = PipelineConfig.strategy
    views_overlap: float = PipelineConfig.views_overlap
    views_grid: float = PipelineConfig.views_grid

    def __post_init__(self) -> None:
        if not self.spacing > 0:
            raise ValueError(f"spacing must be positive, got {self.spacing}")
        if not self.z_offset > 0:
            raise ValueError(f"z_offset must be positive, got {self.z_offset}")
        if self.coord_skip < 0:
            raise ValueError(f"coord_skip must be >= 0, got {self.coord_skip}")
        if self.order not in ORDERS:
            raise ValueError(f"order {self.order!r} is not one of {', '.join(ORDERS)}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy {self.strategy!r} is not one of {', '.join(STRATEGIES)}")
        if not 0.0 <= self.views_overlap < 1.0:
            raise ValueError(f"views_overlap must be in [0, 1), got {self.views_overlap}")
        if not self.views_grid > 0:
            raise ValueError(f"views_grid must be positive, got {self.views_grid}")

    @classmethod
    def from_config(cls, pipeline: PipelineConfig, **overrides: Any) -> TargetParams:
        values = {f.name: getattr(pipeline, f.name) for f in dataclasses.fields(cls)
                  if hasattr(pipeline, f.name)}
        values.update(overrides)
        return cls(**values)

    @property
    def tolerance(self) -> float:
        return self.spacing / 4 if self.vote_tolerance is None else self.vote_tolerance

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["vote_tolerance"] = self.tolerance
        return out


@dataclass
class Targets:
    """An ordered inspection path: per target its camera and TCP pose and its surface point."""

    camera_poses: np.ndarray  # N x 7 world: x y z qx qy qz qw
    tcp_poses: np.ndarray  # N x 7 world
    surface_points: np.ndarray  # N x 3
    normals: np.ndarray  # N x 3 outward unit normals
    profile_ids: np.ndarray  # N int32
    counts: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.camera_poses)

    @classmethod
    def empty(cls) -> Targets:
        return cls(np.zeros((0, 7)), np.zeros((0, 7)), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros(0, dtype=np.int32))

    def take(self, idx: np.ndarray) -> Targets:
        return Targets(self.camera_poses[idx], self.tcp_poses[idx], self.surface_points[idx],
                       self.normals[idx], self.profile_ids[idx], dict(self.counts))

    def concat(self, other: Targets) -> Targets:
        return Targets(*(np.concatenate([getattr(self, n), getattr(other, n)])
                         for n in ("camera_poses", "tcp_poses", "surface_points", "normals",
                                   "profile_ids")))

    @property
    def path_length_m(self) -> float:
        return ordering.path_length(self.camera_poses[:, :3])


def check_profile_input(points: np.ndarray, normals: np.ndarray,
                        profile_ids: np.ndarray) -> np.ndarray:
    """Validate profile arrays; returns the unit normals. Raises TargetError naming the fault."""
    points = np.asarray(points, dtype=float)
    normals = np.asarray(normals, dtype=float)
    profile_ids = np.asarray(profile_ids)
    if points.ndim != 2 or points.shape[1] != 3:
        raise TargetError(f"points: shape {points.shape} is not N x 3")
    if normals.shape != points.shape:
        raise TargetError(f"normals: shape {normals.shape} does not match points {points.shape}")
    if profile_ids.shape != (len(points),):
        raise TargetError(f"profile_ids: shape {profile_ids.shape} is not ({len(points)},)")
    if len(points) == 0:
        raise TargetError("profiles are empty: no profile points to make targets from")
    for name, arr in (("points", points), ("normals", normals)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if len(bad):
            raise TargetError(f"{name}: {len(bad)} rows contain NaN or infinite values "
                              f"(first: row {bad[0]})")
    length = np.linalg.norm(normals, axis=1)
    bad = np.flatnonzero(length < 1e-9)
    if len(bad):
        raise TargetError(f"normals: {len(bad)} have zero length (first: row {bad[0]})")
    return normals / length[:, None]


def camera_rotations(normals: np.ndarray,
                     R_reference: np.ndarray = R_WORLD_CAMERA_DOWN) -> np.ndarray:
    """N x 3 x 3 camera orientations whose optical (z) axis is -normal (unit normals in).

    Each is the shortest rotation taking the reference optical axis onto -normal, applied
    to the reference orientation (Rodrigues, vectorised).
    """
    z = -np.asarray(normals, dtype=float)
    z0 = R_reference[:, 2]
    v = np.cross(z0, z)
    c = z @ z0
    vx = np.zeros((len(z), 3, 3))
    vx[:, 0, 1], vx[:, 0, 2], vx[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    vx[:, 1, 0], vx[:, 2, 0], vx[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    opposite = c < -1.0 + 1e-9
    scale = np.where(opposite, 0.0, 1.0 / np.where(opposite, 1.0, 1.0 + c))
    R_min = np.eye(3) + vx + (vx @ vx) * scale[:, None, None]
    # exactly opposite: half a turn about the reference image x axis
    x0 = R_reference[:, 0]
    R_min[opposite] = 2.0 * np.outer(x0, x0) - np.eye(3)
    return R_min @ R_reference


def camera_transforms(points: np.ndarray, normals: np.ndarray, z_offset: float,
                      R_reference: np.ndarray = R_WORLD_CAMERA_DOWN) -> np.ndarray:
    """N x 4 x 4 T_world_camera: `z_offset` out along each unit normal, looking back at it."""
    T = np.zeros((len(points), 4, 4))
    T[:, :3, :3] = camera_rotations(normals, R_reference)
    T[:, :3, 3] = points + z_offset * normals
    T[:, 3, 3] = 1.0
    return T


def tcp_from_camera(T_world_camera: np.ndarray) -> np.ndarray:
    """T_world_tcp = T_world_camera @ inv(T_tcp_camera) (the selected mount), for
    (..., 4, 4)."""
    out: np.ndarray = T_world_camera @ np.linalg.inv(tcp_camera())
    return out


def camera_from_tcp(T_world_tcp: np.ndarray) -> np.ndarray:
    out: np.ndarray = T_world_tcp @ tcp_camera()
    return out


def plan_targets(points: np.ndarray, normals: np.ndarray, profile_ids: np.ndarray,
                 params: TargetParams = TargetParams(),
                 R_reference: np.ndarray = R_WORLD_CAMERA_DOWN) -> Targets:
    """Algorithm 2 over all profiles: filters, order, reverse, standoff, mount, coord_skip.

    Points of a profile are taken in their given order; profiles in ascending id (the
    sweep order). Per profile: anomaly vote, `tgt_final_trim`, every (coord_skip + 1)-th
    point kept, and points closer than 2 x spacing to the previous kept one dropped. Then
    the profiles are ordered (serpentine or profile by profile) and the whole path
    reversed if `tgt_reverse`. The close filter runs after coord_skip:
    on profiles resampled at `spacing` it would otherwise drop every other point before
    the skip, giving a third of the thesis' target counts (its tables 5.1-5.3: 25-28
    profile points give 8-11 targets). Returns an empty `Targets` if nothing is left.
    """
    t0 = time.perf_counter()
    unit = check_profile_input(points, normals, profile_ids)
    points = np.asarray(points, dtype=float)
    profile_ids = np.asarray(profile_ids, dtype=np.int32)
    counts = {"profile_points": len(points), "removed_anomaly": 0, "removed_trim": 0,
              "removed_close": 0, "removed_skip": 0}
    kept: list[np.ndarray] = []
    for pid in np.unique(profile_ids):
        idx = np.flatnonzero(profile_ids == pid)
        n = len(idx)
        idx = idx[filters.filter_anomalies(points[idx], params.tolerance)]
        counts["removed_anomaly"] += n - len(idx)
        n = len(idx)
        idx = idx[filters.filter_final_trim(points[idx], params.tgt_final_trim)]
        counts["removed_trim"] += n - len(idx)
        n = len(idx)
        idx = idx[filters.skip_coords(len(idx), params.coord_skip)]
        counts["removed_skip"] += n - len(idx)
        n = len(idx)
        idx = idx[filters.filter_close(points[idx], 2.0 * params.spacing)]
        counts["removed_close"] += n - len(idx)
        kept.append(idx)
    if params.order == "serpentine":
        kept = ordering.serpentine(kept, points)
    else:
        kept = [idx for idx in kept if len(idx)]
    if params.tgt_reverse:
        kept = [idx[::-1] for idx in kept[::-1]]
    order = np.concatenate(kept) if kept else np.zeros(0, dtype=int)
    counts["targets"] = len(order)
    if len(order) == 0:
        out = Targets.empty()
        out.counts = counts
        return out
    T_cam = camera_transforms(points[order], unit[order], params.z_offset, R_reference)
    out = Targets(matrix_to_pose7(T_cam), matrix_to_pose7(tcp_from_camera(T_cam)),
                  points[order], unit[order], profile_ids[order], counts)
    log.debug("%d profile points -> %d targets in %.1f ms (%s)", len(points), len(out),
              1e3 * (time.perf_counter() - t0), counts)
    return out


def targets_from_camera_poses(camera_poses: np.ndarray, z_offset: float,
                              profile_ids: np.ndarray | None = None) -> Targets:
    """Targets from camera poses alone: surface points estimated `z_offset` down the axis."""
    T_cam = pose7_to_matrix(camera_poses)
    normals = -T_cam[:, :3, 2]
    points = T_cam[:, :3, 3] - z_offset * normals
    ids = np.zeros(len(T_cam), dtype=np.int32) if profile_ids is None else profile_ids
    return Targets(matrix_to_pose7(T_cam), matrix_to_pose7(tcp_from_camera(T_cam)), points,
                   normals, np.asarray(ids, dtype=np.int32))


def stitch_targets(previous: Targets, new: Targets) -> Targets:
    """Auto mode: append a new iteration's path, started at its target nearest the last one."""
    if len(previous) == 0:
        return new
    order = ordering.stitch_order(previous.camera_poses[-1, :3], new.camera_poses[:, :3])
    new = new.take(order)
    # an iteration's profiles are new profiles of the joint path: keep their ids distinct
    new.profile_ids = (new.profile_ids + int(previous.profile_ids.max()) + 1).astype(np.int32)
    return previous.concat(new)
