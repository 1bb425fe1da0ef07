"""Scene files: the objects the simulated camera sees, as meshes in the robot base frame.

A scene is a YAML file (poses in the robot base frame, metres and degrees):

    objects:
      - mesh: meshes/part.stl          # relative to the scene file; STL/OBJ/PLY
        scale: 0.008
        pose: [0.5, 0.0, 0.15, 0, 0, 0] # x y z roll pitch yaw
      - primitive: cylinder
        radius: 0.1
        height: 0.2
        pose: [0.3, 0.0, 0.1, 90, 0, 90]
        role: distractor                # object (default), distractor or ground
    ground: true
    start_pose: down_med
    mode: multi-x                       # optional: the profile mode that suits the object
    noise: {strobe: true}               # optional overrides of camera.noise

A `charuco` primitive is a calibration board (`common.charuco`): a plane facing +z of
its pose, centred, textured with the printed board (`squares: [columns, rows]`,
`square_m`, `marker_m`, `dictionary`, a white `margin_m` around it), which the
simulated camera renders as a print.

`role: object` marks what is inspected (`Scene.object_mesh()` is the truth paths are
scored against); `distractor` is seen but not inspected; `ground` is support (the floor,
a stand). A bare name (no suffix, no folder) is a shipped scene,
`services/camera/scenes/<name>.yaml`. A bad file raises `SceneError` naming the object
(index and name) and the field.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import yaml

from common import primitives
from common.charuco import BoardError, BoardSpec, board_texture
from common.geometry import pose_list_to_matrix, rpy_matrix, transform

SCENES_DIR = Path(__file__).resolve().parents[1] / "services" / "camera" / "scenes"
ROLES = ("object", "distractor", "ground")
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".gltf", ".glb")
GROUND_SIZE_M = 4.0
_COMMON_KEYS = {"name", "role", "pose", "color"}
_DEFAULT_COLORS = {"object": (0.75, 0.75, 0.72), "distractor": (0.85, 0.45, 0.25),
                   "ground": (0.45, 0.47, 0.50)}


class SceneError(ValueError):
    """A scene file that cannot be loaded; the text names the object and the field."""


@dataclass
class Texture:
    """A printed image on a planar object: grey levels (0..1) over the texture frame's
    x (image columns) and y (rows), z into the print, origin at the image's corner."""

    image: np.ndarray  # (rows, columns) float32
    texel_m: float
    T_world_texture: np.ndarray
    board: BoardSpec | None = None  # the ChArUco board printed on it
    T_texture_board: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def T_world_board(self) -> np.ndarray:
        out: np.ndarray = self.T_world_texture @ self.T_texture_board
        return out


@dataclass
class SceneObject:
    name: str
    role: str
    mesh: o3d.geometry.TriangleMesh  # in the robot base (world) frame
    spec: dict[str, Any]
    color: tuple[float, float, float] = (0.75, 0.75, 0.72)
    texture: Texture | None = None

    def boards(self) -> list[Texture]:
        return [self.texture] if self.texture is not None and self.texture.board else []


@dataclass
class Scene:
    path: Path
    objects: list[SceneObject]
    ground: bool
    start_pose: str
    noise: dict[str, Any] = field(default_factory=dict)
    mode: str | None = None  # the profile mode that suits it (`surfpath eval all` uses it)
    description: str = ""

    def meshes(self, *roles: str) -> list[o3d.geometry.TriangleMesh]:
        return [o.mesh for o in self.objects if not roles or o.role in roles]

    def object_mesh(self) -> o3d.geometry.TriangleMesh:
        """The inspected objects merged into one mesh (no ground, no distractors)."""
        return primitives.merge(self.meshes("object"))

    def all_meshes(self) -> list[o3d.geometry.TriangleMesh]:
        return self.meshes()

    def boards(self) -> list[Texture]:
        """The calibration boards in the scene (textures with a ChArUco board)."""
        return [board for o in self.objects for board in o.boards()]

    @property
    def name(self) -> str:
        return self.path.stem


def scene_names() -> list[str]:
    return sorted(p.stem for p in SCENES_DIR.glob("*.yaml"))


def inspection_scene_names() -> list[str]:
    """The shipped scenes but those with a calibration board (a `charuco` object), which
    are no inspection task; told from the files alone, as building a board needs OpenCV,
    an optional dependency."""
    def has_board(name: str) -> bool:
        spec = yaml.safe_load((SCENES_DIR / f"{name}.yaml").read_text()) or {}
        return any(isinstance(o, dict) and o.get("primitive") == "charuco"
                   for o in spec.get("objects") or [])
    return [name for name in scene_names() if not has_board(name)]


