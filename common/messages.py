"""Every message surfpath services exchange, defined once.

A message is a dataclass with a `TYPE` name and a schema `VERSION`; a version that only
added fields with defaults keeps the older ones decodable (`OLDEST_VERSION`, the missing
fields take their defaults), so older recordings still replay. It validates itself
when built (types, array dtypes and shapes, finiteness, cross-field rules), so a decoded
message is always well formed. On the wire a message is a msgpack map holding `_type`,
`_v` and the fields; a numpy array is a map `{dtype, shape, data}` with little-endian
bytes, never a pickle. `json_schema()` describes the encoded form for the MCAP recorder;
in JSON (the export of a recording) array bytes are base64 strings.

Decoding raises `MessageError`, whose text names the message type and the field.
"""

from __future__ import annotations

import base64
import dataclasses
import math
import time
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

import msgpack
import numpy as np

from common.camera import check_distortion

Scalar = str | int | float | bool | None
Params = dict[str, Any]  # values: JSON-like (scalars, lists, maps with string keys)


class MessageError(ValueError):
    """A payload or a field that does not match its message contract."""

    def __init__(self, message_type: str, field_name: str, reason: str):
        self.message_type = message_type
        self.field = field_name
        self.reason = reason
        super().__init__(f"{message_type}.{field_name}: {reason}")


@dataclass(frozen=True)
class ArraySpec:
    """dtype and shape of an array field; None in the shape is any length."""

    dtype: str
    shape: tuple[int | None, ...]
    finite: bool = True


def array(dtype: str, *shape: int | None, optional: bool = False) -> Any:
    spec = ArraySpec(dtype, tuple(shape), finite=np.dtype(dtype).kind == "f")
    if optional:
        return field(default=None, metadata={"array": spec})
    return field(metadata={"array": spec})


def now() -> float:
    return time.time()


REGISTRY: dict[str, type[Message]] = {}


