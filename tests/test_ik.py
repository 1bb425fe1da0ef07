"""placo IK on the real Panda model: round trips, reach, limits, free roll, collisions."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from common.config import load_config
from common.geometry import matrix_to_pose7, pose7_to_matrix, rotation_angle_deg
from common.robot import CAMERA_FRAME, TCP_FRAME, joint_limits
from services.motion.collision import CollisionChecker, obstacles_from_meshes
from services.motion.fixtures import wave_sheet_path
from services.motion.ik import IkError, IkSettings, IkSolver

CONFIG = load_config(env={})
SEED = np.array(CONFIG.start_poses["down_med"].joints)
LIMITS = joint_limits()


@pytest.fixture(scope="module")
def solver() -> IkSolver:
    return IkSolver(IkSettings.from_config(CONFIG.motion))


def random_configs(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return LIMITS.lower + rng.random((n, 7)) * (LIMITS.upper - LIMITS.lower)


def fk_poses(solver: IkSolver, Q: np.ndarray, frame: str) -> np.ndarray:
    return np.array([matrix_to_pose7(solver.model.fk(q, frame)) for q in Q])


def assert_errors_honest(solver: IkSolver, poses: np.ndarray, result, frame: str) -> None:
    """The reported errors are those of an independent FK of the returned q."""
    T_goal = pose7_to_matrix(poses)
    for i in np.flatnonzero(result.reachable):
        T = solver.model.fk(result.q[i], frame)
        pos_mm = np.linalg.norm(T[:3, 3] - T_goal[i, :3, 3]) * 1e3
        ang = rotation_angle_deg(T_goal[i, :3, :3], T[:3, :3])
        assert pos_mm <= CONFIG.motion.position_tolerance_mm
        assert pos_mm == pytest.approx(result.position_error_mm[i], abs=1e-6)
        if not result.free_roll:
            assert ang <= CONFIG.motion.orientation_tolerance_deg


@pytest.mark.parametrize("frame,link", [("camera", CAMERA_FRAME), ("tcp", TCP_FRAME)])
def test_round_trip_of_random_configurations(solver: IkSolver, frame: str, link: str) -> None:
    Q = random_configs(220, seed=7)
    poses = fk_poses(solver, Q, link)
    result = solver.solve_path(poses, frame, SEED)
    assert result.success_rate >= 0.99, [r for r in result.reasons if r][:5]
    assert result.q.shape == (220, 7) and result.iterations.dtype == np.int32
    assert all((r == "") == ok for r, ok in zip(result.reasons, result.reachable))
    assert_errors_honest(solver, poses, result, link)


def test_pose_far_from_the_base_is_unreachable_with_reason(solver: IkSolver) -> None:
    far = [1.5, 0.0, 0.333, 1.0, 0.0, 0.0, 0.0]  # 1.5 m out, at shoulder height
    result = solver.solve_path([far], "camera", SEED)
    assert not result.reachable[0]
    assert "out of reach" in result.reasons[0] and "1.50 m" in result.reasons[0]
    assert result.position_error_mm[0] > 500


def test_joint_limits_are_never_violated(solver: IkSolver) -> None:
    rng = np.random.default_rng(3)
    # A box larger than the workspace: many poses are out of reach and pull at the limits.
    xyz = rng.uniform([-1.2, -1.2, -0.4], [1.2, 1.2, 1.6], (150, 3))
    quat = rng.normal(size=(150, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    for free_roll in (False, True):
        result = solver.solve_path(np.hstack([xyz, quat]), "camera", SEED, free_roll)
        assert (result.q >= LIMITS.lower - 1e-9).all() and (result.q <= LIMITS.upper + 1e-9).all()
        assert 0 < result.reachable.sum() < len(xyz)


def test_seeded_path_keeps_neighbouring_solutions_close(solver: IkSolver) -> None:
    path = wave_sheet_path(200)
    result = solver.solve_path(path, "camera", SEED)
    assert result.reachable.all()
    assert np.abs(np.diff(result.q, axis=0)).max() < 0.1  # 2.5 mm between targets
    assert np.median(result.iterations) <= 5
    assert_errors_honest(solver, path, result, CAMERA_FRAME)


# One profile over the default aerofoil's top as the pipeline planned it (camera poses,
# 3 to 6 cm apart, the camera within 10 deg of looking straight down), near the shoulder
# singularity where joints 1 and 3 align.
AEROFOIL_PROFILE = [
    [0.18437, -0.06501, 0.37437, -0.70183, 0.70183, -0.08623, 0.08626],
    [0.22389, -0.06223, 0.38353, -0.70349, 0.70349, -0.07530, 0.06742],
    [0.28407, -0.05643, 0.39170, -0.70645, 0.70645, -0.04009, 0.01583],
    [0.34238, -0.06325, 0.39330, 0.70700, -0.70700, -0.00965, 0.01460],
    [0.37872, -0.06810, 0.39170, 0.70678, -0.70678, -0.02548, 0.01672],
    [0.40825, -0.06957, 0.39002, 0.70678, -0.70678, -0.02694, 0.01401],
    [0.45146, -0.06256, 0.38629, 0.70600, -0.70600, -0.03588, 0.04280],
    [0.48783, -0.05843, 0.38221, 0.70537, -0.70537, -0.03932, 0.05796],
    [0.53312, -0.07025, 0.37429, 0.70348, -0.70348, -0.07863, 0.06370],
    [0.56995, -0.06770, 0.36643, 0.70234, -0.70234, -0.08576, 0.07807]]


def test_a_profile_does_not_wander_along_the_arms_redundancy(solver: IkSolver) -> None:
    """Each target is solved from its neighbour's configuration and keeps its posture
    where the pose leaves it free: without that the elbow swivelled (joints 1 and 3 in
    opposite senses) by 0.55 rad between neighbours of this profile."""
    result = solver.solve_path(AEROFOIL_PROFILE, "camera", SEED, free_roll=True)
    assert result.reachable.all()
    assert np.abs(np.diff(result.q, axis=0)).max() < 0.4
    assert_errors_honest(solver, np.array(AEROFOIL_PROFILE), result, CAMERA_FRAME)


def test_free_roll_ignores_roll_within_tolerance() -> None:
    rolled = IkSolver(IkSettings(roll_tolerance_deg=15.0))
    Q = random_configs(60, seed=11)
    T = np.array([rolled.model.fk(q, CAMERA_FRAME) for q in Q])
    fixed = rolled.solve_path(matrix_to_pose7(T), "camera", SEED, free_roll=False)
    free = rolled.solve_path(matrix_to_pose7(T), "camera", SEED, free_roll=True)
    assert free.reachable.sum() >= fixed.reachable.sum() - 1
    ok = free.reachable
    assert (np.abs(free.roll_deg[ok]) <= 15.0 + CONFIG.motion.orientation_tolerance_deg).all()
    # Optical axis within tolerance even where the roll is not the target's.
    for i in np.flatnonzero(ok):
        z = rolled.model.fk(free.q[i], CAMERA_FRAME)[:3, 2]
        tilt = np.degrees(np.arccos(np.clip(z @ T[i, :3, 2], -1, 1)))
        assert tilt <= CONFIG.motion.orientation_tolerance_deg


def test_free_roll_with_zero_tolerance_is_the_full_orientation() -> None:
    strict = IkSolver(IkSettings(roll_tolerance_deg=0.0))
    path = wave_sheet_path(20)
    result = strict.solve_path(path, "camera", SEED, free_roll=True)
    assert result.reachable.all()
    T_goal = pose7_to_matrix(path)
    for i in range(len(path)):
        T = strict.model.fk(result.q[i], CAMERA_FRAME)
        assert rotation_angle_deg(T_goal[i, :3, :3], T[:3, :3]) <= 0.5


def test_bad_requests_name_the_problem(solver: IkSolver) -> None:
    with pytest.raises(IkError, match="N x 7"):
        solver.solve_path(np.zeros((3, 6)), "camera", SEED)
    with pytest.raises(IkError, match="frame"):
        solver.solve_path(wave_sheet_path(2), "flange", SEED)
    with pytest.raises(IkError, match="zero quaternion"):
        solver.solve_path([[0.4, 0, 0.4, 0, 0, 0, 0]], "camera", SEED)
    with pytest.raises(IkError, match="q_seed"):
        solver.solve_path(wave_sheet_path(2), "camera", np.zeros(6))


def test_self_collision_is_reported_with_the_links() -> None:
    checker = CollisionChecker()
    for name, pose in CONFIG.start_poses.items():
        assert checker.reason(np.array(pose.joints)) == "", name
    folded = np.array([0.0, 0.0, 0.0, -3.0, 0.0, 0.5, 0.0])  # elbow folds the hand onto link 1..3
    hits = checker.collisions(folded, first_only=False)
    assert hits and all(not b.startswith("obstacle:") for _, b in hits)
    assert checker.reason(folded).startswith("self-collision: panda_")


def test_target_inside_a_scene_object_is_unreachable_with_the_object_named() -> None:
    solver = IkSolver()
    path = wave_sheet_path(10)
    T0 = pose7_to_matrix(path[0])
    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.05)
    # Around the hand of the first target: the arm reaches the pose but sits in the box.
    box.translate(T0[:3, 3] + T0[:3, 2] * -0.12 - np.array([0.1, 0.1, 0.025]))
    solver.collision = CollisionChecker(obstacles_from_meshes([box], prefix="crate"))
    result = solver.solve_path(path, "camera", SEED)
    assert not result.reachable[0]
    assert "crate0" in result.reasons[0] and result.reasons[0].startswith("collision:")
    assert result.reachable[-1]  # the far end of the profile is clear of the box


def test_a_target_reached_only_through_a_reconfiguration_inside_its_profile_is_left_out():
    """Its profile's neighbours reach each other on one branch: the odd target (in the
    middle, or at an end) is marked unreachable with the reason; a jump that is not a lone
    target's (a profile of one, a whole run on another branch) stays, and so does a large
    change where the camera turns about as much (a wavy surface's neighbours)."""
    from services.motion.ik import IkResult
    from services.motion.plan import drop_lone_reconfigurations

    n = 14
    q = np.zeros((n, 7))
    q[:, 0] = np.arange(n) * 0.05  # a smooth sweep ...
    q[2, 5] = 3.0  # ... with one target in the middle of profile 0 on another branch
    q[5, 6] = 2.5  # the end of profile 0
    q[6, 3] = 1.5  # a profile of one target
    q[11:, 4] = 2.0  # profile 2: its last three on another branch, not a lone target
    profiles = np.array([0, 0, 0, 0, 0, 0, 1, 2, 2, 2, 2, 2, 2, 2])
    ik = IkResult("camera", True, q, np.ones(n, bool), [""] * n, np.zeros(n),
                  np.zeros(n), np.zeros(n), np.zeros(n, np.int32))
    poses = np.tile([0.4, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0], (n, 1))  # looking down, all
    turned = poses.copy()
    half = (np.pi - 1.3) / 2  # target 2's optical axis turned 1.3 rad from its neighbours'
    turned[2, 3:] = [np.sin(half), 0.0, 0.0, np.cos(half)]
    assert drop_lone_reconfigurations(ik, turned, profiles) == 1  # 3.0 < 0.5 + 2 x 1.3 rad
    assert ik.reachable[2] and not ik.reachable[5]
    ik.reachable[:] = True
    ik.reasons = [""] * n
    assert drop_lone_reconfigurations(ik, poses, profiles) == 2
    assert np.flatnonzero(~ik.reachable).tolist() == [2, 5]
    assert ik.reasons[2].startswith("reconfiguration: ") and "3.00 rad from target 1" in \
        ik.reasons[2]
    assert "2.50 rad from target 4" in ik.reasons[5]
    assert drop_lone_reconfigurations(ik, poses, profiles) == 0  # nothing lone is left


def test_the_jump_in_a_profile_skips_unreachable_targets_and_transits_between_profiles():
    from common.robot import max_joint_jump_in_profile

    q = np.zeros((6, 7))
    q[2, 3] = 9.0  # unreachable: never visited
    q[3:, 0] = [0.3, 4.0, 4.2]  # profile 1 starts 3.7 rad away: a transit
    reachable = np.array([True, True, False, True, True, True])
    profiles = np.array([0, 0, 0, 0, 1, 1])
    assert max_joint_jump_in_profile(q, reachable, profiles) == pytest.approx(0.3)
    assert max_joint_jump_in_profile(q[:1], reachable[:1], profiles[:1]) == 0.0


def test_the_reconfigurations_inside_profiles_are_listed_where_they_are():
    from common.robot import profile_reconfigurations

    q = np.zeros((6, 7))
    q[2, 3] = 9.0  # unreachable: never visited
    q[3:, 5] = [2.0, 6.0, 6.1]  # 1 -> 3 inside profile 0; 3 -> 4 a transit between profiles
    reachable = np.array([True, True, False, True, True, True])
    profiles = np.array([0, 0, 0, 0, 1, 1])
    down = np.tile([0.0, 0.0, -1.0], (6, 1))
    assert profile_reconfigurations(q, reachable, profiles, down) == [(1, 3, 0, 2.0)]
    assert profile_reconfigurations(q[:1], reachable[:1], profiles[:1], down[:1]) == []


def test_a_reconfiguration_is_a_joint_change_beyond_what_the_camera_turn_needs():
    """Around a pipe, neighbours' optical axes differ by some 25 degrees and their joints
    by up to 0.8 rad on one branch: not a reconfiguration, so the branch choice does not
    spend its passes on them; 1.9 rad there is one, and so is 0.6 rad without a turn."""
    from common.robot import reconfigured

    down = np.array([[0.0, 0.0, -1.0]] * 3)
    turn = np.radians(25.0)
    tilted = np.array([[np.sin(turn), 0.0, -np.cos(turn)]] * 3)
    q_from = np.zeros((3, 7))
    q_to = np.zeros((3, 7))
    q_to[:, 4] = [0.8, 1.9, 0.45]
    assert reconfigured(q_from, q_to, down, tilted).tolist() == [False, True, False]
    q_to[:, 4] = [0.6, 0.4, -0.6]
    assert reconfigured(q_from, q_to, down, down).tolist() == [True, False, True]
