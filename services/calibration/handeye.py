"""Hand-eye calibration of the eye-in-hand camera: views of a board, AX = XB, residuals.

Plain functions on arrays: `view_poses` places the camera around a board, `detect_board`
finds a ChArUco board in a colour image and its pose (solvePnP with the frame's K),
`solve_hand_eye` solves AX = XB with OpenCV's `calibrateHandEye` for X = T_hand_camera,
and `residuals` says how well one X explains every view: the board is fixed in the base
frame, so T_base_hand_i X T_camera_board_i must be the same pose for every view i; its
spread is the residual (it holds the board pose errors and the arm's, not only X's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.camera import undistort
from common.charuco import BoardSpec, cv2_module, make_board
from common.geometry import transform

METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")  # cv2.CALIB_HAND_EYE_<name>
MIN_CORNERS = 6  # a pose from fewer ChArUco corners is too weak to use
MIN_VIEWS = 3  # AX = XB needs two motions with non-parallel rotation axes


class CalibrationError(RuntimeError):
    """A calibration that cannot be made: too few views of the board, no reachable pose."""


@dataclass
class BoardView:
    corner_ids: np.ndarray  # (M,) ChArUco corner ids
    image_points: np.ndarray  # (M, 2) px
    T_camera_board: np.ndarray  # (4, 4)
    reprojection_px: float  # RMS over the corners


@dataclass
class Residuals:
    position_mm: np.ndarray  # (N,) per view: the board's position off the views' mean
    rotation_deg: np.ndarray  # (N,) and its rotation

    def summary(self) -> dict[str, float]:
        return {"position_rms_mm": float(np.sqrt(np.mean(self.position_mm ** 2))),
                "position_max_mm": float(self.position_mm.max()),
                "rotation_rms_deg": float(np.sqrt(np.mean(self.rotation_deg ** 2))),
                "rotation_max_deg": float(self.rotation_deg.max())}


def view_poses(T_world_board_centre: np.ndarray, n: int, distance_m: float,
               tilts_deg: tuple[float, ...] = (18.0, 28.0, 36.0),
               rolls_deg: tuple[float, ...] = (-35.0, 0.0, 35.0)) -> np.ndarray:
    """(n, 4, 4) camera poses looking at the board centre from `distance_m`.

    `T_world_board_centre`'s z is the board face's normal (towards the camera side).
    Directions go round the normal (azimuths by the golden angle, so any first k of them
    are spread) at the tilts in turn, and each camera is rolled about its optical axis by
    the rolls in turn: AX = XB is determined by rotations about distinct axes, and the
    rotation's error shrinks as the views' rotations differ more."""
    centre = T_world_board_centre[:3, 3]
    R_board = T_world_board_centre[:3, :3]
    i = np.arange(n)
    azimuth = i * np.pi * (3.0 - np.sqrt(5.0))
    tilt = np.radians(np.asarray(tilts_deg))[i % len(tilts_deg)]
    roll = np.radians(np.asarray(rolls_deg))[(i // len(tilts_deg)) % len(rolls_deg)]
    local = np.stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth),
                      np.cos(tilt)], axis=1)
    away = local @ R_board.T  # unit vectors from the centre towards the cameras
    z = -away
    # image x along the board's -y before the roll (the down-looking start poses' camera)
    ref = np.broadcast_to(-R_board[:, 1], z.shape)
    x = ref - np.sum(ref * z, axis=1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)  # columns: the camera axes in the world
    R = R @ Rotation.from_euler("z", roll[:, None]).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = centre + distance_m * away
    return T


def detect_board(rgb: np.ndarray, board: BoardSpec, K: np.ndarray,
                 distortion_model: str = "none",
                 distortion: np.ndarray | None = None) -> BoardView | None:
    """The board's ChArUco corners in an RGB image and its pose in the camera frame
    (planar PnP, refined by Levenberg-Marquardt); None with fewer than MIN_CORNERS.
    The corners are undistorted first as librealsense deprojects (OpenCV has no inverse
    Brown-Conrady model), so the pose is fitted on a pinhole K."""
    cv2 = cv2_module()
    cv_board = make_board(board)
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cv_board).detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    object_points, image_points = cv_board.matchImagePoints(corners, ids)
    if distortion_model != "none":
        pixels = image_points.reshape(-1, 2).astype(float)
        x, y = undistort((pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1],
                         distortion_model, distortion)
        image_points = np.stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]],
                                axis=1).reshape(-1, 1, 2).astype(np.float32)
    dist = np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(object_points, image_points, K, dist,
                                  flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, K, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(object_points, rvec, tvec, K, dist)
    error = projected.reshape(-1, 2) - image_points.reshape(-1, 2)
    return BoardView(ids.ravel(), image_points.reshape(-1, 2),
                     transform(cv2.Rodrigues(rvec)[0], tvec.ravel()),
                     float(np.sqrt(np.mean(np.sum(error ** 2, axis=1)))))


def solve_hand_eye(T_base_hand: np.ndarray, T_camera_board: np.ndarray,
                   method: str = "TSAI") -> np.ndarray:
    """X = T_hand_camera from (N, 4, 4) hand poses in the base frame and board poses in
    the camera frame, by OpenCV's calibrateHandEye (method: one of METHODS)."""
    cv2 = cv2_module()
    if method not in METHODS:
        raise CalibrationError(f"unknown hand-eye method {method!r} (known: "
                               f"{', '.join(METHODS)})")
    if len(T_base_hand) < MIN_VIEWS:
        raise CalibrationError(f"hand-eye calibration needs at least {MIN_VIEWS} views, "
                               f"got {len(T_base_hand)}")
    try:
        # one matrix and one column per view: OpenCV reads an (N, 3, 3) array as one image
        R, t = cv2.calibrateHandEye(list(T_base_hand[:, :3, :3]),
                                    list(T_base_hand[:, :3, 3:]),
                                    list(T_camera_board[:, :3, :3]),
                                    list(T_camera_board[:, :3, 3:]),
                                    method=getattr(cv2, f"CALIB_HAND_EYE_{method}"))
    except cv2.error as exc:
        raise CalibrationError(f"{method}: {str(exc).strip().splitlines()[-1]}") from None
    return transform(R, np.asarray(t).ravel())


def residuals(T_base_hand: np.ndarray, T_camera_board: np.ndarray,
              T_hand_camera: np.ndarray) -> Residuals:
    """Per view, how far the board pose it implies in the base frame lies from the mean
    of all views' (position mm, rotation deg)."""
    T_base_board = T_base_hand @ T_hand_camera @ T_camera_board
    positions = T_base_board[:, :3, 3]
    rotations = Rotation.from_matrix(T_base_board[:, :3, :3])
    mean = rotations.mean()
    return Residuals(np.linalg.norm(positions - positions.mean(axis=0), axis=1) * 1e3,
                     np.degrees((mean.inv() * rotations).magnitude()))


def mount_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Position (mm) and rotation (deg) between two hand-camera transforms."""
    delta = np.linalg.inv(T_a) @ T_b
    return (float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1e3),
            float(np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude())))