@dataclass(kw_only=True)
class Message:
    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    OLDEST_VERSION: ClassVar[int] = 1  # older versions than VERSION lack only defaulted fields

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.TYPE:
            REGISTRY[cls.TYPE] = cls

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            spec = f.metadata.get("array")
            if spec is not None:
                object.__setattr__(self, f.name, self._check_array(f.name, value, spec))
            else:
                object.__setattr__(self, f.name, self._check_value(f.name, value, hints[f.name]))
        self.validate()

    def validate(self) -> None:
        """Cross-field rules; subclasses raise `self.error(field, reason)`."""

    def error(self, field_name: str, reason: str) -> MessageError:
        return MessageError(self.TYPE, field_name, reason)

    def _check_array(self, name: str, value: Any, spec: ArraySpec) -> np.ndarray | None:
        if value is None:
            if _field(type(self), name).default is None:
                return None
            raise self.error(name, "missing array")
        if not isinstance(value, np.ndarray):
            raise self.error(name, f"expected a numpy array, got {type(value).__name__}")
        if value.dtype != np.dtype(spec.dtype):
            if not np.can_cast(value.dtype, spec.dtype, casting="same_kind"):
                raise self.error(name, f"dtype {value.dtype} cannot be {spec.dtype}")
            value = value.astype(spec.dtype)
        if value.ndim != len(spec.shape) or any(
            want is not None and got != want for got, want in zip(value.shape, spec.shape)
        ):
            raise self.error(name, f"shape {value.shape} does not match {_shape_text(spec.shape)}")
        if spec.finite and value.size and not np.isfinite(value).all():
            raise self.error(name, "contains NaN or infinite values")
        return np.ascontiguousarray(value)

    def _check_value(self, name: str, value: Any, hint: Any) -> Any:
        try:
            return _coerce(value, hint)
        except TypeError as exc:
            raise self.error(name, str(exc)) from None

    def encode(self) -> bytes:
        return typing.cast(bytes, msgpack.packb(self._wire(binary=True), use_bin_type=True))

    def to_json(self) -> dict[str, Any]:
        """The encoded form with array bytes as base64 text (for JSON channels)."""
        return self._wire(binary=False)

    def _wire(self, binary: bool) -> dict[str, Any]:
        out: dict[str, Any] = {"_type": self.TYPE, "_v": self.VERSION}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                data = value.astype(value.dtype.newbyteorder("<"), copy=False).tobytes()
                value = {
                    "dtype": value.dtype.name,
                    "shape": list(value.shape),
                    "data": data if binary else base64.b64encode(data).decode("ascii"),
                }
            out[f.name] = value
        return out

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        try:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise MessageError(cls.TYPE, "<payload>", f"not valid msgpack ({exc})") from None
        return cls.from_wire(raw, binary=True)

    @classmethod
    def from_json(cls, raw: Any) -> Self:
        return cls.from_wire(raw, binary=False)

    @classmethod
    def from_wire(cls, raw: Any, binary: bool) -> Self:
        if not isinstance(raw, dict):
            raise MessageError(cls.TYPE, "<payload>", f"expected a map, got {type(raw).__name__}")
        if raw.get("_type") != cls.TYPE:
            raise MessageError(cls.TYPE, "_type",
                               f"expected {cls.TYPE!r}, got {raw.get('_type')!r}")
        version = raw.get("_v")
        if (not isinstance(version, int) or isinstance(version, bool)
                or not cls.OLDEST_VERSION <= version <= cls.VERSION):
            accepted = (str(cls.VERSION) if cls.OLDEST_VERSION == cls.VERSION
                        else f"{cls.OLDEST_VERSION} to {cls.VERSION}")
            raise MessageError(cls.TYPE, "_v", f"schema version {version!r} is not {accepted}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - set(fields) - {"_type", "_v"})
        if unknown:
            raise MessageError(cls.TYPE, unknown[0], "unknown field")
        kwargs: dict[str, Any] = {}
        for name, f in fields.items():
            if name not in raw:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise MessageError(cls.TYPE, name, "missing field")
                continue
            spec = f.metadata.get("array")
            value = raw[name]
            if spec is not None and value is not None:
                value = _array_from_wire(cls.TYPE, name, value, binary)
            kwargs[name] = value
        return cls(**kwargs)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        hints = _hints(cls)
        properties: dict[str, Any] = {
            "_type": {"const": cls.TYPE},
            "_v": {"enum": list(range(cls.OLDEST_VERSION, cls.VERSION + 1))},
        }
        required = ["_type", "_v"]
        for f in dataclasses.fields(cls):
            spec = f.metadata.get("array")
            if spec is not None:
                schema = _array_schema(spec)
                if f.default is None:
                    schema = {"anyOf": [schema, {"type": "null"}]}
            else:
                schema = _type_schema(hints[f.name])
            properties[f.name] = schema
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                required.append(f.name)
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"surfpath.{cls.TYPE}",
            "description": (cls.__doc__ or "").strip().splitlines()[0],
            "type": "object",
            "properties": properties,
            "required": required,
            "additionalProperties": False,
        }


def decode_any(payload: bytes) -> Message:
    """Decode a payload whose type is named by its own `_type` field."""
    try:
        raw = msgpack.unpackb(payload, raw=False)
    except Exception as exc:
        raise MessageError("<unknown>", "<payload>", f"not valid msgpack ({exc})") from None
    name = raw.get("_type") if isinstance(raw, dict) else None
    if name not in REGISTRY:
        raise MessageError("<unknown>", "_type", f"unknown message type {name!r}")
    return REGISTRY[name].from_wire(raw, binary=True)


def _field(cls: type, name: str) -> dataclasses.Field[Any]:
    return next(f for f in dataclasses.fields(cls) if f.name == name)


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if d is None else str(d) for d in shape) + ")"


