"""One small, valid message of every recorded type, on its key: a synthetic session.

The scene is a tilted sheet 0.5 m in front of the robot, seen by a camera 0.4 m above
it; the messages are consistent with each other (the profiles lie on the cloud, the
targets at the standoff above them) so that tests and the viewer show a real picture.
Used by the recorder, replay, export and viewer tests and by the benchmark.
"""

from __future__ import annotations

import time

import numpy as np

from common import messages as m
from common.camera import intrinsics
from common.config import CameraConfig
from common.geometry import matrix_to_pose7, pose7_to_matrix
from common.keys import Keys
from common.robot import ARM_JOINTS, hand_camera, tcp_camera
from services.session.coverage import find_gaps
from services.session.shots import make_shot

STANDOFF_M = 0.25


def camera_K(width: int, height: int) -> np.ndarray:
    """The default camera model's K at a (small) image size."""
    return intrinsics(CameraConfig(width=width, height=height))[0]


def looking_down(position: np.ndarray) -> np.ndarray:
    """Camera pose over the sheet: optical z down, x along world -y."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = position
    return T


def rgbd_frame(seq: int, width: int = 64, height: int = 48, stamp: float | None = None,
               rng: np.random.Generator | None = None) -> m.RgbdFrame:
    rng = rng or np.random.default_rng(seq)
    v, u = np.mgrid[0:height, 0:width]
    depth = (400 + 50 * u / width + rng.normal(0, 2, (height, width))).astype(np.uint16)
    color = np.stack([u * 255 // max(width - 1, 1), v * 255 // max(height - 1, 1),
                      np.full_like(u, 128)], axis=-1).astype(np.uint8)
    kwargs = {} if stamp is None else {"stamp": stamp}
    return m.RgbdFrame(camera_id="d435", seq=seq, width=width, height=height,
                       K=camera_K(width, height), depth=depth, depth_scale=0.001, color=color,
                       T_world_camera=looking_down(np.array([0.5, 0.0, 0.45])), **kwargs)


def sheet(n_side: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals of a 0.3 m sheet tilted about y, centred at (0.5, 0, 0.05)."""
    s = np.linspace(-0.15, 0.15, n_side)
    x, y = np.meshgrid(s, s, indexing="ij")
    z = 0.05 + 0.2 * x
    points = np.column_stack([0.5 + x.ravel(), y.ravel(), z.ravel()])
    normal = np.array([-0.2, 0.0, 1.0]) / np.linalg.norm([-0.2, 0.0, 1.0])
    return points, np.tile(normal, (len(points), 1))


def _quat_from_z(z_axes: np.ndarray) -> np.ndarray:
    """Unit quaternions (xyzw) of the shortest rotations taking [0, 0, 1] onto each row."""
    from scipy.spatial.transform import Rotation

    z = z_axes / np.linalg.norm(z_axes, axis=1, keepdims=True)
    axis = np.cross([0.0, 0.0, 1.0], z)
    sin = np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.arctan2(sin, z[:, 2:3])
    rotvec = np.where(sin > 1e-12, axis / np.maximum(sin, 1e-12) * angle, 0.0)
    return Rotation.from_rotvec(rotvec).as_quat()


