"""Poses and rotations. Transforms are named T_a_b: the pose of frame b in frame a."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from common.camera import undistort


def pose7_to_matrix(pose: np.ndarray) -> np.ndarray:
    """(…, 7) x y z qx qy qz qw -> (…, 4, 4)."""
    pose = np.asarray(pose, dtype=float)
    out = np.zeros(pose.shape[:-1] + (4, 4))
    out[..., :3, :3] = Rotation.from_quat(pose[..., 3:].reshape(-1, 4)).as_matrix().reshape(
        pose.shape[:-1] + (3, 3))
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose7(T: np.ndarray) -> np.ndarray:
    """(…, 4, 4) -> (…, 7) x y z qx qy qz qw, with qw >= 0."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3].reshape(-1, 3, 3)
    q = Rotation.from_matrix(R).as_quat().reshape((*T.shape[:-2], 4))
    q = np.where(q[..., 3:4] < 0, -q, q)
    return np.concatenate([T[..., :3, 3], q], axis=-1)


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF convention (fixed axes x, y, z): R = Rz(yaw) Ry(pitch) Rx(roll), radians."""
    return Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()


def transform(R: npt.ArrayLike | None = None, t: npt.ArrayLike | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def pose_list_to_matrix(pose: list[float], degrees: bool = True) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw] (scene files: degrees) -> 4x4."""
    x, y, z, r, p, yw = pose
    if degrees:
        r, p, yw = np.radians([r, p, yw])
    return transform(rpy_matrix(r, p, yw), np.array([x, y, z]))


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    out: np.ndarray = points @ T[:3, :3].T + T[:3, 3]
    return out


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of the rotation between R_a and R_b (…, 3, 3), in degrees."""
    R = np.swapaxes(R_a, -1, -2) @ R_b
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle: np.ndarray = np.degrees(np.arccos(cos))
    return angle


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between (…, 3) vectors, degrees."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    angle: np.ndarray = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))
    return angle


# Vectorised without BLAS: a matmul here would start OpenBLAS worker threads that spin
# against the services' own threads (measured 5x slower on two cores).


def camera_rays(K: np.ndarray, width: int, height: int, distortion_model: str = "none",
                distortion: np.ndarray | None = None) -> np.ndarray:
    """(H*W, 3) float32 ray directions in the camera frame with z = 1 (row-major pixels),
    through the lens distortion (`common.camera.undistort`) when it has one."""
    v, u = np.mgrid[0:height, 0:width]
    x, y = undistort((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], distortion_model,
                     distortion)
    dirs = np.empty((height * width, 3), dtype=np.float32)
    dirs[:, 0] = x.ravel()
    dirs[:, 1] = y.ravel()
    dirs[:, 2] = 1.0
    return dirs


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N, 3) float32 vectors rotated by R (v @ R.T), elementwise."""
    R = R.astype(np.float32)
    out: np.ndarray = v[:, 0:1] * R[:, 0]
    out += v[:, 1:2] * R[:, 1]
    out += v[:, 2:3] * R[:, 2]
    return out


def rigid_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A 4x4 transform applied to (N, 3) float32 points, elementwise."""
    out = rotate(points, T[:3, :3])
    out += T[:3, 3].astype(np.float32)
    return out
