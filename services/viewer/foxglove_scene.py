"""Messages to Foxglove's well-known schemas, one plain function per message type, shared
by `surfpath export --foxglove` (an MCAP file) and `surfpath view --foxglove` (a WebSocket).

The content is the Rerun scene's (services/viewer/scene.py, whose texts and colours it
shares) in Foxglove's terms. Frames:
`world` is the robot base; the Panda's links keep their URDF names; each camera frame's
own pose is the frame `<camera_id>` (e.g. `d435`: z along the optical axis, x right, y
down). Topics:

    /tf                        FrameTransforms  world -> panda_link0 -> ... -> panda_hand ->
                                                camera_color_optical_frame, from each
                                                JointState by forward kinematics; and
                                                world -> <camera_id> from each RgbdFrame
    /robot                     SceneUpdate      the Panda's collision meshes on its links
                                                (with the first JointState)
    /camera/<id>/color         RawImage         rgb8, in frame <camera_id>
    /camera/<id>/depth         RawImage         16UC1 (depth units: see the calibration log)
    /camera/<id>/calibration   CameraCalibration  from each frame's K
    /cloud                     PointCloud       the sampler's merged cloud (x y z rgba)
    /cloud/viewpoint           SceneUpdate      where the camera saw it from
    /debug/<stage>             PointCloud       pipeline stages (when debug is on)
    /clusters                  PointCloud       x y z rgba (by cluster; noise grey) cluster
    /clusters/boxes            SceneUpdate      a box per cluster, the object's white
    /profiles                  SceneUpdate      a line strip per profile
    /targets                   SceneUpdate      an arrow per target along the optical axis,
                                                the path as a line strip; once planned,
                                                reachable green, unreachable red
    /targets/surface           PointCloud       the surface points the targets look at
    /plan                      SceneUpdate      planned targets: reachable green, unreachable
                                                red, joined in visiting order
    /shot/color                RawImage         each shot's colour (rgb8), in frame `shot`
    /shot/calibration          CameraCalibration  its K; /tf carries world -> shot, the
                                                measured pose
    /coverage                  PointCloud       the object's patches, x y z rgba (the heat
                                                map: red none, yellow one, green the most
                                                shots; grey seen through, no surface),
                                                `inspected_by` and `seen_through`
    /coverage/gaps             SceneUpdate      a box per gap, with its area
    /log/<source>              Log              errors, session, motion, commands, camera,
                                                shots, coverage
    /timings/<MessageType>     JSON             {stage: milliseconds} of each message

Everything here is a plain function message -> Foxglove message except `FoxgloveScene`,
which holds what a message needs from earlier ones (the robot model, the targets a plan
refers to, the time of the last frame shown), and `FoxgloveSink`, which opens a channel
per topic on a Foxglove context (an MCAP writer or a WebSocket server is its sink).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
from foxglove import channels as fc
from foxglove import messages as fm
from scipy.spatial.transform import Rotation

from common import messages as m
from common.geometry import matrix_to_pose7, pose7_to_matrix, transform
from common.keys import Keys
from common.robot import ARM_JOINTS, CAMERA_FRAME, TCP_FRAME, collision_meshes, urdf_path
from services.viewer.scene import (
    REACHABLE,
    TARGET_ARROW_M,
    UNREACHABLE,
    _runs,
    camera_info_text,
    command_text,
    coverage_colors,
    coverage_text,
    error_text,
    motion_result_text,
    palette,
    plan_text,
    session_text,
    shot_text,
)

WORLD_FRAME = "world"
TF_TOPIC = "/tf"
SHOT_FRAME = "shot"
ROBOT_TOPIC = "/robot"
TARGET_COLOUR = (250, 200, 40)
SURFACE_COLOUR = (250, 120, 40)
ROBOT_COLOUR = (0.85, 0.85, 0.88, 1.0)
# An arrow points along its pose's x; a camera looks along its z: rotate x onto z.
R_CAMERA_ARROW = Rotation.from_euler("y", -90.0, degrees=True).as_matrix()
TIMINGS_SCHEMA = {"type": "object", "additionalProperties": {"type": "number"},
                  "description": "stage timings of one message, milliseconds"}

Output = tuple[str, Any]  # (topic, Foxglove message or, for a JSON channel, a dict)


def stamp(seconds: float) -> fm.Timestamp:
    return fm.Timestamp.from_epoch_secs(float(seconds))


def colour(rgb: tuple[float, ...], alpha: float = 1.0) -> fm.Color:
    """A Foxglove colour from 0..255 RGB."""
    return fm.Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=alpha)


def pose(pose7: np.ndarray) -> fm.Pose:
    x, y, z, qx, qy, qz, qw = (float(v) for v in pose7)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z),
                   orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def point(p: np.ndarray) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def frame_transform(parent: str, child: str, T_parent_child: np.ndarray,
                    time_s: float) -> fm.FrameTransform:
    x, y, z, qx, qy, qz, qw = (float(v) for v in matrix_to_pose7(T_parent_child))
    return fm.FrameTransform(timestamp=stamp(time_s), parent_frame_id=parent,
                             child_frame_id=child, translation=fm.Vector3(x=x, y=y, z=z),
                             rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def packed_cloud(points: np.ndarray, colors: np.ndarray | None, frame_id: str, time_s: float,
                 extra: dict[str, np.ndarray] | None = None) -> fm.PointCloud:
    """x y z (float32) and red green blue alpha (uint8) per point, plus int32 `extra`
    fields; one numpy record array, so no per-point Python."""
    extra = extra or {}
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                      ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
                     + [(name, "<i4") for name in extra])
    rows = np.zeros(len(points), dtype)
    for i, axis in enumerate("xyz"):
        rows[axis] = points[:, i]
    rgb = np.broadcast_to(np.asarray(colors if colors is not None else (255, 255, 255),
                                     np.uint8), (len(points), 3))
    for i, name in enumerate(("red", "green", "blue")):
        rows[name] = rgb[:, i]
    rows["alpha"] = 255
    for name, values in extra.items():
        rows[name] = values
    types = {"<f4": fm.PackedElementFieldNumericType.Float32,
             "|u1": fm.PackedElementFieldNumericType.Uint8,
             "<i4": fm.PackedElementFieldNumericType.Int32}
    fields = [fm.PackedElementField(name=name, offset=dtype.fields[name][1],
                                    type=types[dtype.fields[name][0].str])
              for name in dtype.names]
    return fm.PointCloud(timestamp=stamp(time_s), frame_id=frame_id,
                         pose=pose(np.array([0, 0, 0, 0, 0, 0, 1.0])),
                         point_stride=dtype.itemsize, fields=fields, data=rows.tobytes())


# --------------------------------------------------------------------------------------
# The robot


@dataclass(frozen=True)
class RobotTree:
    """The Panda's kinematic tree: (parent, child) links of every URDF joint, in file order."""

    root: str
    edges: tuple[tuple[str, str], ...]

    @classmethod
    def from_urdf(cls) -> RobotTree:
        root = ET.parse(urdf_path()).getroot()
        edges = tuple((j.find("parent").get("link"), j.find("child").get("link"))
                      for j in root.findall("joint"))
        children = {c for _, c in edges}
        return cls(next(p for p, _ in edges if p not in children), edges)