def session_messages(keys: Keys, request_id: str = "req-1", session_id: str = "session-1",
                     t0: float | None = None) -> list[tuple[str, m.Message]]:
    """Every message type once (frames and joint states a few times), stamped from t0 (now)."""
    points, normals = sheet()
    out: list[tuple[str, m.Message]] = []
    t = time.time() if t0 is None else t0

    def tick(dt: float = 0.05) -> float:
        nonlocal t
        t += dt
        return t

    out.append((keys.camera_info("d435"), m.CameraInfo(
        camera_id="d435", stamp=tick(), model="D435", width=64, height=48,
        K=camera_K(64, 48), depth_scale=0.001, fps=30.0, depth_min_m=0.2, depth_max_m=1.0,
        T_hand_camera=hand_camera())))
    out.append((keys.session_command, m.SessionCommand(
        request_id=session_id, command="inspect", args={"samples": 1, "mode": "centre-x"})))
    out.append((keys.session_status, m.SessionStatus(
        stamp=tick(), request_id=session_id, state="running", step="capture")))
    out.append((keys.capture, m.CaptureRequest(request_id=request_id, samples=2,
                                               session_id=session_id)))
    for seq in range(3):
        out.append((keys.camera_frame("d435"), rgbd_frame(seq, stamp=tick(1 / 30))))
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    for seq in range(5):
        out.append((keys.joint_state, m.JointState(
            stamp=tick(0.01), seq=seq, names=list(ARM_JOINTS), position=q0 + 0.05 * seq,
            velocity=np.full(7, 0.05), moving=True)))
    viewpoint = np.array([0.5, 0.0, 0.45])
    colors = np.tile(np.array([[200, 180, 90]], np.uint8), (len(points), 1))
    out.append((keys.cloud, m.PointCloud(
        stamp=tick(), request_id=request_id, points=points, normals=normals, colors=colors,
        viewpoint=viewpoint, sample_counts=[400, 400], kept_samples=[0, 1],
        session_id=session_id, timings_ms={"capture": 60.0, "merge": 4.0})))
    for stage in ("cropped", "downsampled"):
        out.append((keys.debug(stage), m.PointCloud(
            stamp=tick(0.01), request_id=request_id, label=stage, points=points[::2],
            viewpoint=viewpoint, session_id=session_id)))
    ground = np.column_stack([np.full(40, 0.9), np.linspace(-0.2, 0.2, 40), np.zeros(40)])
    all_points = np.vstack([points, ground])
    labels = np.concatenate([np.zeros(len(points), np.int32), np.ones(40, np.int32)])
    out.append((keys.clusters, m.Clusters(
        stamp=tick(), request_id=request_id, points=all_points,
        normals=np.vstack([normals, np.tile([0.0, 0.0, 1.0], (40, 1))]), labels=labels,
        ids=np.array([0, 1], np.int32), sizes=np.array([len(points), 40], np.int32),
        centroids=np.array([points.mean(0), ground.mean(0)]),
        extents=np.array([np.ptp(points, 0), np.ptp(ground, 0)]), selected=[0],
        viewpoint=viewpoint, session_id=session_id, timings_ms={"dbscan": 19.0})))
    out.append((keys.profile_request, m.ProfileRequest(request_id=request_id,
                                                       session_id=session_id)))
    on_profile = np.abs(points[:, 1]) < 1e-9 + np.abs(points[:, 1]).min()
    prof_pts, prof_nrm = points[on_profile], normals[on_profile]
    out.append((keys.profiles, m.Profiles(
        stamp=tick(), request_id=request_id, mode="centre-x", axes=["x"], slice_indices=[10],
        points=prof_pts, normals=prof_nrm, profile_ids=np.zeros(len(prof_pts), np.int32),
        viewpoint=viewpoint, session_id=session_id, timings_ms={"slice": 2.5})))
    cam_pos = prof_pts + STANDOFF_M * prof_nrm
    quat = _quat_from_z(-prof_nrm)
    camera_poses = np.hstack([cam_pos, quat])
    tcp = np.array([matrix_to_pose7(pose7_to_matrix(p) @ np.linalg.inv(tcp_camera()))
                    for p in camera_poses])
    n = len(camera_poses)
    out.append((keys.targets, m.InspectionTargets(
        stamp=tick(), request_id=request_id, camera_poses=camera_poses, tcp_poses=tcp,
        surface_points=prof_pts, normals=prof_nrm, profile_ids=np.zeros(n, np.int32),
        parameters={"standoff": STANDOFF_M, "spacing": 0.01},
        path_length_m=float(np.linalg.norm(np.diff(cam_pos, axis=0), axis=1).sum()),
        session_id=session_id, timings_ms={"targets": 1.2})))
    reachable = np.arange(n) % 4 != 3
    times = np.linspace(0.0, 2.0, 11)
    out.append((keys.motion_plan, m.MotionPlan(
        stamp=tick(), request_id=request_id, frame="camera", q=np.tile(q0, (n, 1)),
        reachable=reachable, reasons=["" if r else "out of reach" for r in reachable],
        position_error_mm=np.where(reachable, 0.5, 40.0), orientation_error_deg=np.full(n, 0.1),
        iterations=np.full(n, 60, np.int32), times=times,
        trajectory=q0 + np.outer(times, np.full(7, 0.01)),
        target_times=np.linspace(0.0, 2.0, int(reachable.sum())), cycle_time_s=2.0,
        timings_ms={"ik": 35.0, "trajectory": 3.0})))
    out.append((keys.motion_command, m.MotionCommand(request_id="move-1", command="execute",
                                                     plan_request_id=request_id)))
    out.append((keys.motion_result, m.MotionResult(
        stamp=tick(), request_id="move-1", command="execute", status="completed",
        executed_targets=int(reachable.sum()), total_targets=n, duration_s=2.0)))
    shot_at = pose7_to_matrix(camera_poses[:1])[0]
    out.append((keys.shot, make_shot(
        rgbd_frame(3, stamp=tick()), session_id=session_id, target=0, profile_id=0, attempt=1,
        T_world_camera_planned=shot_at, q=q0, T_world_camera=shot_at,
        surface_point=prof_pts[0], normal=prof_nrm[0])))
    seen = np.where(np.arange(len(points)) % 5 == 0, 0, 1).astype(np.int32)
    through = np.where(np.arange(len(points)) % 10 == 0, 2, 0).astype(np.int32)
    gaps = find_gaps(points[through == 0], seen[through == 0] > 0, 0.016)
    out.append((keys.coverage, m.CoverageMap(
        stamp=tick(), request_id=session_id, spacing_m=0.016, points=points, normals=normals,
        inspected_by=seen, seen_through=through, shots=1,
        inspected_share=float((seen[through == 0] > 0).mean()),
        gap_centroids=gaps.centroids, gap_extents=gaps.extents, gap_areas_m2=gaps.areas_m2,
        gap_patches=gaps.patches)))
    out.append((keys.error, m.ErrorReport(stamp=tick(), service="motion",
                                          key=keys.motion_plan, reason="3 targets unreachable",
                                          request_id=request_id)))
    out.append((keys.session_status, m.SessionStatus(
        stamp=tick(), request_id=session_id, state="done", step="move", progress=1.0,
        outcome={"targets": n})))
    return out