def _array_from_wire(type_name: str, name: str, value: Any, binary: bool) -> np.ndarray:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise MessageError(type_name, name, "expected an array map {dtype, shape, data}")
    try:
        dtype = np.dtype(value["dtype"]).newbyteorder("<")
    except (TypeError, ValueError):  # a map or list as dtype raises ValueError
        raise MessageError(type_name, name, f"unknown dtype {value['dtype']!r}") from None
    shape = value["shape"]
    if not isinstance(shape, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
    ):
        raise MessageError(type_name, name, f"bad shape {shape!r}")
    data = value["data"]
    if not binary:
        if not isinstance(data, str):
            raise MessageError(type_name, name, "array data must be base64 text")
        data = base64.b64decode(data)
    if not isinstance(data, bytes):
        raise MessageError(type_name, name, "array data must be bytes")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise MessageError(
            type_name, name, f"{len(data)} bytes of data for shape {shape} ({expected} expected)"
        )
    try:  # object, zero-size or structured dtypes fail here, not in the length check
        return np.frombuffer(data, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))
    except (ValueError, TypeError) as exc:
        raise MessageError(type_name, name, f"dtype {value['dtype']!r}: {exc}") from None


def _coerce(value: Any, hint: Any) -> Any:
    """Check `value` against a type hint; ints widen to float, nothing else converts."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return _coerce_param(value)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg)
            except TypeError as exc:
                errors.append(str(exc))
        raise TypeError("; ".join(errors))
    if hint is bool:
        if not isinstance(value, bool):
            raise TypeError(f"expected a bool, got {type(value).__name__}")
        return value
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise TypeError(f"expected an integer, got {type(value).__name__}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
            raise TypeError(f"expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise TypeError("expected a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise TypeError(f"expected a string, got {type(value).__name__}")
        return value
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"expected a list, got {type(value).__name__}")
        return [_coerce(v, args[0]) for v in value]
    if origin is dict:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise TypeError("expected a map with string keys")
        return {k: _coerce(v, args[1]) for k, v in value.items()}
    raise TypeError(f"unsupported field type {hint!r}")


def _coerce_param(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_coerce_param(v) for v in value]
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError("parameter maps need string keys")
        return {k: _coerce_param(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (str, bool, int)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise TypeError("expected a finite number")
        return value
    raise TypeError(f"parameter values must be JSON-like, got {type(value).__name__}")


def _array_schema(spec: ArraySpec) -> dict[str, Any]:
    n = len(spec.shape)
    return {
        "type": "object",
        "description": f"{spec.dtype} array of shape {_shape_text(spec.shape)}, little-endian",
        "properties": {
            "dtype": {"const": spec.dtype},
            "shape": {
                "type": "array",
                "items": {"type": "integer", "minimum": 0},
                "minItems": n,
                "maxItems": n,
            },
            "data": {"type": "string", "contentEncoding": "base64"},
        },
        "required": ["dtype", "shape", "data"],
        "additionalProperties": False,
    }


_PARAM_VALUE = {"type": ["string", "number", "boolean", "null", "array", "object"]}


def _type_schema(hint: Any) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return _PARAM_VALUE
    if origin in (types.UnionType, typing.Union):
        return {"anyOf": [_type_schema(a) for a in args]}
    if hint is type(None):
        return {"type": "null"}
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if hint in simple:
        return {"type": simple[hint]}
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0])}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    raise TypeError(f"unsupported field type {hint!r}")


# --------------------------------------------------------------------------------------
# The messages


def _check_images(msg: Any) -> None:  # a message with depth and colour images (a frame, a shot)
    if msg.depth.shape != (msg.height, msg.width):
        raise msg.error("depth", f"shape {msg.depth.shape} is not height x width")
    if msg.color.shape[:2] != (msg.height, msg.width):
        raise msg.error("color", f"shape {msg.color.shape} is not height x width x 3")
    if msg.depth_scale <= 0:
        raise msg.error("depth_scale", "must be positive")
    try:
        check_distortion(msg.distortion_model, msg.distortion)
    except ValueError as exc:
        raise msg.error("distortion", str(exc)) from None


def _check_deadline(msg: Any) -> None:  # a message with a deadline_s field
    if msg.deadline_s < 0:
        raise msg.error("deadline_s", "must be at least 0 (0: the session's step timeout)")


@dataclass(kw_only=True)
class RgbdFrame(Message):
    """One aligned colour + depth frame of a camera, with its pose in the world."""

    TYPE = "RgbdFrame"
    VERSION = 3  # 2: exposure_us; 3: distortion_model, distortion
    OLDEST_VERSION = 1
    camera_id: str
    seq: int
    stamp: float = field(default_factory=now)
    width: int
    height: int
    K: np.ndarray = array("float64", 3, 3)
    depth: np.ndarray = array("uint16", None, None)
    depth_scale: float  # metres per depth unit (0.001: millimetres)
    color: np.ndarray = array("uint8", None, None, 3)
    T_world_camera: np.ndarray = array("float64", 4, 4)
    # The capture that used this frame: set on `sampler/frame`, where the sampler records
    # the frames it merged; empty from the camera.
    request_id: str = ""
    exposure_us: float | None = None  # the colour exposure, where the device reports it
    # The lens distortion of the stream depth is aligned to, as librealsense names it
    # (common.camera.DISTORTION_MODELS), and its k1 k2 p1 p2 k3; none: a pinhole K.
    distortion_model: str = "none"
    distortion: np.ndarray | None = array("float64", 5, optional=True)

    def validate(self) -> None:
        _check_images(self)


@dataclass(kw_only=True)
class CameraInfo(Message):
    """Intrinsics, range and mount of a camera; published with the stream."""

    TYPE = "CameraInfo"
    camera_id: str
    stamp: float = field(default_factory=now)
    model: str
    width: int
    height: int
    K: np.ndarray = array("float64", 3, 3)
    depth_scale: float
    fps: float
    depth_min_m: float
    depth_max_m: float
    T_hand_camera: np.ndarray = array("float64", 4, 4)


@dataclass(kw_only=True)
class JointState(Message):
    """Joint positions (rad) and velocities (rad/s) of the arm."""

    TYPE = "JointState"
    stamp: float = field(default_factory=now)
    seq: int
    names: list[str]
    position: np.ndarray = array("float64", None)
    velocity: np.ndarray = array("float64", None)
    moving: bool = False

    def validate(self) -> None:
        if not (len(self.names) == len(self.position) == len(self.velocity)):
            raise self.error("position", "names, position and velocity differ in length")


@dataclass(kw_only=True)
class CaptureRequest(Message):
    """Ask the sampler for one merged cloud from `samples` consecutive frames.

    `role` "capture": the cloud the profiler clusters; "view": a survey view's cloud, kept
    by the sampler for a later fusion and not clustered; "fuse": no frames, the survey's
    fused cloud of the captures named in `fuse` (the capture first, then its views), the
    views ranked on the normals of the clusters of capture `fuse_surface` (a survey's
    earlier fused cloud; empty: the capture's own)."""

    TYPE = "CaptureRequest"
    VERSION = 4  # 2: deadline_s; 3: role, fuse; 4: fuse_surface
    OLDEST_VERSION = 1
    ROLES: ClassVar[tuple[str, ...]] = ("capture", "view", "fuse")
    request_id: str
    samples: int
    camera_id: str = "d435"
    session_id: str = ""
    iteration: int = 0
    deadline_s: float = 0.0  # the sender waits this long from sending; 0: the session's
    role: str = "capture"
    fuse: list[str] = field(default_factory=list)  # role "fuse": request ids, capture first
    fuse_surface: str = ""  # role "fuse": whose clusters' normals rank the views

    def validate(self) -> None:
        if self.samples < 1:
            raise self.error("samples", "must be at least 1")
        _check_deadline(self)
        if self.role not in self.ROLES:
            raise self.error("role", f"{self.role!r} is not one of {', '.join(self.ROLES)}")
        if (self.role == "fuse") != bool(self.fuse):
            raise self.error("fuse", "names the captures to fuse exactly when role is fuse")
        if self.fuse_surface and self.role != "fuse":
            raise self.error("fuse_surface", "names a capture only when role is fuse")


@dataclass(kw_only=True)
class PointCloud(Message):
    """A world-frame point cloud: the sampler's merged cloud or a pipeline stage's.

    `weights`: the depth returns each point stands for (a survey's fused cloud holds voxel
    means); none: one each."""

    TYPE = "PointCloud"
    VERSION = 2  # 2: weights
    OLDEST_VERSION = 1
    stamp: float = field(default_factory=now)
    request_id: str
    frame_id: str = "world"
    label: str = "merged"
    points: np.ndarray = array("float32", None, 3)
    normals: np.ndarray | None = array("float32", None, 3, optional=True)
    colors: np.ndarray | None = array("uint8", None, 3, optional=True)
    weights: np.ndarray | None = array("float32", None, optional=True)
    viewpoint: np.ndarray = array("float64", 3)  # camera position the cloud was seen from
    view_axis: np.ndarray | None = array("float64", 3, optional=True)  # optical axis (world)
    sample_counts: list[int] = field(default_factory=list)
    kept_samples: list[int] = field(default_factory=list)
    session_id: str = ""
    iteration: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        for name in ("normals", "colors", "weights"):
            extra = getattr(self, name)
            if extra is not None and len(extra) != len(self.points):
                raise self.error(name, f"{len(extra)} rows for {len(self.points)} points")
        if self.weights is not None and not (self.weights > 0).all():
            raise self.error("weights", "must be positive")


@dataclass(kw_only=True)
class ProfileRequest(Message):
    """Profile clusters `cluster_ids` of capture `capture_id` in `mode`.

    The profiles and their targets answer under `request_id`; `capture_id` empty: the
    request id names the capture too. Two requests about one capture (a survey's views,
    then the inspection's profiles) carry ids of their own, so that a late answer to one is
    never taken for the other."""

    TYPE = "ProfileRequest"
    VERSION = 3  # 2: deadline_s; 3: capture_id
    OLDEST_VERSION = 1
    request_id: str
    mode: str = "centre-x"
    cluster_ids: list[int] = field(default_factory=list)  # empty: centred or cluster_idx
    session_id: str = ""
    iteration: int = 0
    parameters: Params = field(default_factory=dict)  # per-request overrides
    deadline_s: float = 0.0  # the sender waits this long from sending; 0: the session's
    capture_id: str = ""

    @property
    def capture(self) -> str:
        """The id of the capture whose clusters are profiled."""
        return self.capture_id or self.request_id

    def validate(self) -> None:
        _check_deadline(self)


@dataclass(kw_only=True)
class Clusters(Message):
    """DBSCAN clusters of the processed cloud, and which are selected as the object."""

    TYPE = "Clusters"
    stamp: float = field(default_factory=now)
    request_id: str
    points: np.ndarray = array("float32", None, 3)
    normals: np.ndarray = array("float32", None, 3)
    labels: np.ndarray = array("int32", None)  # -1: noise or discarded
    ids: np.ndarray = array("int32", None)
    sizes: np.ndarray = array("int32", None)
    centroids: np.ndarray = array("float64", None, 3)
    extents: np.ndarray = array("float64", None, 3)
    selected: list[int] = field(default_factory=list)
    viewpoint: np.ndarray = array("float64", 3)
    session_id: str = ""
    iteration: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        if len(self.labels) != len(self.points) or len(self.normals) != len(self.points):
            raise self.error("labels", "labels, normals and points differ in length")
        k = len(self.ids)
        if not (len(self.sizes) == len(self.centroids) == len(self.extents) == k):
            raise self.error("sizes", "per-cluster arrays differ in length")


@dataclass(kw_only=True)
class Profiles(Message):
    """Ordered surface profiles of the object: points, normals, and profile id per point."""

    TYPE = "Profiles"
    VERSION = 2  # 2: surface_points, surface_normals
    OLDEST_VERSION = 1
    stamp: float = field(default_factory=now)
    request_id: str
    mode: str
    axes: list[str]  # per profile: "x" (slice across x) or "y"
    slice_indices: list[int]  # per profile: index of its slice along the axis
    points: np.ndarray = array("float64", None, 3)
    normals: np.ndarray = array("float64", None, 3)
    profile_ids: np.ndarray = array("int32", None)
    viewpoint: np.ndarray = array("float64", 3)
    # the object's voxels the profiles were cut from, for the views strategy's cover
    surface_points: np.ndarray | None = array("float64", None, 3, optional=True)
    surface_normals: np.ndarray | None = array("float64", None, 3, optional=True)
    session_id: str = ""
    iteration: int = 0
    parameters: Params = field(default_factory=dict)  # the request's overrides, passed on
    timings_ms: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        if len(self.normals) != len(self.points) or len(self.profile_ids) != len(self.points):
            raise self.error("profile_ids", "points, normals and profile_ids differ in length")
        if len(self.axes) != len(self.slice_indices):
            raise self.error("axes", "axes and slice_indices differ in length")
        if (self.surface_points is None) != (self.surface_normals is None) or (
                self.surface_points is not None and self.surface_normals is not None
                and len(self.surface_points) != len(self.surface_normals)):
            raise self.error("surface_normals", "surface points and normals differ")


@dataclass(kw_only=True)
class InspectionTargets(Message):
    """The camera poses to visit and the matching TCP poses (N x 7: xyz + quat xyzw)."""

    TYPE = "InspectionTargets"
    stamp: float = field(default_factory=now)
    request_id: str
    camera_poses: np.ndarray = array("float64", None, 7)
    tcp_poses: np.ndarray = array("float64", None, 7)
    surface_points: np.ndarray = array("float64", None, 3)
    normals: np.ndarray = array("float64", None, 3)
    profile_ids: np.ndarray = array("int32", None)
    parameters: Params = field(default_factory=dict)
    path_length_m: float = 0.0
    session_id: str = ""
    iteration: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        n = len(self.camera_poses)
        for name in ("tcp_poses", "surface_points", "normals", "profile_ids"):
            if len(getattr(self, name)) != n:
                raise self.error(name, f"{len(getattr(self, name))} rows for {n} targets")
        for name in ("camera_poses", "tcp_poses"):
            q = getattr(self, name)[:, 3:]
            if n and not np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-3):
                raise self.error(name, "quaternions are not unit length")


