"""The simulated eye-in-hand D435: ray casting a scene with open3d, plus the noise model.

Depth is aligned to colour, so both images come from the colour optical frame
(`common.robot.CAMERA_FRAME`), posed by Panda forward kinematics. Rays are precomputed in
the camera frame with unit z, so a hit distance is directly the pixel's depth. The hand
and link7 are rigid with the camera: their occlusion is cast once at start-up. Links 0..6
move relative to the camera; they are cast only on frames where their bounding sphere
meets the view frustum. A RaycastingScene is not thread-safe: one SimulatedCamera is used
by one thread at a time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from common.camera import intrinsics
from common.config import CameraConfig, ConfigError, NoiseConfig, build, to_dict
from common.geometry import camera_rays, rotate
from common.messages import CameraInfo, RgbdFrame
from common.robot import CAMERA_FRAME, PandaModel, collision_meshes, hand_camera, selected_mount
from common.scene import Scene, Texture
from services.camera.noise import NoiseModel, NoiseReport

DEPTH_SCALE = 0.001  # metres per depth unit: uint16 millimetres
INVALID_ID = o3d.t.geometry.RaycastingScene.INVALID_ID
RIGID_LINKS = ("panda_link7", "panda_hand")  # fixed to the camera through the flange
ROBOT_COLOR = (0.92, 0.92, 0.92)
AMBIENT = 0.25
BACKGROUND = np.array([18, 18, 24], dtype=np.uint8)
LEVELS = 256  # shading levels of the colour lookup, from cos of incidence 0 to 1
PLANE_TOL_M = 2e-4  # adaptive casting: corner samples this close to one plane are a plane


def noise_config(camera: CameraConfig, overrides: dict) -> NoiseConfig:
    """The camera's noise settings with a scene's overrides applied (and range-checked)."""
    if not overrides:
        return camera.noise
    merged = {**to_dict(camera.noise), **overrides}
    try:
        return build(NoiseConfig, merged, "camera.noise")
    except ConfigError as exc:
        raise ValueError(f"scene noise overrides: {exc}") from None


@dataclass
class _Link:
    name: str
    raycast: o3d.t.geometry.RaycastingScene  # the link's collision mesh, in its frame
    centre: np.ndarray  # bounding sphere in the link frame
    radius: float


@dataclass
class _CleanRender:
    """What a pose renders to before the noise, for the next frame from the same pose."""

    key: tuple[bytes, bytes | None]  # the camera pose's and the joints' bytes
    t: np.ndarray  # (H*W,) hit distance along each unit-z ray: the depth, inf: none
    cos: np.ndarray  # (H*W,) cos of incidence
    albedo_idx: np.ndarray  # (H*W,) colour row: a scene object, no return or the robot
    depth_m: np.ndarray  # (H, W) float32 within the depth range, 0: no return
    cast_ms: float  # what casting the scene and the arm took
    links_ms: float
    links_cast: list[str]
    adaptive_cast: int
    colors: dict[bool, np.ndarray] = field(default_factory=dict)  # by strobe lit
    sigma: np.ndarray | None = None  # (H, W) the depth noise's sigma before the strobe


@dataclass
class RenderStats:
    """Timings (ms) and counts of the last frame."""

    cast_ms: float = 0.0
    links_ms: float = 0.0
    shade_ms: float = 0.0
    noise_ms: float = 0.0
    total_ms: float = 0.0
    reused: bool = False  # the pose had not changed: the last frame's render, fresh noise
    adaptive_cast: int = 0  # in-between pixels cast individually (adaptive mode)
    links_cast: list[str] = field(default_factory=list)
    noise: NoiseReport = field(default_factory=NoiseReport)


class SimulatedCamera:
    """Renders RgbdFrames of a scene from a Panda joint state or a camera pose."""

    model_name = "Intel RealSense D435 (simulated)"

    def __init__(self, scene: Scene, camera: CameraConfig, occlude_robot: bool = True,
                 nthreads: int = 1, adaptive: bool = True,
                 camera_mount: tuple[float, ...] | None = None):
        self.scene = scene
        self.camera = camera
        # the mount the frames are rendered from (default: the selected one); another
        # simulates a camera whose true mount differs from the configured one: its frames
        # are then posed with the configured mount, as a real camera's are
        self.camera_mount = selected_mount() if camera_mount is None else tuple(camera_mount)
        self._posed_by: PandaModel | None = None
        self.K, self.width, self.height = intrinsics(camera)
        self.nthreads = nthreads
        self.occlude_robot = occlude_robot
        # the last pose's render: a still arm sees the same scene, only the noise is new
        self._clean: _CleanRender | None = None
        self.noise = NoiseModel(noise_config(camera, scene.noise), self.width, self.height,
                                float(self.K[0, 0]))
        self.stats = RenderStats()
        # a distorted lens: each pixel's ray bends as the frame's distortion says
        self.distortion_model = camera.sim_distortion_model
        self.distortion = (np.array(camera.sim_distortion, dtype=float)
                           if camera.sim_distortion else None)
        lens = (self.distortion_model, self.distortion)
        self._dirs = camera_rays(self.K, self.width, self.height, *lens)
        self._dir_norm = np.linalg.norm(self._dirs, axis=1)
        self.adaptive = adaptive
        # Adaptive casting: rays on every 2nd pixel of a padded grid; the pixels between
        # are cast only where the corner samples do not lie on one plane of one geometry.
        self._gh, self._gw = self.height // 2 + 1, self.width // 2 + 1
        self._ph, self._pw = 2 * self._gh - 1, 2 * self._gw - 1
        padded = camera_rays(self.K, self._pw, self._ph, *lens).reshape(self._ph, self._pw, 3)
        self._padded_dirs = padded.reshape(-1, 3)
        self._grid_dirs = np.ascontiguousarray(padded[0::2, 0::2])
        self._grid_norm = np.linalg.norm(self._grid_dirs, axis=2)
        self._grid_rays = np.empty((self._gh * self._gw, 6), dtype=np.float32)
        self._cells = np.arange((self._gh - 1) * (self._gw - 1)).reshape(self._gh - 1,
                                                                          self._gw - 1)
        self._raycast = o3d.t.geometry.RaycastingScene()
        colors = []
        self._textures: list[tuple[int, Texture]] = []  # (geometry id, texture)
        for obj in scene.objects:
            gid = self._raycast.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj.mesh))
            colors.append(obj.color)
            if obj.texture is not None:
                self._textures.append((gid, obj.texture))
        # colour lookup [geometry row, light level] -> rgb; rows: scene objects, no
        # return, robot
        self._background_id = len(colors)
        self._robot_id = len(colors) + 1
        albedo = np.array(colors + [(0, 0, 0), ROBOT_COLOR], dtype=np.float32)
        light = AMBIENT + (1.0 - AMBIENT) * np.linspace(0.0, 1.0, LEVELS, dtype=np.float32)
        shaded = albedo[:, None, :] * light[None, :, None]
        lut = (shaded * 255.0).astype(np.uint8)
        lut_lit = (np.minimum(shaded * 1.6 + 0.15, 1.0) * 255.0).astype(np.uint8)
        lut[self._background_id] = BACKGROUND
        lut_lit[self._background_id] = BACKGROUND
        self._lut, self._lut_lit = lut.reshape(-1, 3), lut_lit.reshape(-1, 3)
        # the view's half angles from its outermost rays (a distorted lens bends them)
        half_h = math.atan(float(np.abs(self._dirs[:, 0]).max()) + 0.5 / self.K[0, 0])
        half_v = math.atan(float(np.abs(self._dirs[:, 1]).max()) + 0.5 / self.K[1, 1])
        # how far the lens moves a pixel from where a pinhole would put its ray
        v, u = np.divmod(np.arange(self.width * self.height), self.width)
        # (a pinhole's: float32 rays, 1e-5 px, not a pixel)
        self._lens_margin_px = int(math.ceil(-1e-3 + max(
            float(np.abs(self.K[0, 0] * self._dirs[:, 0] + self.K[0, 2] - u).max()),
            float(np.abs(self.K[1, 1] * self._dirs[:, 1] + self.K[1, 2] - v).max()))))
        # frustum side planes as unit normals (camera frame): outside when n . p > 0
        self._planes = np.array([[math.cos(half_h), 0, -math.sin(half_h)],
                                 [-math.cos(half_h), 0, -math.sin(half_h)],
                                 [0, math.cos(half_v), -math.sin(half_v)],
                                 [0, -math.cos(half_v), -math.sin(half_v)]])
        self._model: PandaModel | None = None
        self._links: list[_Link] = []
        self._hand_t = None
        self._hand_cos = None
        if occlude_robot:
            self._load_robot()

    # ----------------------------------------------------------------------------------
    def _load_robot(self) -> None:
        rigid: list[o3d.geometry.TriangleMesh] = []
        T_camera_hand = np.linalg.inv(hand_camera(self.camera_mount))
        # link7 in the hand frame: the flange offset and the hand's -45 deg about z
        model = self.panda()
        model.set_q(np.zeros(7))
        T_hand_world = np.linalg.inv(model.T_world("panda_hand"))
        for lm in collision_meshes():
            mesh = o3d.io.read_triangle_mesh(str(lm.path))
            mesh.transform(lm.T_link_mesh)
            if lm.link in RIGID_LINKS:
                T_hand_link = T_hand_world @ model.T_world(lm.link)
                rigid.append(mesh.transform(T_camera_hand @ T_hand_link))
                continue
            v = np.asarray(mesh.vertices)
            centre = (v.min(0) + v.max(0)) / 2
            raycast = o3d.t.geometry.RaycastingScene()
            raycast.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
            self._links.append(_Link(lm.link, raycast, centre,
                                     float(np.linalg.norm(v - centre, axis=1).max())))
        # The rigid part sees the same rays every frame: cast once, in the camera frame.
        hand = o3d.t.geometry.RaycastingScene()
        for mesh in rigid:
            hand.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        rays = np.concatenate([np.zeros_like(self._dirs), self._dirs], axis=1)
        ans = hand.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = ans["t_hit"].numpy().copy()
        n = ans["primitive_normals"].numpy()
        self._hand_t = t
        self._hand_pixels = np.flatnonzero(np.isfinite(t))
        self._hand_cos = np.abs(np.einsum("ij,ij->i", n, self._dirs)) / self._dir_norm

    @property
    def noise(self) -> NoiseModel:
        return self._noise

    @noise.setter
    def noise(self, model: NoiseModel) -> None:
        """Another noise model (the evaluation's seeds) also lights another strobe region,
        which the kept render's colours were shaded with: it is rendered anew."""
        self._noise = model
        self._clean = None

    def panda(self) -> PandaModel:
        if self._model is None:
            self._model = PandaModel(camera_mount=self.camera_mount)
        return self._model

    def info(self) -> CameraInfo:
        c = self.camera
        return CameraInfo(camera_id=c.camera_id, model=self.model_name, width=self.width,
                          height=self.height, K=self.K, depth_scale=DEPTH_SCALE, fps=c.fps,
                          depth_min_m=c.depth_min_m, depth_max_m=c.depth_max_m,
                          T_hand_camera=hand_camera())

    def camera_pose(self, q: np.ndarray) -> np.ndarray:
        """The pose the frames at `q` are posed with: the configured mount's."""
        if self.camera_mount == selected_mount():
            return self.panda().fk(np.asarray(q, dtype=float), CAMERA_FRAME)
        if self._posed_by is None:
            self._posed_by = PandaModel()
        return self._posed_by.fk(np.asarray(q, dtype=float), CAMERA_FRAME)

    def render(self, q: np.ndarray, seq: int = 0, stamp: float | None = None) -> RgbdFrame:
        """The frame seen with the arm at joint positions `q` (7 values, rad)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (7,) or not np.isfinite(q).all():
            raise ValueError(f"q: expected 7 finite joint positions, got shape {q.shape}")
        frame = self.render_at(self.panda().fk(q, CAMERA_FRAME), seq=seq, stamp=stamp, q=q)
        frame.T_world_camera = self.camera_pose(q)
        return frame

    def render_at(self, T_world_camera: np.ndarray, seq: int = 0, stamp: float | None = None,
                  q: np.ndarray | None = None) -> RgbdFrame:
        """The frame seen from camera pose `T_world_camera`; with `q`, the arm's links
        (not only the hand) occlude too."""
        t0 = time.perf_counter()
        stamp = time.time() if stamp is None else float(stamp)
        T = np.asarray(T_world_camera, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_world_camera: expected a finite 4x4 matrix, got {T.shape}")
        key = (T.tobytes(), None if q is None else np.asarray(q, dtype=float).tobytes())
        clean = self._clean
        reused = clean is not None and clean.key == key
        if clean is None or not reused:
            clean = self._clean = self._render_clean(T, q, key)
        t1 = time.perf_counter()
        lit = self.noise.is_lit(stamp)
        color = clean.colors.get(lit)
        if color is None:
            color = clean.colors[lit] = self._shade(clean, lit, T)
        color = color.copy()  # the frame's own: its reader may change it
        t2 = time.perf_counter()
        cos = clean.cos.reshape(self.height, self.width)
        noise = self.noise.config
        if clean.sigma is None and noise.enabled and noise.depth_noise:
            clean.sigma = self.noise.sigma(clean.depth_m, cos)  # the pose's, like its cast
        noisy, report = self.noise.apply(clean.depth_m, cos, stamp, clean.sigma)
        depth = np.round(noisy * (1.0 / DEPTH_SCALE)).astype(np.uint16)
        t3 = time.perf_counter()
        cast = (0.0, 0.0) if reused else (clean.cast_ms, clean.links_ms)
        self.stats = RenderStats(cast_ms=cast[0], links_ms=cast[1],
                                 shade_ms=(t2 - t1) * 1e3, noise_ms=(t3 - t2) * 1e3,
                                 total_ms=(t3 - t0) * 1e3, reused=reused,
                                 adaptive_cast=0 if reused else clean.adaptive_cast,
                                 links_cast=[] if reused else clean.links_cast, noise=report)
        c = self.camera
        return RgbdFrame(camera_id=c.camera_id, seq=seq, stamp=stamp, width=self.width,
                         height=self.height, K=self.K, depth=depth, depth_scale=DEPTH_SCALE,
                         color=color, T_world_camera=T,
                         distortion_model=self.distortion_model, distortion=self.distortion)

    def _render_clean(self, T: np.ndarray, q: np.ndarray | None,
                      key: tuple[bytes, bytes | None]) -> _CleanRender:
        """Cast the scene and the arm from pose `T`: depth, incidence and what each pixel
        sees, before the noise."""
        t0 = time.perf_counter()
        self._adaptive_cast = 0
        if self.adaptive:
            t, cos, gid = self._cast_adaptive(T)
        else:
            t, cos, gid = self._cast_exact(T)
        t1 = time.perf_counter()
        # INVALID_ID is the largest uint32: clipping maps "no return" to its colour row
        albedo_idx = np.minimum(gid, np.uint32(self._background_id))
        links_cast: list[str] = []
        if self.occlude_robot:
            hand = self._hand_pixels[self._hand_t[self._hand_pixels] < t[self._hand_pixels]]
            t[hand] = self._hand_t[hand]
            cos[hand] = self._hand_cos[hand]
            albedo_idx[hand] = self._robot_id
            if q is not None:
                links_cast = self._occlude_links(T, q, t, cos, albedo_idx)
        c = self.camera
        hit = np.isfinite(t) & (t >= c.depth_min_m) & (t <= c.depth_max_m)
        depth_m = np.where(hit, t, 0.0).astype(np.float32).reshape(self.height, self.width)
        return _CleanRender(key, t, cos, albedo_idx, depth_m, cast_ms=(t1 - t0) * 1e3,
                            links_ms=(time.perf_counter() - t1) * 1e3, links_cast=links_cast,
                            adaptive_cast=self._adaptive_cast)

    def _cast_exact(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One ray per pixel: depth, cos of incidence and geometry id (flat arrays)."""
        rays = np.empty((self.width * self.height, 6), dtype=np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = rotate(self._dirs, T[:3, :3])
        ans = self._raycast.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        normals = ans["primitive_normals"].numpy()
        cos = np.abs(np.einsum("ij,ij->i", normals, rays[:, 3:])) / self._dir_norm
        return ans["t_hit"].numpy().copy(), cos, ans["geometry_ids"].numpy().copy()

    def _cast_adaptive(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like `_cast_exact`, casting about a third of the rays.

        Rays go to every 2nd pixel. A cell of 2x2 samples is planar when its corners hit
        the same geometry and the three other corners lie within PLANE_TOL_M of the plane
        through the first corner with that corner's normal (or all miss); inverse depth is
        affine in the pixel coordinates over a plane, so averaging it is exact there, and
        off a curved surface it errs by the sagitta over 2 pixels (micrometres here). The
        pixels of every other cell are cast. What is missed: features thinner than 2 px
        lying entirely between samples.
        """
        gh, gw, ph, pw = self._gh, self._gw, self._ph, self._pw
        R = T[:3, :3].astype(np.float32)
        rays = self._grid_rays
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = rotate(self._grid_dirs.reshape(-1, 3), R)
        ans = self._raycast.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        tg = ans["t_hit"].numpy().reshape(gh, gw)
        gg = ans["geometry_ids"].numpy().reshape(gh, gw)
        n_cam = rotate(ans["primitive_normals"].numpy(), R.T).reshape(gh, gw, 3)
        d = self._grid_dirs
        nd = np.einsum("ijk,ijk->ij", n_cam, d)
        cosg = np.abs(nd) / self._grid_norm
        # plane through corner 00 with its normal: t_k = t00 * (n.d00) / (n.d_k)
        n00, t00, nd00 = n_cam[:-1, :-1], tg[:-1, :-1], nd[:-1, :-1]
        g00 = gg[:-1, :-1]
        same = (gg[:-1, 1:] == g00) & (gg[1:, :-1] == g00) & (gg[1:, 1:] == g00)
        planar = np.abs(nd00) > 1e-3
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for dk, tk in ((d[:-1, 1:], tg[:-1, 1:]), (d[1:, :-1], tg[1:, :-1]),
                           (d[1:, 1:], tg[1:, 1:])):
                predicted = t00 * nd00 / np.einsum("ijk,ijk->ij", n00, dk)
                planar &= np.abs(predicted - tk) < PLANE_TOL_M
            missed = g00 == INVALID_ID
            good = same & (planar | missed)
            w = 1.0 / tg  # 0 where nothing is hit
            t = np.empty((ph, pw), dtype=np.float32)
            cos = np.empty((ph, pw), dtype=np.float32)
            gid = np.empty((ph, pw), dtype=np.uint32)
            t[0::2, 0::2], cos[0::2, 0::2], gid[0::2, 0::2] = tg, cosg, gg
            for rows, cols, wsum, csum, k in (
                    (slice(0, None, 2), slice(1, None, 2), w[:, :-1] + w[:, 1:],
                     cosg[:, :-1] + cosg[:, 1:], 2.0),
                    (slice(1, None, 2), slice(0, None, 2), w[:-1, :] + w[1:, :],
                     cosg[:-1, :] + cosg[1:, :], 2.0),
                    (slice(1, None, 2), slice(1, None, 2),
                     w[:-1, :-1] + w[:-1, 1:] + w[1:, :-1] + w[1:, 1:],
                     cosg[:-1, :-1] + cosg[:-1, 1:] + cosg[1:, :-1] + cosg[1:, 1:], 4.0)):
                t[rows, cols] = k / wsum
                cos[rows, cols] = csum / k
            gid[0::2, 1::2] = gg[:, :-1]
            gid[1::2, 0::2] = gg[:-1, :]
            gid[1::2, 1::2] = g00
        # cast the in-between pixels of the cells that are not planar
        bad = self._cells[~good]
        ci, cj = bad // (gw - 1), bad % (gw - 1)
        base = 2 * ci * pw + 2 * cj
        pixels = np.concatenate([base + 1, base + pw, base + pw + 1])
        self._adaptive_cast = len(pixels)
        if len(pixels):
            extra = np.empty((len(pixels), 6), dtype=np.float32)
            extra[:, :3] = T[:3, 3]
            extra[:, 3:] = rotate(self._padded_dirs[pixels], R)
            got = self._raycast.cast_rays(o3d.core.Tensor.from_numpy(extra),
                                          nthreads=self.nthreads)
            t.ravel()[pixels] = got["t_hit"].numpy()
            gid.ravel()[pixels] = got["geometry_ids"].numpy()
            normals = got["primitive_normals"].numpy()
            cos.ravel()[pixels] = (np.abs(np.einsum("ij,ij->i", normals, extra[:, 3:]))
                                   / np.linalg.norm(self._padded_dirs[pixels], axis=1))
        h, w_ = self.height, self.width
        return (t[:h, :w_].ravel(), cos[:h, :w_].ravel(), gid[:h, :w_].ravel())

    def _occlude_links(self, T_world_camera: np.ndarray, q: np.ndarray, t: np.ndarray,
                       cos: np.ndarray, albedo_idx: np.ndarray) -> list[str]:
        """Cast the moving links whose bounding sphere meets the view, each in its own
        frame and only over the pixels its sphere can cover; merge into t/cos in place."""
        model = self.panda()
        model.set_q(q)
        T_camera_world = np.linalg.inv(T_world_camera)
        cast = []
        for link in self._links:
            T_camera_link = T_camera_world @ model.T_world(link.name)
            centre = T_camera_link[:3, :3] @ link.centre + T_camera_link[:3, 3]
            # a link nearer than depth_min still occludes: it gives no return
            if centre[2] + link.radius <= 0:
                continue
            if (self._planes @ centre > link.radius).any():
                continue
            pixels = self._sphere_pixels(centre, link.radius)
            if pixels.size == 0:
                continue
            T_link_camera = np.linalg.inv(T_camera_link).astype(np.float32)
            dirs = self._dirs[pixels]
            rays = np.empty((len(pixels), 6), dtype=np.float32)
            rays[:, :3] = T_link_camera[:3, 3]
            rays[:, 3:] = rotate(dirs, T_link_camera[:3, :3])
            ans = link.raycast.cast_rays(o3d.core.Tensor.from_numpy(rays),
                                         nthreads=self.nthreads)
            lt = ans["t_hit"].numpy()
            closer = lt < t[pixels]
            hit = pixels[closer]
            t[hit] = lt[closer]
            n = ans["primitive_normals"].numpy()[closer]
            cos[hit] = np.abs(np.einsum("ij,ij->i", n, rays[closer, 3:])) / self._dir_norm[hit]
            albedo_idx[hit] = self._robot_id
            cast.append(link.name)
        return cast

    def _sphere_pixels(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Flat indices of the pixels whose rays can meet a sphere (camera frame)."""
        distance = float(np.linalg.norm(centre))
        full = np.arange(self.width * self.height)
        if distance <= radius or centre[2] <= 0:
            return full
        alpha = math.asin(radius / distance)
        bounds = []
        for axis, f, c, size in ((0, self.K[0, 0], self.K[0, 2], self.width),
                                 (1, self.K[1, 1], self.K[1, 2], self.height)):
            angle = math.atan2(centre[axis], centre[2])
            lo, hi = angle - alpha, angle + alpha
            if lo <= -math.pi / 2 or hi >= math.pi / 2:
                bounds.append((0, size))
                continue
            margin = self._lens_margin_px
            bounds.append((max(0, int(math.floor(f * math.tan(lo) + c)) - margin),
                           min(size, int(math.ceil(f * math.tan(hi) + c)) + 1 + margin)))
        (u0, u1), (v0, v1) = bounds
        if u0 >= u1 or v0 >= v1:
            return full[:0]
        v, u = np.mgrid[v0:v1, u0:u1]
        return (v * self.width + u).ravel()

    def _print_textures(self, rgb: np.ndarray, albedo_idx: np.ndarray, t: np.ndarray,
                        cos: np.ndarray, T_world_camera: np.ndarray) -> None:
        """Colour the pixels that see a textured object from its image at the hit point
        (bilinear), under the same headlight as `_shade`; in place."""
        flat = rgb.reshape(-1, 3)
        for gid, texture in self._textures:
            pixels = np.flatnonzero(albedo_idx == gid)
            if pixels.size == 0:
                continue
            # unit-z rays: the hit distance is the depth, so the point is ray * depth
            points = self._dirs[pixels].astype(float) * t[pixels, None]
            T = np.linalg.inv(texture.T_world_texture) @ T_world_camera
            uv = (points @ T[:2, :3].T + T[:2, 3]) / texture.texel_m - 0.5  # texel centres
            grey = _bilinear(texture.image, uv)
            light = AMBIENT + (1.0 - AMBIENT) * np.clip(cos[pixels], 0.0, 1.0)
            flat[pixels] = (np.clip(grey * light, 0.0, 1.0) * 255.0 + 0.5).astype(
                np.uint8)[:, None]

    def _shade(self, clean: _CleanRender, lit: bool, T_world_camera: np.ndarray
               ) -> np.ndarray:
        """Lambertian shading under a headlight: edges and slopes show as brightness steps;
        a lit strobe brightens the region it lights; textured objects show their image."""
        albedo_idx = clean.albedo_idx
        # one flat lookup: indexing the [row, level] table with two arrays is twice as slow
        row = albedo_idx.astype(np.intp) * LEVELS
        row += (np.clip(clean.cos, 0.0, 1.0) * (LEVELS - 1)).astype(np.intp)
        rgb = np.take(self._lut, row, axis=0).reshape(self.height, self.width, 3)
        if lit:
            pixels = self.noise.lit_flat
            rgb.reshape(-1, 3)[pixels] = np.take(self._lut_lit, row[pixels], axis=0)
        self._print_textures(rgb, albedo_idx, clean.t, clean.cos, T_world_camera)
        return rgb


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """`image` sampled at (N, 2) column, row coordinates (texel centres at integers),
    clamped at the border."""
    h, w = image.shape
    u = np.clip(uv[:, 0], 0.0, w - 1.0)
    v = np.clip(uv[:, 1], 0.0, h - 1.0)
    u0 = np.minimum(u.astype(np.int64), w - 2)
    v0 = np.minimum(v.astype(np.int64), h - 2)
    fu, fv = u - u0, v - v0
    top = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    bottom = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    out: np.ndarray = top * (1 - fv) + bottom * fv
    return out
