"""The D435 noise model as pure functions over depth images (metres, 0 = no return).

Each part is switchable in `camera.noise` and draws from a seeded numpy Generator:
- depth noise: Gaussian, its per-pixel sigma from `depth_model`: `ahn`, measured on a D435
  by Ahn et al. (UR 2019), growing with depth and with the incidence angle; or `intel`,
  Intel's stereo RMS z^2 * subpixel / (f * baseline), head-on only;
- spatially correlated: stereo matching over a window makes neighbouring pixels err
  together, so the noise is white noise low-passed by a Gaussian of `correlation_px`
  and rescaled to unit variance (the per-pixel sigma is still the model's); it does
  not average away over a voxel of many pixels;
- at depth discontinuities (a neighbour differs by more than `edge_jump_m`): mixed
  ("flying") pixels, a `flying_fraction` of them returning a depth between the near and
  the far side; the others return nothing with `edge_dropout`;
- no return at grazing incidence (angle to the surface normal above `grazing_angle_deg`);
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
from scipy import ndimage

from common.config import NoiseConfig

# A flying pixel mixes both sides with a weight drawn in [FLYING_MIX, 1 - FLYING_MIX]:
# a mixture, never a copy of either side.
FLYING_MIX = 0.1
# The correlated noise pool spans this many images each way; a frame takes a window of
# it at a random offset, so frames are independent unless two offsets nearly coincide.
POOL_SCALE = 2


def depth_rms_m(z_m: np.ndarray | float, focal_px: float, subpixel: float,
                baseline_m: float) -> np.ndarray | float:
    """Intel's RMS depth error of a stereo camera at depth z (all in metres)."""
    return np.square(z_m) * (subpixel / (focal_px * baseline_m))


def incidence_term(cos_incidence: np.ndarray, max_deg: float) -> np.ndarray:
    """theta / (pi/2 - theta)^2 of Ahn et al.'s model (float32), theta = arccos(cos),
    held at its value at `max_deg` beyond (it diverges at grazing incidence)."""
    cap = np.float32(math.cos(math.radians(max_deg)))
    theta = np.clip(cos_incidence, cap, np.float32(1.0)).astype(np.float32, copy=False)
    np.arccos(theta, out=theta)
    rest = np.float32(math.pi / 2) - theta
    np.square(rest, out=rest)
    theta /= rest
    return theta


def depth_sigma_ahn(z_m: np.ndarray, cos_incidence: np.ndarray | None,
                    config: NoiseConfig) -> np.ndarray:
    """Ahn et al.'s D435 depth sigma (m, float32): c0 + c1 z + c2 z^2 + k z^1.5 theta /
    (pi/2 - theta)^2, z in metres and theta the incidence angle; head-on without cos."""
    z = z_m.astype(np.float32, copy=False)
    sigma = z * np.float32(config.sigma_c2_per_m)
    sigma += np.float32(config.sigma_c1)
    sigma *= z
    sigma += np.float32(config.sigma_c0_m)
    if cos_incidence is not None and config.sigma_incidence > 0:
        term = np.sqrt(z)
        term *= z
        term *= incidence_term(cos_incidence, config.sigma_max_incidence_deg)
        term *= np.float32(config.sigma_incidence)
        sigma += term
    return sigma