@dataclass(kw_only=True)
class MotionPlan(Message):
    """IK solutions per target and the time-parametrised joint trajectory through them."""

    TYPE = "MotionPlan"
    stamp: float = field(default_factory=now)
    request_id: str
    frame: str  # "camera" or "tcp": which frame the poses were solved for
    q: np.ndarray = array("float64", None, 7)
    reachable: np.ndarray = array("bool", None)
    reasons: list[str]  # per target: "" when reachable
    position_error_mm: np.ndarray = array("float64", None)
    orientation_error_deg: np.ndarray = array("float64", None)
    iterations: np.ndarray = array("int32", None)
    times: np.ndarray = array("float64", None)  # trajectory sample times (s)
    trajectory: np.ndarray = array("float64", None, 7)
    target_times: np.ndarray = array("float64", None)  # arrival time at each reachable target
    max_joint_jump_rad: float = 0.0
    cycle_time_s: float = 0.0
    free_roll: bool = False
    policy: str = "skip"
    timings_ms: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        n = len(self.q)
        for name in ("reachable", "position_error_mm", "orientation_error_deg", "iterations"):
            if len(getattr(self, name)) != n:
                raise self.error(name, f"{len(getattr(self, name))} rows for {n} targets")
        if len(self.reasons) != n:
            raise self.error("reasons", f"{len(self.reasons)} reasons for {n} targets")
        if len(self.times) != len(self.trajectory):
            raise self.error("times", "times and trajectory differ in length")


