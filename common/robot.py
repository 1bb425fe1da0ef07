"""The arm with its eye-in-hand D435: one model shared by camera, motion and viewer.

Two arms (`robot.model`): the Panda, whose URDF comes from the `example-robot-data`
package, found at run time, and the Franka Research 3, whose URDF ships in
`common/robots/fr3/` (Franka's description, Apache-2.0). Mesh paths are made absolute,
the FR3's `fr3_` names become `panda_` (so frames and joint names mean the same on both
arms; Franka's xacro names them after its `arm_id`), and the camera mount of the original
simulation is added as fixed frames, the same on both hands:

    panda_hand -> camera_bottom_screw_frame   xyz (0.045, 0, -0.035), rpy (pi, -pi/2, 0)
               -> camera_link                 xyz (0, 0.0175, 0.0125)
               -> camera_depth_optical_frame  rpy (-pi/2, 0, -pi/2)
    camera_link -> camera_color_frame         xyz (0, 0.015, 0)
               -> camera_color_optical_frame  rpy (-pi/2, 0, -pi/2)

Depth is aligned to colour, so the camera pose of a frame is the colour optical frame
(`CAMERA_FRAME`): z along the optical axis, x right, y down in the image.

The mount is a config value, `robot.camera_mount` = [x, y, z, roll, pitch, yaw]: the colour
optical frame in the hand (`panda_hand`) frame, metres and URDF rpy radians (measured by
`surfpath calibrate hand-eye`). Its default, `DEFAULT_CAMERA_MOUNT`, is the chain above
(to 4e-16); given exactly, the chain itself is used, so every figure at the default is the
one it was before the mount became configurable. Another mount moves the whole camera
(its screw frame, so the collision box too) rigidly with the colour optical frame.

A process drives one arm: `select_model` (called by every service at start-up with
`robot.model` and `robot.camera_mount`) sets the model and mount that the functions and
`PandaModel` use by default.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import sys
import tempfile
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from common.geometry import rpy_matrix, transform

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
HAND_FRAME = "panda_hand"
TCP_FRAME = "panda_hand_tcp"
CAMERA_FRAME = "camera_color_optical_frame"
DEPTH_FRAME = "camera_depth_optical_frame"

# Franka's published limits (the URDFs have positions and velocities only); the same on
# the Panda and the FR3 (libfranka's and franky's joint acceleration limits).
ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])  # rad/s^2
JERK_LIMITS = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])  # rad/s^3

MODELS = ("panda", "fr3")
FR3_DIR = Path(__file__).resolve().parent / "robots" / "fr3"
# x y z (m), roll pitch yaw (rad) of the colour optical frame in the hand frame
Mount = tuple[float, float, float, float, float, float]
DEFAULT_CAMERA_MOUNT: Mount = (0.0575, -0.0325, -0.035, 0.0, 0.0, np.pi / 2)
_selected: dict[str, Any] = {"model": "panda", "mount": DEFAULT_CAMERA_MOUNT}

_CAMERA_FRAMES = (
    # name, parent, xyz, rpy
    ("camera_bottom_screw_frame", HAND_FRAME, (0.045, 0.0, -0.035), (np.pi, -np.pi / 2, 0.0)),
    ("camera_link", "camera_bottom_screw_frame", (0.0, 0.0175, 0.0125), (0.0, 0.0, 0.0)),
    (DEPTH_FRAME, "camera_link", (0.0, 0.0, 0.0), (-np.pi / 2, 0.0, -np.pi / 2)),
    ("camera_color_frame", "camera_link", (0.0, 0.015, 0.0), (0.0, 0.0, 0.0)),
    (CAMERA_FRAME, "camera_color_frame", (0.0, 0.0, 0.0), (-np.pi / 2, 0.0, -np.pi / 2)),
)


class RobotModelError(RuntimeError):
    """The arm's description could not be found or loaded."""


def select_model(model: str, camera_mount: Sequence[float] = DEFAULT_CAMERA_MOUNT) -> None:
    """Make `model` ("panda" or "fr3") with the camera at `camera_mount` this process's arm."""
    _check_model(model)
    mount = _check_mount(camera_mount)
    _selected["model"] = model
    _selected["mount"] = mount