def correlated_gaussian(rng: np.random.Generator, shape: tuple[int, int],
                        correlation_px: float) -> np.ndarray:
    """Unit-variance Gaussian noise (float32) low-passed by a Gaussian kernel of sigma
    `correlation_px` (0: white); neighbours at lag d correlate by exp(-d^2 / (4 L^2))."""
    white = rng.standard_normal(shape, dtype=np.float32)
    if correlation_px <= 0:
        return white
    field = ndimage.gaussian_filter(white, correlation_px, mode="wrap", output=np.float32)
    # the filtered variance is (sum of the 1-D kernel's squares)^2
    impulse = np.zeros(2 * int(math.ceil(4 * correlation_px)) + 1)
    impulse[len(impulse) // 2] = 1.0
    kernel = ndimage.gaussian_filter1d(impulse, correlation_px, mode="constant")
    field *= np.float32(1.0 / np.square(kernel).sum())
    return field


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


def flying_depths(depth: np.ndarray, pixels: np.ndarray, jump_m: float,
                  weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mixed depths at flat `pixels` of `depth`: near + w (far - near), near and far the
    least and the largest return among the pixel and its 4-neighbours, `weights` w in
    (0, 1). Returns (which of `pixels` lie on a jump of more than `jump_m` between two
    returns, their mixed depths); a pixel beside nothing but no-return has no far side."""
    height, width = depth.shape
    row, col = np.divmod(pixels, width)
    # at the image border the missing neighbour is the pixel itself
    around = depth[np.stack([row, row, row, np.maximum(row - 1, 0),
                             np.minimum(row + 1, height - 1)], axis=1),
                   np.stack([col, np.maximum(col - 1, 0), np.minimum(col + 1, width - 1),
                             col, col], axis=1)]
    near = np.where(around > 0, around, np.inf).min(axis=1)
    far = around.max(axis=1)
    mixed = far - near > jump_m
    return mixed, (near + weights * (far - near))[mixed]


@dataclass
class NoiseReport:
    """What the model did to one frame (pixel counts), for tests and logs."""

    valid_in: int = 0
    edge: int = 0
    flying: int = 0
    grazing: int = 0
    speckle: int = 0
    strobe_lit: bool = False
    strobe_pixels: int = 0
    strobe_dropped: int = 0
    valid_out: int = 0


class NoiseModel:
    """Applies `NoiseConfig` to rendered depth; precomputes what does not change per frame."""

    def __init__(self, config: NoiseConfig, width: int, height: int, focal_px: float):
        self.config = config
        self.focal_px = focal_px
        self.width, self.height = width, height
        self.rms_scale = config.subpixel / (focal_px * config.baseline_m)
        self.lit = lit_region(height, width, config.strobe_lit_fraction)
        self.lit_flat = np.flatnonzero(self.lit)
        self.cos_grazing = math.cos(math.radians(config.grazing_angle_deg))
        self.reseed(config.seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        # Drawing and filtering a frame of noise costs more than the rest of the model;
        # a pool is drawn once and each frame takes a window of it at a random offset.
        self._pool = None
        if self.config.enabled and self.config.depth_noise:
            self._pool = correlated_gaussian(
                self.rng, (POOL_SCALE * self.height, POOL_SCALE * self.width),
                self.config.correlation_px)

    def gaussian(self, shape: tuple[int, int]) -> np.ndarray:
        """Unit-variance noise of `shape` with the configured spatial correlation."""
        pool = self._pool
        if pool is None or shape[0] > pool.shape[0] or shape[1] > pool.shape[1]:
            return correlated_gaussian(self.rng, shape, self.config.correlation_px)
        r = int(self.rng.integers(0, pool.shape[0] - shape[0] + 1))
        c = int(self.rng.integers(0, pool.shape[1] - shape[1] + 1))
        return pool[r:r + shape[0], c:c + shape[1]]

    def sigma(self, depth_m: np.ndarray, cos_incidence: np.ndarray | None) -> np.ndarray:
        """The per-pixel depth sigma (m, float32) of the configured `depth_model`."""
        if self.config.depth_model == "ahn":
            return depth_sigma_ahn(depth_m, cos_incidence, self.config)
        return np.square(depth_m, dtype=np.float32) * np.float32(self.rms_scale)

    def is_lit(self, stamp: float) -> bool:
        c = self.config
        return c.enabled and c.strobe and strobe_lit(stamp, c.strobe_hz, c.strobe_duty)

    def apply(self, depth_m: np.ndarray, cos_incidence: np.ndarray | None,
              stamp: float, sigma: np.ndarray | None = None) -> tuple[np.ndarray, NoiseReport]:
        """Noisy depth (metres, float32, 0 = no return) from the clean render; `sigma`:
        `self.sigma(depth_m, cos_incidence)` computed already (a still camera's)."""
        c = self.config
        report = NoiseReport()
        depth = depth_m.astype(np.float32, copy=True)
        valid = depth > 0
        report.valid_in = int(np.count_nonzero(valid))
        if not c.enabled:
            report.valid_out = report.valid_in
            return depth, report
        drop = np.zeros(depth.shape, dtype=bool)
        flat_drop = drop.reshape(-1)
        flying = flying_depth = None
        if c.edge_dropout or c.flying_fraction > 0:
            edge = np.flatnonzero(discontinuities(depth, c.edge_jump_m))
            report.edge = len(edge)
            if c.flying_fraction > 0:
                picked = edge[self.rng.random(len(edge)) < c.flying_fraction]
                weights = self.rng.uniform(FLYING_MIX, 1.0 - FLYING_MIX, len(picked))
                mixed, flying_depth = flying_depths(depth, picked, c.edge_jump_m,
                                                    weights.astype(np.float32))
                flying = picked[mixed]
                report.flying = len(flying)
            if c.edge_dropout:
                flat_drop[edge] = True
                if flying is not None:
                    flat_drop[flying] = False
        if c.grazing_dropout and cos_incidence is not None:
            grazing = valid & (cos_incidence < self.cos_grazing)
            report.grazing = int(np.count_nonzero(grazing))
            drop |= grazing
        gain = None
        report.strobe_lit = self.is_lit(stamp)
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
        if c.depth_noise:
            sigma = self.sigma(depth, cos_incidence) if sigma is None else sigma.copy()
            if gain is not None:
                sigma *= gain
            sigma *= self.gaussian(depth.shape)
            depth += sigma
        if flying is not None:
            # a mixed pixel's depth comes from matching across the edge, not the surface
            depth.reshape(-1)[flying] = flying_depth
        depth[drop | ~valid] = 0.0
        np.maximum(depth, 0.0, out=depth)
        if c.quantise_mm > 0:
            depth *= np.float32(1000.0 / c.quantise_mm)
            np.rint(depth, out=depth)
            depth *= np.float32(c.quantise_mm / 1000.0)
        report.valid_out = int(np.count_nonzero(depth > 0))
        return depth, report