def joint_state_transforms(msg: m.JointState, panda: Any, tree: RobotTree) -> fm.FrameTransforms:
    """world -> base and every parent -> child link of the tree at the message's joint
    angles (forward kinematics on placo's model; joints it does not carry keep theirs)."""
    values = dict(zip(msg.names, msg.position))
    q = panda.q()
    for i, name in enumerate(ARM_JOINTS):
        if name in values:
            q[i] = values[name]
    panda.set_q(q)
    links = [tree.root] + [c for _, c in tree.edges]
    T_world = {name: panda.T_world(name) for name in links}
    parents = np.array([T_world[p] for p, _ in tree.edges])
    children = np.array([T_world[c] for _, c in tree.edges])
    T_parent_child = np.linalg.inv(parents) @ children
    return fm.FrameTransforms(transforms=[
        frame_transform(WORLD_FRAME, tree.root, T_world[tree.root], msg.stamp),
        *(frame_transform(p, c, T, msg.stamp)
          for (p, c), T in zip(tree.edges, T_parent_child))])


def robot_model(time_s: float) -> fm.SceneUpdate:
    """The Panda's collision meshes (STL), each locked to its link's frame, so the robot
    moves with the frame tree."""
    entities = []
    for mesh in collision_meshes():
        entities.append(fm.SceneEntity(
            timestamp=stamp(time_s), frame_id=mesh.link, id=f"robot/{mesh.link}",
            frame_locked=True,
            models=[fm.ModelPrimitive(pose=pose(matrix_to_pose7(mesh.T_link_mesh)),
                                      scale=fm.Vector3(x=1.0, y=1.0, z=1.0),
                                      color=fm.Color(r=ROBOT_COLOUR[0], g=ROBOT_COLOUR[1],
                                                     b=ROBOT_COLOUR[2], a=ROBOT_COLOUR[3]),
                                      override_color=True, media_type="model/stl",
                                      data=mesh.path.read_bytes())]))
    return fm.SceneUpdate(entities=entities)


