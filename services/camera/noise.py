"""The D435 noise model as pure functions over depth images (metres, 0 = no return).

Each part is switchable in `camera.noise` and draws from a seeded numpy Generator:
- depth noise: Gaussian with Intel's stereo RMS, rms = z^2 * subpixel / (f * baseline);
- no return at depth discontinuities (a neighbour differs by more than `edge_jump_m`)
  and at grazing incidence (angle to the surface normal above `grazing_angle_deg`);
- speckle: a random fraction of pixels drops out;
- quantisation to `quantise_mm`;
- an ambient strobe of `strobe_hz` and `strobe_duty`: while lit, it lights a central
  region holding `strobe_lit_fraction` of the image, where `strobe_drop_fraction` of the
  returns drop and the noise grows by `strobe_noise_gain` (stereo matching fails in glare).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import NoiseConfig


def depth_rms_m(z_m: np.ndarray | float, focal_px: float, subpixel: float,
                baseline_m: float) -> np.ndarray | float:
    """Intel's RMS depth error of a stereo camera at depth z (all in metres)."""
    return np.square(z_m) * (subpixel / (focal_px * baseline_m))


def strobe_lit(stamp: float, hz: float, duty: float) -> bool:
    """Whether the strobe is on at time `stamp` (s): lit for the first `duty` of each period."""
    phase = math.fmod(stamp * hz, 1.0)
    return phase < duty


def lit_region(height: int, width: int, fraction: float) -> np.ndarray:
    """The pixels a strobe lights: the `fraction` of the image nearest its centre."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    r = np.hypot((u - (width - 1) / 2) / width, (v - (height - 1) / 2) / height).ravel()
    count = int(round(fraction * r.size))
    mask = np.zeros(r.size, dtype=bool)
    if count:
        mask[np.argpartition(r, count - 1)[:count]] = True
    return mask.reshape(height, width)


def discontinuities(depth: np.ndarray, jump_m: float) -> np.ndarray:
    """Pixels with a 4-neighbour whose depth differs by more than `jump_m`, or which has no
    return while this pixel has one (the silhouette of an object against nothing)."""
    d = depth
    out = np.zeros(d.shape, dtype=bool)
    dx = np.abs(d[:, 1:] - d[:, :-1]) > jump_m
    dy = np.abs(d[1:, :] - d[:-1, :]) > jump_m
    out[:, 1:] |= dx
    out[:, :-1] |= dx
    out[1:, :] |= dy
    out[:-1, :] |= dy
    return out & (d > 0)


@dataclass
class NoiseReport:
    """What the model did to one frame (pixel counts), for tests and logs."""

    valid_in: int = 0
    edge: int = 0
    grazing: int = 0
    speckle: int = 0
    strobe_lit: bool = False
    strobe_pixels: int = 0
    strobe_dropped: int = 0
    valid_out: int = 0


GAUSS_POOL_FRAMES = 8


class NoiseModel:
    """Applies `NoiseConfig` to rendered depth; precomputes what does not change per frame."""

    def __init__(self, config: NoiseConfig, width: int, height: int, focal_px: float):
        self.config = config
        self.focal_px = focal_px
        self.size = width * height
        self.reseed(config.seed)
        self.rms_scale = config.subpixel / (focal_px * config.baseline_m)
        self.lit = lit_region(height, width, config.strobe_lit_fraction)
        self.lit_flat = np.flatnonzero(self.lit)
        self.cos_grazing = math.cos(math.radians(config.grazing_angle_deg))

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        # Drawing 300k normals costs 3 ms a frame, a tenth of the frame budget; each frame
        # takes a window at a random offset of a pool drawn once instead, so a pixel's
        # noise is still independent from frame to frame.
        self._gauss = self.rng.standard_normal(GAUSS_POOL_FRAMES * self.size, dtype=np.float32)

    def gaussian(self, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        if n > self.size:
            return self.rng.standard_normal(shape, dtype=np.float32)
        start = int(self.rng.integers(0, len(self._gauss) - n + 1))
        return self._gauss[start:start + n].reshape(shape)

    def is_lit(self, stamp: float) -> bool:
        c = self.config
        return c.enabled and c.strobe and strobe_lit(stamp, c.strobe_hz, c.strobe_duty)

    def apply(self, depth_m: np.ndarray, cos_incidence: np.ndarray | None,
              stamp: float) -> tuple[np.ndarray, NoiseReport]:
        """Noisy depth (metres, float32, 0 = no return) from the clean render."""
        c = self.config
        report = NoiseReport()
        depth = depth_m.astype(np.float32, copy=True)
        valid = depth > 0
        report.valid_in = int(np.count_nonzero(valid))
        if not c.enabled:
            report.valid_out = report.valid_in
            return depth, report
        drop = np.zeros(depth.shape, dtype=bool)
        if c.edge_dropout:
            edge = discontinuities(depth, c.edge_jump_m)
            report.edge = int(np.count_nonzero(edge))
            drop |= edge
        if c.grazing_dropout and cos_incidence is not None:
            grazing = valid & (cos_incidence < self.cos_grazing)
            report.grazing = int(np.count_nonzero(grazing))
            drop |= grazing
        gain = None
        report.strobe_lit = self.is_lit(stamp)
        flat_drop = drop.reshape(-1)
        if report.strobe_lit:
            lit = self.lit_flat[valid.reshape(-1)[self.lit_flat] & ~flat_drop[self.lit_flat]]
            report.strobe_pixels = len(lit)
            strobe_drop = lit[self.rng.random(len(lit), dtype=np.float32)
                              < c.strobe_drop_fraction]
            report.strobe_dropped = len(strobe_drop)
            flat_drop[strobe_drop] = True
            gain = np.where(self.lit, np.float32(c.strobe_noise_gain), np.float32(1.0))
        if c.speckle_fraction > 0:
            # as many dropouts as a per-pixel coin would give, without a coin per pixel
            count = self.rng.binomial(depth.size, c.speckle_fraction)
            speckle = self.rng.integers(0, depth.size, size=count)
            report.speckle = int(np.count_nonzero(valid.reshape(-1)[speckle]
                                                  & ~flat_drop[speckle]))
            flat_drop[speckle] = True
        if c.depth_noise and c.subpixel > 0:
            sigma = np.square(depth) * np.float32(self.rms_scale)
            if gain is not None:
                sigma *= gain
            depth += self.gaussian(depth.shape) * sigma
        depth[drop | ~valid] = 0.0
        np.maximum(depth, 0.0, out=depth)
        if c.quantise_mm > 0:
            step = np.float32(c.quantise_mm / 1000.0)
            depth = np.round(depth / step) * step
        report.valid_out = int(np.count_nonzero(depth > 0))
        return depth, report
