"""The named camera models and their intrinsics, defined once for every user.

`camera.model` picks how the focal length follows from the image size; the principal
point is the image centre and pixels are square:
- `d435`: the real D435's colour stream, the one depth is aligned to. Its modes are
  scalings of the 1920x1080 sensor cropped to the mode's aspect, so fx scales with the
  image height: 615 px at 480 rows, about 55 deg horizontal field of view at 640x480.
- `thesis`: the thesis' simulated (Gazebo) camera, 69.4 deg horizontal field of view.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from common.config import CameraConfig

D435_FX_AT_480_PX = 615.0  # colour fx of the D435 in its 640x480 mode (px)
THESIS_HFOV_DEG = 69.4


def _d435_fx(width: int, height: int) -> float:
    return D435_FX_AT_480_PX * height / 480.0


def _thesis_fx(width: int, height: int) -> float:
    return (width / 2.0) / math.tan(math.radians(THESIS_HFOV_DEG) / 2.0)


# name -> fx (px) from the image width and height
CAMERA_MODELS: dict[str, Callable[[int, int], float]] = {"d435": _d435_fx,
                                                         "thesis": _thesis_fx}


def intrinsics(camera: CameraConfig) -> tuple[np.ndarray, int, int]:
    """(K, width, height) of the configured camera model at the configured image size."""
    try:
        focal = CAMERA_MODELS[camera.model]
    except KeyError:
        raise ValueError(f"camera.model: {camera.model!r} is not one of "
                         f"{', '.join(CAMERA_MODELS)}") from None
    width, height = camera.width, camera.height
    fx = focal(width, height)
    K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0],
                  [0.0, 0.0, 1.0]])
    return K, width, height


def hfov_deg(K: np.ndarray, width: int) -> float:
    """Horizontal field of view of a pinhole K over `width` pixels."""
    return math.degrees(2.0 * math.atan(width / 2.0 / K[0, 0]))


# Lens distortion as librealsense 2.5x applies it (five coefficients k1 k2 p1 p2 k3): each
# model is a polynomial from a ray's normalised coordinates to its pixel's, inverted
# iteratively for deprojection. "brown_conrady" applies the tangential terms to the
# undistorted coordinates, "inverse_brown_conrady" (a D400 colour stream's) to the radially
# scaled ones.
DISTORTION_MODELS = ("none", "brown_conrady", "inverse_brown_conrady")
UNDISTORT_ITERATIONS = 10  # librealsense's


def check_distortion(model: str, coeffs: np.ndarray | None) -> None:
    """A distortion surfpath can apply, or a ValueError naming what is wrong."""
    if model not in DISTORTION_MODELS:
        raise ValueError(f"distortion model {model!r} is not one of "
                         f"{', '.join(DISTORTION_MODELS)}")
    if model != "none" and (coeffs is None or np.shape(coeffs) != (5,)):
        raise ValueError(f"distortion model {model} needs 5 coefficients (k1 k2 p1 p2 k3), "
                         f"got {None if coeffs is None else np.shape(coeffs)}")


def _radial(r2: np.ndarray, c: np.ndarray) -> np.ndarray:
    radial: np.ndarray = 1.0 + r2 * (c[0] + r2 * (c[1] + r2 * c[4]))
    return radial


def _tangential(x: np.ndarray, y: np.ndarray, r2: np.ndarray, c: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    return (2.0 * c[2] * x * y + c[3] * (r2 + 2.0 * x * x),
            2.0 * c[3] * x * y + c[2] * (r2 + 2.0 * y * y))


def distort(x: np.ndarray, y: np.ndarray, model: str, coeffs: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray]:
    """A ray's normalised coordinates (x / z, y / z) -> its pixel's ((u - cx) / fx,
    (v - cy) / fy), as librealsense projects."""
    check_distortion(model, coeffs)
    if model == "none":
        return x, y
    c = np.asarray(coeffs, dtype=np.float64)
    r2 = x * x + y * y
    f = _radial(r2, c)
    if model == "inverse_brown_conrady":
        x, y = x * f, y * f
        tx, ty = _tangential(x, y, r2, c)
        return x + tx, y + ty
    tx, ty = _tangential(x, y, r2, c)
    return x * f + tx, y * f + ty


def undistort(x: np.ndarray, y: np.ndarray, model: str, coeffs: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of `distort`, by librealsense's fixed-point iteration: a pixel's
    normalised coordinates -> its ray's."""
    check_distortion(model, coeffs)
    if model == "none":
        return x, y
    c = np.asarray(coeffs, dtype=np.float64)
    ux, uy = x, y
    for _ in range(UNDISTORT_ITERATIONS):
        r2 = ux * ux + uy * uy
        inverse_radial = 1.0 / _radial(r2, c)
        if model == "inverse_brown_conrady":  # tangential terms of the scaled coordinates
            tx, ty = _tangential(ux / inverse_radial, uy / inverse_radial, r2, c)
        else:
            tx, ty = _tangential(ux, uy, r2, c)
        ux, uy = (x - tx) * inverse_radial, (y - ty) * inverse_radial
    return ux, uy