# --------------------------------------------------------------------------------------
# Camera


def camera_transform(msg: m.RgbdFrame) -> fm.FrameTransforms:
    return fm.FrameTransforms(transforms=[
        frame_transform(WORLD_FRAME, msg.camera_id, msg.T_world_camera, msg.stamp)])


def color_image(msg: m.RgbdFrame) -> fm.RawImage:
    return fm.RawImage(timestamp=stamp(msg.stamp), frame_id=msg.camera_id, width=msg.width,
                       height=msg.height, encoding="rgb8", step=msg.width * 3,
                       data=msg.color.tobytes())


def depth_image(msg: m.RgbdFrame) -> fm.RawImage:
    depth = msg.depth.astype("<u2", copy=False)
    return fm.RawImage(timestamp=stamp(msg.stamp), frame_id=msg.camera_id, width=msg.width,
                       height=msg.height, encoding="16UC1", step=msg.width * 2,
                       data=depth.tobytes())


def calibration(camera_id: str, K: np.ndarray, width: int, height: int, time_s: float,
                distortion_model: str = "none",
                distortion: np.ndarray | None = None) -> fm.CameraCalibration:
    """The camera's K (depth is aligned to colour) and its lens: a Brown-Conrady lens as
    plumb_bob, OpenCV's same model; an inverse Brown-Conrady lens (librealsense's) has no
    Foxglove model and goes as a pinhole."""
    P = np.hstack([K, np.zeros((3, 1))])
    D = ([float(c) for c in distortion] if distortion_model == "brown_conrady"
         and distortion is not None else [0.0] * 5)
    return fm.CameraCalibration(timestamp=stamp(time_s), frame_id=camera_id, width=width,
                                height=height, distortion_model="plumb_bob", D=D,
                                K=[float(v) for v in K.ravel()],
                                R=[float(v) for v in np.eye(3).ravel()],
                                P=[float(v) for v in P.ravel()])


# --------------------------------------------------------------------------------------
# Clouds, clusters, profiles


def point_cloud(msg: m.PointCloud) -> fm.PointCloud:
    return packed_cloud(msg.points, msg.colors, msg.frame_id, msg.stamp)


