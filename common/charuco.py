"""ChArUco calibration boards: their geometry, OpenCV board object and printed image.

A board is a chessboard of `squares` = (columns, rows) squares of `square_m`, with an
ArUco marker of `marker_m` from `dictionary` in each white square. Its frame is
OpenCV's: origin at the outer corner of the first square, x along the columns, y along
the rows (down the printed image), z into the board (a camera facing the print looks
along +z). OpenCV (`opencv-python-headless`, the `calibration` extra) is imported only
where a board is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


class BoardError(ValueError):
    """A board that cannot be built (unknown dictionary, markers that do not fit);
    `field` names the BoardSpec field at fault."""

    def __init__(self, message: str, field: str = "dictionary") -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class BoardSpec:
    squares: tuple[int, int] = (7, 5)  # columns, rows
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "5X5_100"  # cv2.aruco.DICT_<name>

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m


def cv2_module() -> Any:
    try:
        import cv2
    except ImportError:
        raise BoardError("calibration boards need OpenCV: pip install "
                         "'surfpath[calibration]' (opencv-python-headless)", "primitive") from None
    return cv2


def make_board(spec: BoardSpec) -> Any:
    """The cv2.aruco.CharucoBoard of a spec."""
    cv2 = cv2_module()
    cols, rows = spec.squares
    if cols < 2 or rows < 2:
        raise BoardError(f"board squares {spec.squares}: need at least 2 x 2", "squares")
    if not 0 < spec.marker_m < spec.square_m:
        raise BoardError(f"board marker_m {spec.marker_m} must be positive and smaller than "
                         f"square_m {spec.square_m}", "marker_m")
    code = getattr(cv2.aruco, f"DICT_{spec.dictionary}", None)
    if code is None:
        known = sorted(n[5:] for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise BoardError(f"unknown ArUco dictionary {spec.dictionary!r} (known: "
                         f"{', '.join(known)})")
    dictionary = cv2.aruco.getPredefinedDictionary(code)
    # ChArUco puts a marker in every other square
    if (cols * rows) // 2 > dictionary.bytesList.shape[0]:
        raise BoardError(f"board of {cols} x {rows} squares needs {(cols * rows) // 2} "
                         f"markers; dictionary {spec.dictionary} has "
                         f"{dictionary.bytesList.shape[0]}", "squares")
    return cv2.aruco.CharucoBoard((cols, rows), spec.square_m, spec.marker_m, dictionary)


def board_texture(spec: BoardSpec, texel_m: float, margin_m: float,
                  blur_m: float) -> np.ndarray:
    """The printed board as a (rows, columns) float32 grey image in 0..1, `texel_m` per
    texel, with a white margin of `margin_m` around it (the quiet zone markers need).
    Blurred by a Gaussian of sigma `blur_m`: a camera sees a print through pixels of
    finite size, and a sharp texture sampled at pixel centres would put every edge on
    the pixel grid, which biases the detected corners."""
    cv2 = cv2_module()
    width_m, height_m = spec.size_m
    size = (round(width_m / texel_m), round(height_m / texel_m))
    margin = round(margin_m / texel_m)
    image = make_board(spec).generateImage(size, marginSize=0, borderBits=1)
    image = cv2.copyMakeBorder(image, margin, margin, margin, margin, cv2.BORDER_CONSTANT,
                               value=255)
    grey = image.astype(np.float32) / 255.0
    if blur_m > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_m / texel_m)
    out: np.ndarray = grey
    return out