def selected_model() -> str:
    model: str = _selected["model"]
    return model


def selected_mount() -> Mount:
    mount: Mount = _selected["mount"]
    return mount


def _check_mount(mount: Sequence[float] | None) -> Mount:
    values = selected_mount() if mount is None else tuple(float(v) for v in mount)
    if len(values) != 6 or not np.isfinite(values).all():
        raise RobotModelError(f"camera mount: expected 6 finite values x y z roll pitch yaw, "
                              f"got {mount!r}")
    return values


def _check_model(model: str | None) -> str:
    model = selected_model() if model is None else model
    if model not in MODELS:
        raise RobotModelError(f"unknown robot model {model!r} (known: {', '.join(MODELS)})")
    return model


def share_dir() -> Path:
    """The `share` folder holding example-robot-data (the ROS package path)."""
    for entry in sys.path:
        candidate = Path(entry) / "cmeel.prefix" / "share"
        if (candidate / "example-robot-data" / "robots" / "panda_description").is_dir():
            return candidate
    raise RobotModelError(
        "example-robot-data is not installed: pip install example-robot-data "
        "(it ships the Panda URDF under cmeel.prefix/share)"
    )


def panda_description_dir() -> Path:
    return share_dir() / "example-robot-data" / "robots" / "panda_description"


def srdf_path(model: str | None = None) -> Path:
    """The pairs of links never checked against each other. The FR3 has the Panda's
    kinematics and hand, and near-identical link hulls: it takes the Panda's list
    (its links carry the Panda's names here)."""
    _check_model(model)
    return panda_description_dir() / "srdf" / "panda.srdf"


def _source_root(model: str) -> ET.Element:
    """The model's URDF with absolute mesh paths and the `panda_` names."""
    if model == "panda":
        source = panda_description_dir() / "urdf" / "panda.urdf"
        return ET.fromstring(source.read_text().replace("package://", share_dir().as_posix() + "/"))
    root = ET.fromstring(re.sub(r'"fr3_', '"panda_', (FR3_DIR / "fr3.urdf").read_text()))
    for link in root.findall("link"):
        for kind in ("visual", "collision"):
            for element in link.findall(kind):
                mesh = element.find("geometry/mesh")
                if mesh is None:
                    continue
                # Only the collision meshes ship: visuals are drawn with them, and the
                # fingers' visual (there is no finger mesh) is left to their boxes.
                filename = _attr(mesh, "filename", f"link {link.get('name')} {kind} mesh")
                path = FR3_DIR / filename.replace("_vis.dae", "_coll.stl")
                if path.is_file():
                    mesh.set("filename", path.as_posix())
                else:
                    link.remove(element)
    return root


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.12g}" for v in values)


def urdf_path(model: str | None = None, camera_mount: Sequence[float] | None = None) -> Path:
    """The arm's URDF with absolute mesh paths and the camera frames (at `camera_mount`,
    default the selected one), cached on disk."""
    return _urdf_path(_check_model(model), _check_mount(camera_mount))


@functools.cache
def _urdf_path(model: str, mount: Mount) -> Path:
    root = _source_root(model)
    for name, parent, xyz, rpy in _CAMERA_FRAMES:
        xyz_text, rpy_text = _fmt(xyz), _fmt(rpy)
        if parent == HAND_FRAME and mount != DEFAULT_CAMERA_MOUNT:
            # the screw frame placed so that the colour optical frame lands on the mount;
            # full precision, as a calibrated mount is meant to the micrometre
            T = hand_screw(mount)
            with warnings.catch_warnings():
                # the screw frame's pitch is near -pi/2: scipy warns that roll and yaw
                # are not unique there; the angles it gives still make the matrix exactly
                warnings.simplefilter("ignore", UserWarning)
                angles = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
            xyz_text = " ".join(repr(float(v)) for v in T[:3, 3])
            rpy_text = " ".join(repr(float(v)) for v in angles)
        ET.SubElement(root, "link", name=name)
        joint = ET.SubElement(root, "joint", name=f"{name}_joint", type="fixed")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=name)
        ET.SubElement(joint, "origin", xyz=xyz_text, rpy=rpy_text)
    out_text = ET.tostring(root, encoding="unicode")
    digest = hashlib.sha1(out_text.encode()).hexdigest()[:12]
    out = Path(tempfile.gettempdir()) / f"surfpath-{model}-{digest}.urdf"
    if not out.exists():
        tmp = out.with_suffix(f".{os.getpid()}.tmp")  # test workers write it side by side
        tmp.write_text(out_text)
        tmp.replace(out)
    return out