def viewpoint(msg: m.PointCloud) -> fm.SceneUpdate:
    size = fm.Vector3(x=0.02, y=0.02, z=0.02)
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.stamp), frame_id=msg.frame_id, id="cloud/viewpoint",
        spheres=[fm.SpherePrimitive(pose=pose(np.r_[msg.viewpoint, 0, 0, 0, 1.0]), size=size,
                                    color=colour((255, 255, 255)))])])


def clusters_cloud(msg: m.Clusters) -> fm.PointCloud:
    return packed_cloud(msg.points, palette(msg.labels), WORLD_FRAME, msg.stamp,
                        extra={"cluster": msg.labels})


def cluster_boxes(msg: m.Clusters) -> fm.SceneUpdate:
    selected = np.isin(msg.ids, msg.selected)
    colours = palette(msg.ids)
    colours[selected] = (255, 255, 255)
    cubes, texts = [], []
    for centre, extent, rgb, i, n, chosen in zip(msg.centroids, msg.extents, colours, msg.ids,
                                                msg.sizes, selected):
        at = pose(np.r_[centre, 0, 0, 0, 1.0])
        cubes.append(fm.CubePrimitive(pose=at, size=fm.Vector3(
            x=float(extent[0]), y=float(extent[1]), z=float(extent[2])),
            color=colour(tuple(rgb), 0.25)))
        texts.append(fm.TextPrimitive(pose=at, billboard=True, font_size=12.0,
                                      scale_invariant=True, color=colour(tuple(rgb)),
                                      text=f"{i}{' (object)' if chosen else ''}: {n} pts"))
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.stamp), frame_id=WORLD_FRAME, id="clusters", cubes=cubes,
        texts=texts)])


def shot_outputs(msg: m.Shot) -> list[tuple[str, Any]]:
    """A shot: its measured pose as the frame `shot`, its colour image and calibration."""
    image = fm.RawImage(timestamp=stamp(msg.stamp), frame_id=SHOT_FRAME, width=msg.width,
                        height=msg.height, encoding="rgb8", step=msg.width * 3,
                        data=msg.color.tobytes())
    return [(TF_TOPIC, fm.FrameTransforms(transforms=[
                frame_transform(WORLD_FRAME, SHOT_FRAME, msg.T_world_camera, msg.stamp)])),
            ("/shot/color", image),
            ("/shot/calibration", calibration(SHOT_FRAME, msg.K, msg.width, msg.height,
                                              msg.stamp, msg.distortion_model,
                                              msg.distortion)),
            ("/log/shots", text_log(msg.stamp, fm.LogLevel.Debug, "shots", shot_text(msg)))]


def coverage_outputs(msg: m.CoverageMap) -> list[tuple[str, Any]]:
    cloud = packed_cloud(msg.points, coverage_colors(msg.inspected_by, msg.seen_through),
                         WORLD_FRAME, msg.stamp, extra={"inspected_by": msg.inspected_by,
                                                        "seen_through": msg.seen_through})
    cubes, texts = [], []
    for k, (centre, extent, area) in enumerate(zip(msg.gap_centroids, msg.gap_extents,
                                                   msg.gap_areas_m2), start=1):
        at = pose(np.r_[centre, 0, 0, 0, 1.0])
        cubes.append(fm.CubePrimitive(pose=at, size=fm.Vector3(
            x=float(extent[0]), y=float(extent[1]), z=float(extent[2])),
            color=colour(UNREACHABLE, 0.3)))
        texts.append(fm.TextPrimitive(pose=at, billboard=True, font_size=12.0,
                                      scale_invariant=True, color=colour(UNREACHABLE),
                                      text=f"gap {k}: {area * 1e4:.0f} cm2"))
    gaps = fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.stamp), frame_id=WORLD_FRAME, id="gaps", cubes=cubes, texts=texts)])
    return [("/coverage", cloud), ("/coverage/gaps", gaps),
            ("/log/coverage", text_log(msg.stamp, fm.LogLevel.Info, "coverage",
                                       coverage_text(msg)))]