def resolve_scene_path(path_or_name: str | Path) -> Path:
    text = str(path_or_name)
    candidate = Path(text)
    if candidate.suffix == "" and candidate.parent == Path(".") and not candidate.exists():
        shipped = SCENES_DIR / f"{text}.yaml"
        if not shipped.is_file():
            raise SceneError(f"no shipped scene {text!r} (shipped: {', '.join(scene_names())})")
        return shipped
    if not candidate.is_file():
        raise SceneError(f"scene file {candidate} does not exist")
    return candidate


def load_scene(path_or_name: str | Path) -> Scene:
    """Load a scene file, or a shipped scene by name ("default": the aerofoil demo)."""
    path = resolve_scene_path(path_or_name)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not valid YAML ({exc})") from None
    return parse_scene(data, path)


def parse_scene(data: Any, path: Path) -> Scene:
    if not isinstance(data, dict):
        raise SceneError(f"{path}: expected a map with 'objects', got {type(data).__name__}")
    unknown = sorted(set(data) - {"objects", "ground", "start_pose", "noise", "description",
                              "mode"})
    if unknown:
        raise SceneError(f"{path}: unknown key {unknown[0]!r}")
    raw_objects = data.get("objects")
    if not isinstance(raw_objects, list) or not raw_objects:
        raise SceneError(f"{path}: 'objects' must be a non-empty list")
    ground = data.get("ground", True)
    if not isinstance(ground, bool):
        raise SceneError(f"{path}: 'ground' must be true or false")
    start_pose = data.get("start_pose", "down_med")
    if not isinstance(start_pose, str):
        raise SceneError(f"{path}: 'start_pose' must be a start pose name")
    noise = _check_noise(data.get("noise", {}), path)
    mode = data.get("mode")
    if mode is not None and not isinstance(mode, str):
        raise SceneError(f"{path}: 'mode' must be a profile mode name")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SceneError(f"{path}: 'description' must be text")
    objects = [_build_object(i, spec, path.parent) for i, spec in enumerate(raw_objects)]
    if not any(o.role == "object" for o in objects):
        raise SceneError(f"{path}: no object has role 'object' (nothing to inspect)")
    if ground:
        plane = primitives.plane(GROUND_SIZE_M, GROUND_SIZE_M)
        plane.translate((GROUND_SIZE_M / 2 - 0.5, 0.0, 0.0))
        objects.append(SceneObject("ground", "ground", plane, {"primitive": "plane"},
                                   _DEFAULT_COLORS["ground"]))
    return Scene(path=path, objects=objects, ground=ground, start_pose=start_pose, noise=noise,
                 mode=mode, description=" ".join(description.split()))


def _check_noise(noise: Any, path: Path) -> dict[str, Any]:
    from common.config import ConfigError, NoiseConfig, build

    if not isinstance(noise, dict):
        raise SceneError(f"{path}: 'noise' must be a map of camera.noise keys")
    try:
        build(NoiseConfig, noise, "noise")
    except ConfigError as exc:
        raise SceneError(f"{path}: {exc}") from None
    return dict(noise)