def _chain(names: list[str]) -> np.ndarray:
    frames = {name: (parent, xyz, rpy) for name, parent, xyz, rpy in _CAMERA_FRAMES}
    T = np.eye(4)
    for name in names:
        _, xyz, rpy = frames[name]
        T = T @ transform(rpy_matrix(*rpy), xyz)
    return T


# The original's mount, so geometry code needs no robot model.
_T_HAND_SCREW = _chain(["camera_bottom_screw_frame"])
_T_HAND_CAMERA = _chain(["camera_bottom_screw_frame", "camera_link", "camera_color_frame",
                         CAMERA_FRAME])
_T_SCREW_CAMERA = np.linalg.inv(_T_HAND_SCREW) @ _T_HAND_CAMERA
T_HAND_TCP = transform(t=[0.0, 0.0, 0.1034])


def mount_matrix(mount: Sequence[float]) -> np.ndarray:
    """T_hand_camera of a mount [x, y, z, roll, pitch, yaw] (the original's chain at the
    default)."""
    mount = _check_mount(mount)
    if mount == DEFAULT_CAMERA_MOUNT:
        return _T_HAND_CAMERA.copy()
    return transform(rpy_matrix(*mount[3:]), mount[:3])


def matrix_mount(T_hand_camera: np.ndarray) -> Mount:
    """The mount [x, y, z, roll, pitch, yaw] of a T_hand_camera."""
    rpy = Rotation.from_matrix(np.asarray(T_hand_camera)[:3, :3]).as_euler("xyz")
    return _check_mount([*np.asarray(T_hand_camera)[:3, 3], *rpy])


def hand_camera(mount: Sequence[float] | None = None) -> np.ndarray:
    """T_hand_camera: the colour optical frame in the hand frame (default: selected mount)."""
    return mount_matrix(_check_mount(mount))


def tcp_camera(mount: Sequence[float] | None = None) -> np.ndarray:
    """T_tcp_camera: the colour optical frame in the TCP frame."""
    out: np.ndarray = np.linalg.inv(T_HAND_TCP) @ hand_camera(mount)
    return out


def hand_screw(mount: Sequence[float] | None = None) -> np.ndarray:
    """T_hand_screw: the camera body's bottom screw frame, rigid with the colour optical
    frame (the collision box is placed in it)."""
    mount = _check_mount(mount)
    if mount == DEFAULT_CAMERA_MOUNT:
        return _T_HAND_SCREW.copy()
    out: np.ndarray = mount_matrix(mount) @ np.linalg.inv(_T_SCREW_CAMERA)
    return out


@dataclass(frozen=True)
class JointLimits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


def _attr(element: ET.Element | None, key: str, what: str) -> str:
    value = None if element is None else element.get(key)
    if value is None:
        raise ValueError(f"the robot's URDF gives {what} no {key!r}")
    return value


def joint_limits(model: str | None = None) -> JointLimits:
    """Position and velocity limits of the seven arm joints, read from the model's URDF."""
    root = ET.parse(urdf_path(model)).getroot()
    lower: list[float] = []
    upper: list[float] = []
    velocity: list[float] = []
    for name in ARM_JOINTS:
        limit = root.find(f"joint[@name='{name}']/limit")
        for values, key in ((lower, "lower"), (upper, "upper"), (velocity, "velocity")):
            values.append(float(_attr(limit, key, f"joint {name} limit")))
    return JointLimits(np.array(lower), np.array(upper), np.array(velocity),
                       ACCELERATION_LIMITS.copy())


@dataclass(frozen=True)
class LinkMesh:
    link: str
    path: Path
    T_link_mesh: np.ndarray