def profile_lines(msg: m.Profiles) -> fm.SceneUpdate:
    lines = []
    for run in _runs(msg.profile_ids):
        pid = int(msg.profile_ids[run[0]])
        lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.004,
                                      points=[point(p) for p in msg.points[run]],
                                      color=colour(tuple(palette(np.array([pid]))[0]))))
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.stamp), frame_id=WORLD_FRAME, id="profiles", lines=lines)])


# --------------------------------------------------------------------------------------
# Targets and plans


def target_arrows(msg: m.InspectionTargets, reachable: np.ndarray | None = None,
                  time_s: float | None = None) -> fm.SceneUpdate:
    """An arrow per target from its camera position along the optical axis, and the path;
    with a plan's `reachable`, the arrows are reachable green and unreachable red."""
    T_arrow = pose7_to_matrix(msg.camera_poses) @ transform(R_CAMERA_ARROW)
    head = TARGET_ARROW_M * 0.3
    colours = ([colour(TARGET_COLOUR)] * len(T_arrow) if reachable is None else
               [colour(REACHABLE if r else UNREACHABLE) for r in reachable])
    arrows = [fm.ArrowPrimitive(pose=pose(p), shaft_length=TARGET_ARROW_M - head,
                                shaft_diameter=0.003, head_length=head, head_diameter=0.008,
                                color=c)
              for p, c in zip(matrix_to_pose7(T_arrow), colours)]
    path = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.002,
                            points=[point(p) for p in msg.camera_poses[:, :3]],
                            color=colour(TARGET_COLOUR))
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.stamp if time_s is None else time_s), frame_id=WORLD_FRAME,
        id="targets", arrows=arrows, lines=[path] if len(msg.camera_poses) > 1 else [])])


def target_surface(msg: m.InspectionTargets) -> fm.PointCloud:
    return packed_cloud(msg.surface_points, np.array(SURFACE_COLOUR, np.uint8), WORLD_FRAME,
                        msg.stamp)


def plan_markers(msg: m.MotionPlan, positions: np.ndarray) -> fm.SceneUpdate:
    """A sphere per planned target, reachable green and unreachable red, joined in order."""
    colours = [colour(REACHABLE if r else UNREACHABLE) for r in msg.reachable]
    size = fm.Vector3(x=0.016, y=0.016, z=0.016)
    spheres = [fm.SpherePrimitive(pose=pose(np.r_[p, 0, 0, 0, 1.0]), size=size, color=c)
               for p, c in zip(positions, colours)]
    lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.002,
                              points=[point(p) for p in positions], colors=colours)]
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=stamp(msg.stamp), frame_id=WORLD_FRAME, id="plan", spheres=spheres,
        lines=lines if len(positions) > 1 else [])])


# --------------------------------------------------------------------------------------
# Text


def text_log(time_s: float, level: fm.LogLevel, name: str, message: str) -> fm.Log:
    return fm.Log(timestamp=stamp(time_s), level=level, name=name, message=message)


def error_log(msg: m.ErrorReport) -> fm.Log:
    return text_log(msg.stamp, fm.LogLevel.Error, msg.service, error_text(msg))


def session_log(msg: m.SessionStatus) -> fm.Log:
    level = fm.LogLevel.Error if msg.state == "failed" else fm.LogLevel.Info
    return text_log(msg.stamp, level, "session", session_text(msg))


def motion_result_log(msg: m.MotionResult) -> fm.Log:
    level = fm.LogLevel.Info if msg.status == "completed" else fm.LogLevel.Warning
    return text_log(msg.stamp, level, "motion", motion_result_text(msg))


def plan_log(msg: m.MotionPlan) -> fm.Log:
    return text_log(msg.stamp, fm.LogLevel.Info, "motion", plan_text(msg))


def camera_info_log(msg: m.CameraInfo) -> fm.Log:
    return text_log(msg.stamp, fm.LogLevel.Debug, msg.camera_id, camera_info_text(msg))