@dataclass(kw_only=True)
class MotionCommand(Message):
    """Execute a plan, move to a named start pose, stop / pause / resume the arm, or
    recover it from an error (a reflex: the only way back, never automatic)."""

    TYPE = "MotionCommand"
    VERSION = 5  # 2: the recover command, 3: deadline_s, 4: target, 5: sweep_from
    OLDEST_VERSION = 1
    COMMANDS: ClassVar[tuple[str, ...]] = ("execute", "move_to", "stop", "pause", "resume",
                                           "recover")
    request_id: str
    command: str
    plan_request_id: str = ""
    start_pose: str = ""
    q: list[float] = field(default_factory=list)
    deadline_s: float = 0.0  # the sender waits this long from sending; 0: the session's
    # execute: only the plan's move to this target (through the via poses before it, from
    # wherever the arm is), so that the session can take a shot there; -1: the whole plan
    target: int = -1
    # execute with `target` (shots.execution sweep): the plan's targets from this one (where
    # the arm rests) up to `target` as one continuous motion; -1: none
    sweep_from: int = -1

    def validate(self) -> None:
        if self.command not in self.COMMANDS:
            raise self.error("command",
                             f"{self.command!r} is not one of {', '.join(self.COMMANDS)}")
        if self.target < -1:
            raise self.error("target", "must be a target index, or -1 for the whole plan")
        if self.sweep_from < -1:
            raise self.error("sweep_from", "must be a target index, or -1 for no sweep")
        _check_deadline(self)