def collision_meshes(model: str | None = None) -> list[LinkMesh]:
    """Collision mesh file and offset of every link (for rendering and collisions)."""
    root = ET.parse(urdf_path(model)).getroot()
    out = []
    for link in root.findall("link"):
        for coll in link.findall("collision"):
            mesh = coll.find("geometry/mesh")
            if mesh is None:
                continue
            origin = coll.find("origin")
            xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None
                                      else "0 0 0").split()]
            rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None
                                      else "0 0 0").split()]
            name = _attr(link, "name", "a link")
            out.append(LinkMesh(name, Path(_attr(mesh, "filename", f"link {name} mesh")),
                                transform(rpy_matrix(*rpy), xyz)))
    return out


class PandaModel:
    """placo's model of the arm (the Panda or the FR3, default the selected one) with the
    camera frames; forward kinematics on it."""

    def __init__(self, model: str | None = None,
                 camera_mount: Sequence[float] | None = None) -> None:
        import placo  # heavy import, only where a model is built

        self.placo = placo
        self.name = _check_model(model)
        self.camera_mount = _check_mount(camera_mount)
        self.robot = placo.RobotWrapper(str(urdf_path(self.name, self.camera_mount)),
                                        placo.Flags.ignore_collisions)
        self.limits = joint_limits(self.name)
        for name in ("panda_finger_joint1", "panda_finger_joint2"):
            self.robot.set_joint(name, 0.04)

    def set_q(self, q: np.ndarray) -> None:
        for name, value in zip(ARM_JOINTS, q):
            self.robot.set_joint(name, float(value))
        self.robot.update_kinematics()

    def q(self) -> np.ndarray:
        return np.array([self.robot.get_joint(name) for name in ARM_JOINTS])

    def T_world(self, frame: str) -> np.ndarray:
        return np.array(self.robot.get_T_world_frame(frame))

    def fk(self, q: np.ndarray, frame: str = CAMERA_FRAME) -> np.ndarray:
        self.set_q(q)
        return self.T_world(frame)


def max_joint_jump_in_profile(q: np.ndarray, reachable: np.ndarray,
                              profile_ids: np.ndarray) -> float:
    """The largest single-joint change (rad) between neighbouring reachable targets of one
    profile, in path order; 0 with no such pair. Between profiles the arm may turn as it
    likes: a jump there is a transit, inside a profile it is a reconfiguration."""
    visited = np.flatnonzero(np.asarray(reachable, dtype=bool))
    if len(visited) < 2:
        return 0.0
    profile = np.asarray(profile_ids)[visited]
    same = profile[1:] == profile[:-1]
    steps = np.abs(np.diff(np.asarray(q, dtype=float)[visited], axis=0)).max(axis=1)
    return float(steps[same].max()) if same.any() else 0.0


BRANCH_JUMP_RAD = 0.5  # a larger single-joint change, beyond the camera's turn, reconfigures


def reconfigured(q_from: np.ndarray, q_to: np.ndarray, axes_from: np.ndarray,
                 axes_to: np.ndarray) -> np.ndarray:
    """Whether each move q_from[i] -> q_to[i] is a reconfiguration: a single joint changes
    by more than BRANCH_JUMP_RAD plus twice the angle the optical axis turns between the
    two targets (a wrist turns with the camera; around a pipe, neighbours' axes differ
    by some 25 degrees and the joints by up to 0.8 rad without any change of branch)."""
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", axes_from, axes_to), -1.0, 1.0))
    jumped: np.ndarray = np.abs(q_to - q_from).max(axis=1) > BRANCH_JUMP_RAD + 2.0 * turn
    return jumped


def profile_reconfigurations(q: np.ndarray, reachable: np.ndarray, profile_ids: np.ndarray,
                             axes: np.ndarray) -> list[tuple[int, int, int, float]]:
    """Every reconfiguration (`reconfigured`) between neighbouring reachable targets of one
    profile, in path order: (from target, to target, profile, largest joint change rad)."""
    visited = np.flatnonzero(np.asarray(reachable, dtype=bool))
    if len(visited) < 2:
        return []
    a, b = visited[:-1], visited[1:]
    profile = np.asarray(profile_ids)
    q = np.asarray(q, dtype=float)
    found = (profile[a] == profile[b]) & reconfigured(q[a], q[b], axes[a], axes[b])
    return [(int(i), int(j), int(profile[i]), float(np.abs(q[j] - q[i]).max()))
            for i, j in zip(a[found], b[found])]