def command_log(suffix: str, msg: m.Message, time_s: float) -> fm.Log:
    return text_log(time_s, fm.LogLevel.Debug, "commands", command_text(suffix, msg))


# --------------------------------------------------------------------------------------
# One message in, its Foxglove messages out


class FoxgloveScene:
    """Converts bus messages to (topic, Foxglove message) pairs.

    `max_frame_hz` thins camera frames (0: all); `debug` adds the pipeline stages'
    clouds. The Panda model (placo) is built on the first joint state or plan that needs it.
    """

    def __init__(self, keys: Keys, debug: bool = False, max_frame_hz: float = 0.0):
        self.keys, self.debug = keys, debug
        self.min_frame_dt = 1.0 / max_frame_hz if max_frame_hz > 0 else 0.0
        self._last_frame_stamp = -np.inf
        self._targets: dict[str, m.InspectionTargets] = {}
        self._panda: Any = None
        self._tree: RobotTree | None = None
        self._robot_sent = False
        self.converted: dict[str, int] = {}
        self._handlers: dict[type, Callable[[str, Any, float], list[Output]]] = {
            m.RgbdFrame: self._frame, m.CameraInfo: self._camera_info,
            m.JointState: self._joint_state, m.PointCloud: self._cloud,
            m.Clusters: self._clusters, m.Profiles: self._profiles,
            m.InspectionTargets: self._targets_msg, m.MotionPlan: self._plan,
            m.ErrorReport: lambda k, msg, t: [("/log/errors", error_log(msg))],
            m.SessionStatus: lambda k, msg, t: [("/log/session", session_log(msg))],
            m.MotionResult: lambda k, msg, t: [("/log/motion", motion_result_log(msg))],
            m.CaptureRequest: self._command, m.ProfileRequest: self._command,
            m.MotionCommand: self._command, m.SessionCommand: self._command,
            m.Shot: lambda k, msg, t: shot_outputs(msg),
            m.CoverageMap: lambda k, msg, t: coverage_outputs(msg),
        }

    def robot(self, time_s: float) -> list[Output]:
        """The robot's meshes: sent with the first joint state (a recording without
        one has no robot to place), and again to a viewer that joins later."""
        return [(ROBOT_TOPIC, robot_model(time_s))]

    def panda(self) -> Any:
        if self._panda is None:
            from common.robot import PandaModel  # placo: loaded only when needed

            self._panda = PandaModel()
            self._tree = RobotTree.from_urdf()
        return self._panda

    def convert(self, key: str, msg: m.Message, time_s: float) -> list[Output]:
        """The Foxglove messages of one bus message (none when it has nothing to show);
        `time_s` stands in for a message without a stamp."""
        handler = self._handlers.get(type(msg))
        if handler is None:
            return []
        out = handler(key, msg, time_s)
        if out:
            self.converted[msg.TYPE] = self.converted.get(msg.TYPE, 0) + 1
            timings = getattr(msg, "timings_ms", None)
            if timings:
                out.append((f"/timings/{msg.TYPE}", dict(timings)))
        return out

    def _frame(self, key: str, msg: m.RgbdFrame, time_s: float) -> list[Output]:
        if msg.stamp - self._last_frame_stamp < self.min_frame_dt:
            return []  # a 30 fps stream would swamp a live viewer; show a few per second
        self._last_frame_stamp = msg.stamp
        base = f"/camera/{msg.camera_id}"
        return [(TF_TOPIC, camera_transform(msg)), (f"{base}/color", color_image(msg)),
                (f"{base}/depth", depth_image(msg)),
                (f"{base}/calibration",
                 calibration(msg.camera_id, msg.K, msg.width, msg.height, msg.stamp,
                             msg.distortion_model, msg.distortion))]

    def _camera_info(self, key: str, msg: m.CameraInfo, time_s: float) -> list[Output]:
        return [("/log/camera", camera_info_log(msg))]

    def _joint_state(self, key: str, msg: m.JointState, time_s: float) -> list[Output]:
        out = [] if self._robot_sent else self.robot(msg.stamp)
        self._robot_sent = True
        return out + [(TF_TOPIC, joint_state_transforms(msg, self.panda(), self._tree))]

    def _cloud(self, key: str, msg: m.PointCloud, time_s: float) -> list[Output]:
        stage_prefix = self.keys.debug("")
        if key.startswith(stage_prefix):
            if not self.debug:
                return []
            return [(f"/debug/{key[len(stage_prefix):]}", point_cloud(msg))]
        return [("/cloud", point_cloud(msg)), ("/cloud/viewpoint", viewpoint(msg))]

    def _clusters(self, key: str, msg: m.Clusters, time_s: float) -> list[Output]:
        return [("/clusters", clusters_cloud(msg)), ("/clusters/boxes", cluster_boxes(msg))]

    def _profiles(self, key: str, msg: m.Profiles, time_s: float) -> list[Output]:
        return [("/profiles", profile_lines(msg))]

    def _targets_msg(self, key: str, msg: m.InspectionTargets, time_s: float) -> list[Output]:
        self._targets[msg.request_id] = msg
        return [("/targets", target_arrows(msg)), ("/targets/surface", target_surface(msg))]

    def plan_positions(self, msg: m.MotionPlan) -> np.ndarray:
        """Where each planned target is: from its targets message, else forward kinematics."""
        targets = self._targets.get(msg.request_id)
        if targets is not None and len(targets.camera_poses) == len(msg.q):
            poses = targets.camera_poses if msg.frame == "camera" else targets.tcp_poses
            return poses[:, :3]
        frame = CAMERA_FRAME if msg.frame == "camera" else TCP_FRAME
        panda = self.panda()
        return np.array([panda.fk(q, frame)[:3, 3] for q in msg.q]).reshape(-1, 3)

    def _plan(self, key: str, msg: m.MotionPlan, time_s: float) -> list[Output]:
        out = [("/plan", plan_markers(msg, self.plan_positions(msg))),
               ("/log/motion", plan_log(msg))]
        targets = self._targets.get(msg.request_id)
        if targets is not None and len(targets.camera_poses) == len(msg.q):
            out.append(("/targets", target_arrows(targets, msg.reachable, msg.stamp)))
        return out

    def _command(self, key: str, msg: m.Message, time_s: float) -> list[Output]:
        return [("/log/commands", command_log(key[len(self.keys.prefix) + 1:], msg, time_s))]


# Foxglove message type -> the channel that carries it.
CHANNELS: dict[type, Callable[..., Any]] = {
    fm.FrameTransforms: fc.FrameTransformsChannel, fm.SceneUpdate: fc.SceneUpdateChannel,
    fm.PointCloud: fc.PointCloudChannel, fm.RawImage: fc.RawImageChannel,
    fm.CameraCalibration: fc.CameraCalibrationChannel, fm.Log: fc.LogChannel,
}


class FoxgloveSink:
    """A channel per topic on one Foxglove context, opened on the topic's first message."""

    def __init__(self, context: foxglove.Context):
        self.context = context
        self.channels: dict[str, Any] = {}
        self.written: dict[str, int] = {}

    def write(self, topic: str, message: Any, log_time_ns: int) -> None:
        channel = self.channels.get(topic)
        if channel is None:
            if isinstance(message, dict):
                channel = foxglove.Channel(topic, schema=TIMINGS_SCHEMA, context=self.context)
            else:
                channel = CHANNELS[type(message)](topic, context=self.context)
            self.channels[topic] = channel
        channel.log(message, log_time=log_time_ns)
        self.written[topic] = self.written.get(topic, 0) + 1

    def close(self) -> None:
        for channel in self.channels.values():
            channel.close()