@dataclass(kw_only=True)
class MotionResult(Message):
    """Outcome of a motion command. A failure on the arm (a reflex, a control error)
    gives libfranka's message in `reason` and the target it happened at.

    Tracking error: the largest joint's |commanded - measured| position, sampled at the
    joint-state rate while the arm moved, its maximum and RMS over the motion (rad; 0 on
    the simulated arm, which is where it is commanded to be)."""

    TYPE = "MotionResult"
    VERSION = 3  # 3: the refused status
    stamp: float = field(default_factory=now)
    request_id: str
    command: str
    # completed; stopped (on request); aborted (policy: unreachable targets); failed (on the
    # arm, or an error while moving); refused (not carried out: the arm did not move)
    status: str
    executed_targets: int = 0
    total_targets: int = 0
    reason: str = ""
    duration_s: float = 0.0
    failed_target: int = -1  # the target being moved to when the arm failed (-1: none)
    tracking_error_max_rad: float = 0.0
    tracking_error_rms_rad: float = 0.0


@dataclass(kw_only=True)
class ErrorReport(Message):
    """A service could not use a message or a request: who, on which key, and why."""

    TYPE = "ErrorReport"
    VERSION = 3  # 2: refused; 3: request_ids
    OLDEST_VERSION = 1
    REFUSALS: ClassVar[tuple[str, ...]] = ("busy", "duplicate", "expired", "too_large")
    stamp: float = field(default_factory=now)
    service: str
    key: str
    reason: str
    request_id: str = ""
    refused: str = ""  # a request not served (not acted on), and why: one of REFUSALS
    # further requests of the same sender this report answers alike: a burst of refusals
    # goes out as one report, not one per request
    request_ids: list[str] = field(default_factory=list)

    @property
    def answers(self) -> list[str]:
        """Every request id this report answers."""
        return [self.request_id, *self.request_ids] if self.request_id else []

    def validate(self) -> None:
        if self.refused and self.refused not in self.REFUSALS:
            raise self.error("refused", f"{self.refused!r} is not one of "
                             f"{', '.join(self.REFUSALS)}")