class _Spec:
    """Typed access to one object's fields; errors name the object and the field."""

    def __init__(self, index: int, spec: dict[str, Any], name: str):
        self.index, self.spec, self.name = index, spec, name
        self.used = set(_COMMON_KEYS)
        self.texture: Texture | None = None  # in the object's frame, set by its builder

    def error(self, field_name: str, reason: str) -> SceneError:
        return SceneError(f"object {self.index} ({self.name!r}) field {field_name!r}: {reason}")

    def number(self, key: str, default: float | None = None, positive: bool = True,
               lo: float | None = None, hi: float | None = None) -> float:
        self.used.add(key)
        value = self.spec.get(key, default)
        if value is None:
            raise self.error(key, "missing")
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not math.isfinite(value)):
            raise self.error(key, f"expected a number, got {value!r}")
        if positive and value <= 0:
            raise self.error(key, f"must be positive, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(key, f"{value!r} is outside {lo}..{hi}")
        return float(value)

    def integer(self, key: str, default: int, lo: int, hi: int) -> int:
        self.used.add(key)
        value = self.spec.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.error(key, f"expected an integer in {lo}..{hi}, got {value!r}")
        return value

    def vector(self, key: str, length: int, default: list[float] | None = None,
               positive: bool = True) -> list[float]:
        self.used.add(key)
        value = self.spec.get(key, default)
        if value is None:
            raise self.error(key, "missing")
        if not isinstance(value, list) or len(value) != length:
            raise self.error(key, f"expected a list of {length} numbers, got {value!r}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   for v in value):
            raise self.error(key, f"expected a list of {length} numbers, got {value!r}")
        if positive and any(v <= 0 for v in value):
            raise self.error(key, f"sizes must be positive, got {value!r}")
        return [float(v) for v in value]

    def text(self, key: str, default: str) -> str:
        self.used.add(key)
        value = self.spec.get(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"expected text, got {value!r}")
        return value

    def check_unused(self) -> None:
        unknown = sorted(set(self.spec) - self.used)
        if unknown:
            raise self.error(unknown[0], "unknown field for this object")


def _build_object(index: int, spec: Any, base: Path) -> SceneObject:
    if not isinstance(spec, dict):
        raise SceneError(f"object {index}: expected a map, got {type(spec).__name__}")
    kind = spec.get("primitive") or (Path(str(spec["mesh"])).stem if "mesh" in spec else None)
    name = str(spec.get("name", kind or f"object{index}"))
    s = _Spec(index, spec, name)
    if ("mesh" in spec) == ("primitive" in spec):
        raise s.error("primitive", "give exactly one of 'mesh' or 'primitive'")
    role = s.text("role", "object")
    if role not in ROLES:
        raise s.error("role", f"{role!r} is not one of {', '.join(ROLES)}")
    pose = s.vector("pose", 6, [0, 0, 0, 0, 0, 0], positive=False)
    r, g, b = s.vector("color", 3, list(_DEFAULT_COLORS[role]), positive=False)
    color = (r, g, b)
    if not all(0.0 <= c <= 1.0 for c in color):
        raise s.error("color", f"components must be within 0..1, got {list(color)}")
    if "mesh" in spec:
        s.used |= {"mesh"}
        mesh = _load_mesh_file(s, base)
    else:
        s.used.add("primitive")
        primitive = spec["primitive"]
        builder = PRIMITIVES.get(primitive) if isinstance(primitive, str) else None
        if builder is None:
            raise s.error("primitive", f"unknown primitive {primitive!r} "
                                       f"(known: {', '.join(sorted(PRIMITIVES))})")
        mesh = builder(s)
    s.check_unused()
    T_world_object = pose_list_to_matrix(pose)
    mesh.transform(T_world_object)
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    texture = s.texture
    if texture is not None:
        texture.T_world_texture = T_world_object @ texture.T_world_texture
    return SceneObject(name=name, role=role, mesh=mesh, spec=dict(spec), color=color,
                       texture=texture)


def _load_mesh_file(s: _Spec, base: Path) -> o3d.geometry.TriangleMesh:
    raw = s.spec["mesh"]
    if not isinstance(raw, str) or not raw:
        raise s.error("mesh", f"expected a file path, got {raw!r}")
    path = Path(raw).expanduser()
    path = path if path.is_absolute() else base / path
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise s.error("mesh", f"{path.suffix or 'no suffix'} is not a mesh format "
                              f"({', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise s.error("mesh", f"file {path} does not exist")
    scale = s.number("scale", 1.0)
    mesh = o3d.io.read_triangle_mesh(path)
    if len(mesh.triangles) == 0:
        raise s.error("mesh", f"file {path} holds no triangles")
    mesh.scale(scale, center=(0.0, 0.0, 0.0))
    return mesh


# --------------------------------------------------------------------------------------
# Primitives: the scene file's fields, read and checked, to common.primitives' builders.


def _box(s: _Spec) -> o3d.geometry.TriangleMesh:
    return primitives.centred_box(*s.vector("size", 3))


def _cylinder(s: _Spec) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh.create_cylinder(
        s.number("radius"), s.number("height"), resolution=s.integer("resolution", 64, 8, 1024))


def _sphere(s: _Spec) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh.create_sphere(
        s.number("radius"), resolution=s.integer("resolution", 64, 8, 512))


def _plane(s: _Spec) -> o3d.geometry.TriangleMesh:
    return primitives.plane(*s.vector("size", 2))


def _inclined_plane(s: _Spec) -> o3d.geometry.TriangleMesh:
    length, width = s.vector("size", 2)
    return primitives.inclined_plane(
        length, width, s.number("angle_deg", positive=False, lo=-89.0, hi=89.0),
        s.number("thickness", 0.0, positive=False, lo=0.0, hi=1.0))


def _wave_sheet(s: _Spec) -> o3d.geometry.TriangleMesh:
    sx, sy = s.vector("size", 2)
    amplitude = s.number("amplitude", positive=False, lo=0.0, hi=1.0)
    wavelength = s.number("wavelength")
    return primitives.wave_sheet(sx, sy, amplitude, wavelength,
                                 s.number("resolution_m", min(0.005, wavelength / 16)))


def _aerofoil(s: _Spec) -> o3d.geometry.TriangleMesh:
    code = s.text("naca", "2412")
    if len(code) != 4 or not code.isdigit() or int(code[2:]) == 0:
        raise s.error("naca", f"expected four digits with a nonzero thickness, got {code!r}")
    return primitives.aerofoil(code, s.number("chord"), s.number("span"),
                               s.integer("resolution", 80, 8, 2000))


def _suction_roll(s: _Spec) -> o3d.geometry.TriangleMesh:
    return primitives.suction_roll(s.number("inner_radius"), s.number("wall", 0.02),
                                   s.number("length"), s.integer("resolution", 128, 8, 2048))


def _bench(s: _Spec) -> o3d.geometry.TriangleMesh:
    length, depth, height = s.vector("size", 3, [0.4, 0.2, 0.15])
    seat = s.number("seat_thickness", 0.02)
    leg = s.number("leg_width", 0.03)
    if seat >= height:
        raise s.error("seat_thickness", f"{seat} is not below the height {height}")
    if 2 * leg >= min(length, depth):
        raise s.error("leg_width", f"{leg} leaves no gap between the legs")
    return primitives.bench(length, depth, height, seat, leg)


def _ellipsoid(s: _Spec) -> o3d.geometry.TriangleMesh:
    return primitives.ellipsoid(s.vector("semi_axes", 3), s.integer("resolution", 64, 8, 512))


def _pyramid(s: _Spec) -> o3d.geometry.TriangleMesh:
    return primitives.pyramid(s.number("base"), s.number("height"))


def _stepped_block(s: _Spec) -> o3d.geometry.TriangleMesh:
    return primitives.stepped_block(s.vector("size", 3), s.integer("steps", 3, 1, 100))


def _pipe_elbow(s: _Spec) -> o3d.geometry.TriangleMesh:
    radius, bend = s.number("radius"), s.number("bend_radius")
    if bend <= radius:
        raise s.error("bend_radius", f"{bend} is not above the radius {radius}: the tube "
                                     "would cut through itself")
    return primitives.pipe_elbow(radius, bend, s.number("angle_deg", 90.0, lo=1.0, hi=359.0),
                                 s.integer("resolution", 64, 8, 1024),
                                 s.number("straight", 0.0, positive=False, lo=0.0, hi=5.0))


def _charuco(s: _Spec) -> o3d.geometry.TriangleMesh:
    s.used.add("squares")
    squares = s.spec.get("squares", [7, 5])
    if (not isinstance(squares, list) or len(squares) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in squares)):
        raise s.error("squares", f"expected [columns, rows] integers, got {squares!r}")
    square_m = s.number("square_m", 0.03, hi=1.0)
    board = BoardSpec((squares[0], squares[1]), square_m, s.number("marker_m", 0.022),
                      s.text("dictionary", "5X5_100"))
    margin_m = s.number("margin_m", square_m / 2, positive=False, lo=0.0, hi=1.0)
    texel_m = square_m / s.integer("texels_per_square", 60, 8, 1000)
    margin_m = round(margin_m / texel_m) * texel_m  # whole texels, as the image has
    # sigma about half a pixel's footprint at 0.4 m (the D435's 615 px focal length)
    blur_m = s.number("blur_m", 0.0003, positive=False, lo=0.0, hi=0.01)
    try:
        image = board_texture(board, texel_m, margin_m, blur_m)
    except BoardError as exc:
        raise s.error(exc.field, str(exc)) from None
    width, height = image.shape[1] * texel_m, image.shape[0] * texel_m
    # the texture frame (x along the columns, y down the rows, z into the print) in the
    # object's frame, whose +z is the printed side's normal
    s.texture = Texture(image, texel_m, transform(rpy_matrix(np.pi, 0.0, 0.0),
                                                  (-width / 2, height / 2, 0.0)),
                        board, transform(t=(margin_m, margin_m, 0.0)))
    return primitives.plane(width, height)


PRIMITIVES: dict[str, Callable[[_Spec], o3d.geometry.TriangleMesh]] = {
    "box": _box,
    "cylinder": _cylinder,
    "sphere": _sphere,
    "plane": _plane,
    "inclined_plane": _inclined_plane,
    "wave_sheet": _wave_sheet,
    "aerofoil": _aerofoil,
    "suction_roll": _suction_roll,
    "bench": _bench,
    "ellipsoid": _ellipsoid,
    "pyramid": _pyramid,
    "stepped_block": _stepped_block,
    "pipe_elbow": _pipe_elbow,
    "charuco": _charuco,
}


def scene_summary(scene: Scene) -> dict[str, Any]:
    """Names, roles, triangle counts and bounds of a scene's objects (for logs and CLI)."""
    out = []
    for obj in scene.objects:
        box = obj.mesh.get_axis_aligned_bounding_box()
        out.append({"name": obj.name, "role": obj.role, "triangles": len(obj.mesh.triangles),
                    "min": np.round(box.min_bound, 4).tolist(),
                    "max": np.round(box.max_bound, 4).tolist()})
    return {"path": str(scene.path), "start_pose": scene.start_pose, "objects": out,
            **({"noise": scene.noise} if scene.noise else {})}


