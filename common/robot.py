"""The Panda with its eye-in-hand D435: one model shared by camera, motion and viewer.

The URDF comes from the `example-robot-data` package, found at run time; its
`package://` mesh URIs are rewritten to that install and the camera mount of the
original simulation is added as fixed frames:

    panda_hand -> camera_bottom_screw_frame   xyz (0.045, 0, -0.035), rpy (pi, -pi/2, 0)
               -> camera_link                 xyz (0, 0.0175, 0.0125)
               -> camera_depth_optical_frame  rpy (-pi/2, 0, -pi/2)
    camera_link -> camera_color_frame         xyz (0, 0.015, 0)
               -> camera_color_optical_frame  rpy (-pi/2, 0, -pi/2)

Depth is aligned to colour, so the camera pose of a frame is the colour optical frame
(`CAMERA_FRAME`): z along the optical axis, x right, y down in the image.
"""

from __future__ import annotations

import functools
import hashlib
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.geometry import rpy_matrix, transform

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
HAND_FRAME = "panda_hand"
TCP_FRAME = "panda_hand_tcp"
CAMERA_FRAME = "camera_color_optical_frame"
DEPTH_FRAME = "camera_depth_optical_frame"

# Franka's published limits (the URDF has positions and velocities only).
ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])  # rad/s^2

_CAMERA_FRAMES = (
    # name, parent, xyz, rpy
    ("camera_bottom_screw_frame", HAND_FRAME, (0.045, 0.0, -0.035), (np.pi, -np.pi / 2, 0.0)),
    ("camera_link", "camera_bottom_screw_frame", (0.0, 0.0175, 0.0125), (0.0, 0.0, 0.0)),
    (DEPTH_FRAME, "camera_link", (0.0, 0.0, 0.0), (-np.pi / 2, 0.0, -np.pi / 2)),
    ("camera_color_frame", "camera_link", (0.0, 0.015, 0.0), (0.0, 0.0, 0.0)),
    (CAMERA_FRAME, "camera_color_frame", (0.0, 0.0, 0.0), (-np.pi / 2, 0.0, -np.pi / 2)),
)


class RobotModelError(RuntimeError):
    """The Panda description could not be found or loaded."""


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


def srdf_path() -> Path:
    return panda_description_dir() / "srdf" / "panda.srdf"


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.12g}" for v in values)


@functools.cache
def urdf_path() -> Path:
    """The Panda URDF with absolute mesh paths and the camera frames, cached on disk."""
    source = panda_description_dir() / "urdf" / "panda.urdf"
    text = source.read_text().replace("package://", share_dir().as_posix() + "/")
    root = ET.fromstring(text)
    for name, parent, xyz, rpy in _CAMERA_FRAMES:
        ET.SubElement(root, "link", name=name)
        joint = ET.SubElement(root, "joint", name=f"{name}_joint", type="fixed")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=name)
        ET.SubElement(joint, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
    out_text = ET.tostring(root, encoding="unicode")
    digest = hashlib.sha1(out_text.encode()).hexdigest()[:12]
    out = Path(tempfile.gettempdir()) / f"surfpath-panda-{digest}.urdf"
    if not out.exists():
        tmp = out.with_suffix(f".{id(out_text)}.tmp")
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


# The mount as constants, so geometry code needs no robot model.
T_HAND_CAMERA = _chain(["camera_bottom_screw_frame", "camera_link", "camera_color_frame",
                        CAMERA_FRAME])
T_HAND_DEPTH = _chain(["camera_bottom_screw_frame", "camera_link", DEPTH_FRAME])
T_HAND_TCP = transform(t=[0.0, 0.0, 0.1034])
T_TCP_CAMERA = np.linalg.inv(T_HAND_TCP) @ T_HAND_CAMERA


@dataclass(frozen=True)
class JointLimits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


def joint_limits() -> JointLimits:
    """Position and velocity limits of the seven arm joints, read from the URDF."""
    root = ET.parse(panda_description_dir() / "urdf" / "panda.urdf").getroot()
    lower, upper, velocity = [], [], []
    for name in ARM_JOINTS:
        limit = root.find(f"joint[@name='{name}']/limit")
        lower.append(float(limit.get("lower")))
        upper.append(float(limit.get("upper")))
        velocity.append(float(limit.get("velocity")))
    return JointLimits(np.array(lower), np.array(upper), np.array(velocity),
                       ACCELERATION_LIMITS.copy())


@dataclass(frozen=True)
class LinkMesh:
    link: str
    path: Path
    T_link_mesh: np.ndarray


def collision_meshes() -> list[LinkMesh]:
    """Collision mesh file and offset of every Panda link (for rendering and collisions)."""
    root = ET.parse(urdf_path()).getroot()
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
            out.append(LinkMesh(link.get("name"), Path(mesh.get("filename")),
                                transform(rpy_matrix(*rpy), xyz)))
    return out


class PandaModel:
    """placo's model of the Panda with the camera frames; forward kinematics on it."""

    def __init__(self) -> None:
        import placo  # heavy import, only where a model is built

        self.placo = placo
        self.robot = placo.RobotWrapper(str(urdf_path()), placo.Flags.ignore_collisions)
        self.limits = joint_limits()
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