@dataclass(kw_only=True)
class SessionCommand(Message):
    """A command from the CLI to the session controller."""

    TYPE = "SessionCommand"
    VERSION = 2  # 2: deadline_s
    OLDEST_VERSION = 1
    request_id: str
    command: str
    args: Params = field(default_factory=dict)
    deadline_s: float = 0.0  # the sender waits this long from sending; 0: the session's

    def validate(self) -> None:
        _check_deadline(self)


@dataclass(kw_only=True)
class SessionStatus(Message):
    """Progress and outcome of one step of an inspection session."""

    TYPE = "SessionStatus"
    stamp: float = field(default_factory=now)
    request_id: str
    state: str  # running, waiting, done, failed
    step: str
    message: str = ""
    progress: float = 0.0
    outcome: Params = field(default_factory=dict)


@dataclass(kw_only=True)
class Shot(Message):
    """An inspection image: colour and depth taken at one target once the arm settled,
    with where it was planned, where the arm measured it was, and what it saw there.

    `T_world_camera` is the forward kinematics of the settled joints `q`; the surface
    point and normal (outward) are the target's. `standoff_m` is the measured camera's
    distance to the surface point, `incidence_deg` the angle between the ray to it and
    the normal, `mm_per_px` a pixel's footprint on the surface there (along the tilt)."""

    TYPE = "Shot"
    VERSION = 2  # 2: distortion_model, distortion
    stamp: float = field(default_factory=now)
    request_id: str
    session_id: str
    target: int  # index in the session's targets
    profile_id: int
    attempt: int = 1  # 2: the first attempt failed and was retried
    camera_id: str
    seq: int  # the camera frame's
    width: int
    height: int
    K: np.ndarray = array("float64", 3, 3)
    depth: np.ndarray = array("uint16", None, None)
    depth_scale: float  # metres per depth unit
    color: np.ndarray = array("uint8", None, None, 3)
    T_world_camera_planned: np.ndarray = array("float64", 4, 4)
    T_world_camera: np.ndarray = array("float64", 4, 4)
    q: np.ndarray = array("float64", 7)
    surface_point: np.ndarray = array("float64", 3)
    normal: np.ndarray = array("float64", 3)
    standoff_m: float
    incidence_deg: float
    mm_per_px: float
    exposure_us: float | None = None  # where the device reports it
    distortion_model: str = "none"  # the frame's (RgbdFrame)
    distortion: np.ndarray | None = array("float64", 5, optional=True)

    def validate(self) -> None:
        _check_images(self)
        if self.target < 0:
            raise self.error("target", "must be at least 0")
        if self.attempt not in (1, 2):
            raise self.error("attempt", "a shot is taken at most twice (1 or 2)")


