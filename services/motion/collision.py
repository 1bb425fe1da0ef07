"""Collision checks of a Panda configuration: against itself and against the scene.

The Panda's collision meshes (URDF) go into a pinocchio GeometryModel with every pair
of links, minus the pairs the SRDF disables (adjacent links, pairs that never touch).
The D435 on the hand is added as a box, checked against the links it can swing into.
Scene objects are world-fixed geometry: "object" and "distractor" meshes as BVH models,
flat "ground" meshes as a slab below their surface, so a link under the floor counts too.
The base link stands on the ground and is not checked against it.

Moves between configurations are swept, not merely sampled (`segment_reason`): every
configuration of a move lies within the proven clearance of a checked one, so a scene
object cannot slip between two checks. A move is the straight joint-space line, unless
the arm takes another path between two configurations (`move_path`, e.g. franky's
timing): then each chord of that path is swept.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.geometry import transform
from common.robot import ARM_JOINTS, HAND_FRAME, hand_screw, srdf_path, urdf_path

log = logging.getLogger(__name__)

CAMERA_BODY = "camera_d435"
# The D435 body (90 x 25 x 25 mm) in its bottom screw frame: x out of the glass, y along
# the long side, z up from the screw; the screw sits under the middle of the body. Its
# depth is taken as 20 mm because the Panda's collision hulls are already inflated: with
# 25 mm the original's left_extended_low start pose would touch link 5.
_CAMERA_SIZE = (0.020, 0.090, 0.025)
_CAMERA_CENTRE = (-0.006, 0.0, 0.0125)
# Links the camera is mounted on or right beside: contact with them is the mount itself.
_CAMERA_MOUNT_LINKS = ("panda_hand", "panda_link7", "panda_leftfinger", "panda_rightfinger",
                       "panda_link6")
_FLAT_M = 0.01  # a ground mesh thinner than this is a floor: checked as a slab
_SLAB_M = 1.0
_FINGER_OPENING = 0.04
# Joint-space spacing of the configurations checked along a move, for self-collisions.
SEGMENT_STEP_RAD = 0.05
# Closer to the scene than MIN_CLEARANCE_M counts as contact, for a target as for a move.
# Along a move, a configuration is checked for the clearance its part of the sweep needs,
# at most MAX_CLEARANCE_M, then a quarter of that ... down to MIN_CLEARANCE_M.
MIN_CLEARANCE_M = 0.001
MAX_CLEARANCE_M = 64 * MIN_CLEARANCE_M


@dataclass(frozen=True)
class Obstacle:
    """A world-frame triangle mesh the arm must not touch."""

    name: str
    role: str
    vertices: np.ndarray  # (V, 3)
    triangles: np.ndarray  # (T, 3)


def obstacles_from_meshes(meshes: Iterable[Any], role: str = "object",
                          prefix: str = "mesh") -> list[Obstacle]:
    """Obstacles from open3d TriangleMeshes (world frame)."""
    out = []
    for i, mesh in enumerate(meshes):
        out.append(Obstacle(f"{prefix}{i}", role, np.asarray(mesh.vertices, dtype=float),
                            np.asarray(mesh.triangles, dtype=np.int64)))
    return out


def obstacles_from_scene(scene: Any) -> list[Obstacle]:
    """Obstacles from a `common.scene.Scene` (objects with name, role and mesh)."""
    return [Obstacle(o.name, o.role, np.asarray(o.mesh.vertices, dtype=float),
                     np.asarray(o.mesh.triangles, dtype=np.int64)) for o in scene.objects]


def load_scene_obstacles(name_or_path: str) -> list[Obstacle]:
    from common.scene import load_scene

    return obstacles_from_scene(load_scene(name_or_path))


def aabb_corners(box: Any) -> np.ndarray:
    """(8, 3) corners of a coal AABB."""
    return np.array([[x, y, z] for x in (box.min_[0], box.max_[0])
                     for y in (box.min_[1], box.max_[1]) for z in (box.min_[2], box.max_[2])])


class CollisionChecker:
    """Self-collision and scene collision of arm configurations q (7,)."""

    def __init__(self, obstacles: Iterable[Obstacle] = (), self_collisions: bool = True,
                 move_path: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):
        import coal
        import pinocchio as pin

        self._pin = pin
        self.move_path = move_path  # (q0, q1) -> (M, 7) from q0 to q1; None: the line
        t0 = time.perf_counter()
        self.model = pin.buildModelFromUrdf(str(urdf_path()))
        self.geom = pin.buildGeomFromUrdf(self.model, str(urdf_path()), pin.GeometryType.COLLISION)
        self._arm_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q
                                    for n in ARM_JOINTS])
        self._q = pin.neutral(self.model)
        for name in ("panda_finger_joint1", "panda_finger_joint2"):
            jid = self.model.getJointId(name)
            if jid < self.model.njoints:
                self._q[self.model.joints[jid].idx_q] = _FINGER_OPENING
        robot_ids = list(range(len(self.geom.geometryObjects)))
        if self_collisions:
            self.geom.addAllCollisionPairs()
            pin.removeCollisionPairs(self.model, self.geom, str(srdf_path()))
        camera_id = self._add_camera(coal)
        for gid in robot_ids:
            if self._link(gid) not in _CAMERA_MOUNT_LINKS and self_collisions:
                self.geom.addCollisionPair(pin.CollisionPair(gid, camera_id))
        robot_ids.append(camera_id)
        self.obstacles = list(obstacles)
        for obstacle in self.obstacles:
            oid = self._add_obstacle(coal, obstacle)
            for gid in robot_ids:
                if obstacle.role == "ground" and self._link(gid) == "panda_link0":
                    continue
                self.geom.addCollisionPair(pin.CollisionPair(gid, oid))
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.geom)
        self.pairs = len(self.geom.collisionPairs)
        self._obstacle_pairs = [k for k, pair in enumerate(self.geom.collisionPairs)
                                if self._link(pair.second).startswith("obstacle:")]
        self._margin = 0.0
        self.checks = 0  # configurations checked so far, for benchmarks
        # The last move's ends and their clearances: a path's moves share them.
        self._ends: dict[bytes, tuple[float, str]] = {}
        self.reach = self._reach()
        log.debug("collision model: %d geometries, %d pairs, %d obstacles in %.0f ms",
                  len(self.geom.geometryObjects), self.pairs, len(self.obstacles),
                  (time.perf_counter() - t0) * 1e3)

    def _reach(self) -> np.ndarray:
        """(7,) for each arm joint, an upper bound on the distance from its origin to any
        point of the arm beyond it, at any configuration: joint offsets down the chain plus
        each body's farthest corner (of its bounding box) from the joint it rides on."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, self._q)
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.geom_data)
        arm = [self.model.getJointId(n) for n in ARM_JOINTS]
        offsets = [float(np.linalg.norm(self.model.jointPlacements[j].translation)) for j in arm]
        reach = np.zeros(7)
        for gid, obj in enumerate(self.geom.geometryObjects):
            joint = obj.parentJoint
            while joint not in arm and joint > 0:
                joint = self.model.parents[joint]  # fingers ride on joint 7
            if joint == 0:
                continue  # the base and the scene do not move
            k = arm.index(joint)
            obj.geometry.computeLocalAABB()
            corners = aabb_corners(obj.geometry.aabb_local)
            joint_to_body = self.data.oMi[joint].actInv(self.geom_data.oMg[gid])
            far = np.linalg.norm(corners @ joint_to_body.rotation.T
                                 + joint_to_body.translation, axis=1).max()
            for j in range(k + 1):
                reach[j] = max(reach[j], sum(offsets[j + 1:k + 1]) + far)
        return reach

    def sweep_m(self, q0: np.ndarray, q1: np.ndarray) -> float:
        """An upper bound on how far any point of the arm moves on the straight
        joint-space move q0 -> q1: each joint turns its distal bodies by at most
        |dq_j| * reach_j."""
        return float(np.abs(np.asarray(q1, dtype=float) - q0) @ self.reach)

    def _link(self, gid: int) -> str:
        obj = self.geom.geometryObjects[gid]
        if obj.name == CAMERA_BODY:
            return CAMERA_BODY
        if obj.parentJoint == 0 and obj.name.startswith("obstacle:"):
            return obj.name
        return self.model.frames[obj.parentFrame].name

    def _add_camera(self, coal: Any) -> int:
        pin = self._pin
        hand = self.model.getFrameId(HAND_FRAME)
        frame = self.model.frames[hand]
        T_hand_box = hand_screw() @ transform(t=_CAMERA_CENTRE)
        placement = frame.placement * pin.SE3(T_hand_box[:3, :3], T_hand_box[:3, 3])
        obj = pin.GeometryObject(CAMERA_BODY, frame.parentJoint, hand, placement,
                                 coal.Box(*_CAMERA_SIZE))
        return self.geom.addGeometryObject(obj)

    def _add_obstacle(self, coal: Any, obstacle: Obstacle) -> int:
        pin = self._pin
        v = obstacle.vertices
        lo, hi = v.min(axis=0), v.max(axis=0)
        if obstacle.role == "ground" and hi[2] - lo[2] < _FLAT_M:
            size = np.maximum(hi - lo, 1e-3)
            size[2] = _SLAB_M
            centre = (lo + hi) / 2.0
            centre[2] = hi[2] - _SLAB_M / 2.0
            shape = coal.Box(*size)
            placement = pin.SE3(np.eye(3), centre)
        else:
            shape = coal.BVHModelOBBRSS()
            shape.beginModel(len(obstacle.triangles), len(v))
            shape.addVertices(np.ascontiguousarray(v))
            shape.addTriangles(np.ascontiguousarray(obstacle.triangles))
            shape.endModel()
            placement = pin.SE3.Identity()
        obj = pin.GeometryObject(f"obstacle:{obstacle.name}", 0, 0, placement, shape)
        return self.geom.addGeometryObject(obj)

    def collisions(self, q: np.ndarray, first_only: bool = True,
                   margin: float = 0.0) -> list[tuple[str, str]]:
        """Colliding (body, body) pairs at arm configuration q; obstacles as "obstacle:NAME".
        With `margin`, a body closer than that to the scene counts as touching it."""
        pin = self._pin
        self._set_margin(margin)
        self.checks += 1
        full = self._q.copy()
        full[self._arm_index] = q
        if not pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, full,
                                     first_only):
            return []
        out = []
        for k, result in enumerate(self.geom_data.collisionResults):
            if result.isCollision():
                pair = self.geom.collisionPairs[k]
                out.append((self._link(pair.first), self._link(pair.second)))
                if first_only:
                    break
        return out

    def _set_margin(self, margin: float) -> None:
        if margin != self._margin:
            for k in self._obstacle_pairs:
                self.geom_data.collisionRequests[k].security_margin = margin
            self._margin = margin

    def reason(self, q: np.ndarray, margin: float = MIN_CLEARANCE_M) -> str:
        """"" when q is collision-free and at least `margin` from the scene, else which
        links / which object collide."""
        hits = self.collisions(q, margin=margin)
        if not hits:
            return ""
        a, b = hits[0]
        if b.startswith("obstacle:"):
            name = b.split(":", 1)[1]
            role = next((o.role for o in self.obstacles if o.name == name), "object")
            touching = not margin or self.collisions(q, margin=0.0)
            near = "touches" if touching else f"comes within {margin * 1e3:.1f} mm of"
            return f"collision: {a} {near} scene {role} '{name}'"
        return f"self-collision: {a} touches {b}"

    def check_many(self, Q: np.ndarray) -> list[str]:
        return [self.reason(q) for q in np.asarray(Q, dtype=float)]

    def _clearance(self, q: np.ndarray, wanted: float) -> tuple[float, str]:
        """The clearance q keeps from the scene, with no self-collision: 1.5 x `wanted` (within
        MIN_CLEARANCE_M .. MAX_CLEARANCE_M) when q keeps it, else the largest of a quarter
        of it, a sixteenth ... that q keeps, not below MIN_CLEARANCE_M; (0, why) when there
        is none. Asking for what the sweep needs keeps both the checks and their margins
        (a wider margin is a costlier query near a large mesh) small."""
        margin = min(max(1.5 * wanted, MIN_CLEARANCE_M), MAX_CLEARANCE_M)
        while True:
            reason = self.reason(q, margin)
            if not reason:
                return margin, ""
            if reason.startswith("self-collision"):
                return 0.0, reason
            if margin <= MIN_CLEARANCE_M:
                return 0.0, self.reason(q, margin=0.0) or reason  # touching, or that close
            margin = max(margin / 4, MIN_CLEARANCE_M)

    def segment_reason(self, q0: np.ndarray, q1: np.ndarray,
                       step_rad: float = SEGMENT_STEP_RAD) -> str:
        """"" when the whole move q0 -> q1 is collision-free: the straight line, or every
        chord of `move_path`."""
        if self.move_path is None:
            return self._line_reason(q0, q1, step_rad)
        points = self.move_path(np.asarray(q0, dtype=float), np.asarray(q1, dtype=float))
        for k, (a, b) in enumerate(zip(points, points[1:])):
            reason = self._line_reason(a, b, step_rad)
            if reason and len(points) > 2:
                return f"{reason} (part {k + 1} of {len(points) - 1} of the arm's path)"
            if reason:
                return reason
        return ""

    def _line_reason(self, q0: np.ndarray, q1: np.ndarray, step_rad: float) -> str:
        """"" when the whole straight joint-space move q0 -> q1 is collision-free.

        Swept, by bisection: a configuration that keeps a clearance c from the scene
        clears every configuration within c of it in `sweep_m`, so an interval whose
        ends keep c_a and c_b is clear once its sweep is at most c_a + c_b (and, for
        self-collisions, its joint change at most `step_rad`); otherwise its midpoint is
        checked, for the clearance that would clear both halves, and both halves in turn.
        A clearance that is not kept is quartered as needed, so a move may pass close to
        the scene; closer than MIN_CLEARANCE_M, or starting or ending that close, counts as
        a collision."""
        q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
        half_sweep = self.sweep_m(q0, q1) / 2
        ends = {}
        for name, q in (("start", q0), ("end", q1)):
            key = q.tobytes()
            clearance, reason = ends[key] = self._ends.get(key) or self._clearance(q, half_sweep)
            if not clearance:
                return f"{reason} at the {name} of the move"
        self._ends = ends
        stack = [(0.0, 1.0, q0, q1, ends[q0.tobytes()][0], ends[q1.tobytes()][0])]
        while stack:
            fa, fb, a, b, ca, cb = stack.pop()
            sweep = self.sweep_m(a, b)
            if sweep <= ca + cb and np.abs(b - a).max() <= step_rad:
                continue
            fc, c = (fa + fb) / 2, (a + b) / 2
            cc, reason = self._clearance(c, sweep / 2 - min(ca, cb))
            if not cc:
                return f"{reason} on the way ({fc:.0%} of the move)"
            stack += [(fc, fb, c, b, cc, cb), (fa, fc, a, c, ca, cc)]  # left half first
        return ""