@dataclass(kw_only=True)
class CoverageMap(Message):
    """What a session's shots inspected: per surface patch of the object (the captured
    object cloud, one patch per voxel) how many shots saw it under the `[inspection]`
    limits and how many saw through it, and the gaps (connected uninspected surface
    patches: centroid, extent, area)."""

    TYPE = "CoverageMap"
    stamp: float = field(default_factory=now)
    request_id: str  # the session's
    spacing_m: float  # patch size
    points: np.ndarray = array("float64", None, 3)
    normals: np.ndarray = array("float64", None, 3)
    inspected_by: np.ndarray = array("int32", None)  # shots that inspected each patch
    # shots that saw free space where the patch is: one no shot inspected is no surface
    seen_through: np.ndarray = array("int32", None)
    shots: int = 0
    inspected_share: float = 0.0  # of the patches that are surface
    gap_centroids: np.ndarray = array("float64", None, 3)
    gap_extents: np.ndarray = array("float64", None, 3)
    gap_areas_m2: np.ndarray = array("float64", None)
    gap_patches: np.ndarray = array("int32", None)

    def validate(self) -> None:
        n = len(self.points)
        if not len(self.normals) == len(self.inspected_by) == len(self.seen_through) == n:
            raise self.error("inspected_by", "points, normals, inspected_by and seen_through "
                             "differ in length")
        g = len(self.gap_centroids)
        if not (len(self.gap_extents) == len(self.gap_areas_m2) == len(self.gap_patches) == g):
            raise self.error("gap_areas_m2", "per-gap arrays differ in length")
        if not 0.0 <= self.inspected_share <= 1.0:
            raise self.error("inspected_share", "must be in [0, 1]")
        if self.spacing_m <= 0:
            raise self.error("spacing_m", "must be positive")
