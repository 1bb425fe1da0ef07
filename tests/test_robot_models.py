"""robot.model: the Panda and the FR3, one selection for IK, collisions and kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.geometry import matrix_to_pose7
from common.robot import (
    CAMERA_FRAME,
    PandaModel,
    RobotModelError,
    collision_meshes,
    joint_limits,
    select_model,
    selected_model,
    urdf_path,
)
from services.motion.collision import CollisionChecker
from services.motion.ik import IkSolver

CONFIG = load_config(env={})
DOWN_MED = np.array(CONFIG.start_poses["down_med"].joints)


@pytest.fixture
def fr3():
    select_model("fr3")
    yield
    select_model("panda")


def test_the_fr3_has_its_own_joint_limits_and_meshes(fr3) -> None:
    panda, fr3_limits = joint_limits("panda"), joint_limits()
    # Franka's FR3 description: joint 6 from 0.4398 rad (the Panda's from -0.0175), and
    # faster joints; both read from the URDFs, not typed in.
    assert fr3_limits.lower[5] == pytest.approx(0.4398)
    assert panda.lower[5] == pytest.approx(-0.0175)
    assert (fr3_limits.velocity > panda.velocity).all()
    meshes = collision_meshes()
    assert len(meshes) == 9 and all(m.path.is_file() for m in meshes)
    assert all("robots/fr3/meshes" in m.path.as_posix() for m in meshes)
    assert urdf_path() != urdf_path("panda")


def test_the_camera_rides_on_both_hands_alike(fr3) -> None:
    # Same kinematics, same hand, same mount: the same camera pose at the same joints.
    np.testing.assert_allclose(PandaModel().fk(DOWN_MED, CAMERA_FRAME),
                               PandaModel("panda").fk(DOWN_MED, CAMERA_FRAME), atol=1e-9)


def test_ik_keeps_to_the_selected_arm_s_limits(fr3) -> None:
    # A camera pose the Panda reaches with joint 6 below the FR3's range.
    q_panda = DOWN_MED.copy()
    q_panda[5] = 0.1
    pose = matrix_to_pose7(PandaModel("panda").fk(q_panda, CAMERA_FRAME))
    panda = IkSolver(model=PandaModel("panda")).solve_pose(pose, "camera", q_panda)
    assert panda.reachable[0]
    # The FR3 reaches it another way, inside its own limits (joint 6 above 0.4398 rad).
    fr3_solver = IkSolver()
    result = fr3_solver.solve_pose(pose, "camera", DOWN_MED)
    assert result.reachable[0], result.reasons
    q, limits = result.q[0], joint_limits()
    assert ((q >= limits.lower - 1e-6) & (q <= limits.upper + 1e-6)).all()
    assert q[5] >= 0.4398 - 1e-6
    np.testing.assert_allclose(fr3_solver.model.fk(q, CAMERA_FRAME)[:3, 3], pose[:3], atol=1e-3)


def test_the_fr3_s_collision_model_checks_itself(fr3) -> None:
    checker = CollisionChecker([])
    for name, pose in CONFIG.start_poses.items():
        assert checker.reason(np.array(pose.joints)) == "", name
    folded = np.array([0.0, 0.0, 0.0, -3.0, 0.0, 0.5, 0.0])  # the hand onto links 1..3
    assert checker.reason(folded).startswith("self-collision: panda_")


def test_an_unknown_model_or_a_franky_arm_without_an_address_fails_at_start_up() -> None:
    with pytest.raises(RobotModelError, match="panda, fr3"):
        select_model("ur5")
    assert selected_model() == "panda"
    with pytest.raises(ConfigError, match="robot.model"):
        load_config(overrides=["robot.model=ur5"], env={})
    with pytest.raises(ConfigError, match="motion.robot_ip"):
        load_config(overrides=["motion.backend=franky"], env={})
    assert load_config(overrides=["motion.backend=franky", "motion.robot_ip=127.0.0.1"],
                       env={}).motion.backend == "franky"


def test_the_camera_mount_is_the_config_s_and_moves_the_camera_rigidly() -> None:
    from common.robot import _T_HAND_CAMERA as CHAIN
    from common.robot import DEFAULT_CAMERA_MOUNT, hand_camera, hand_screw, mount_matrix

    # The config's default is the original's chain: the same matrix, bit for bit.
    assert tuple(CONFIG.robot.camera_mount) == DEFAULT_CAMERA_MOUNT
    assert np.array_equal(mount_matrix(CONFIG.robot.camera_mount), CHAIN)
    assert urdf_path(camera_mount=DEFAULT_CAMERA_MOUNT) == urdf_path()
    # Another mount: the colour optical frame lands on it in the hand, the screw frame
    # (the collision box) goes along, and the selection reaches the functions' defaults.
    mount = (0.06, -0.03, -0.03, 0.01, -0.02, 1.6)
    model = PandaModel(camera_mount=mount)
    T_hand = (np.linalg.inv(model.fk(DOWN_MED, "panda_hand")) @ model.T_world(CAMERA_FRAME))
    np.testing.assert_allclose(T_hand, mount_matrix(mount), atol=1e-9)
    np.testing.assert_allclose(np.linalg.inv(hand_screw(mount)) @ mount_matrix(mount),
                               np.linalg.inv(hand_screw()) @ hand_camera(), atol=1e-12)
    select_model("panda", mount)
    try:
        np.testing.assert_allclose(PandaModel().fk(DOWN_MED), model.fk(DOWN_MED), atol=1e-12)
        assert np.array_equal(hand_camera(), mount_matrix(mount))
    finally:
        select_model("panda")
    with pytest.raises(RobotModelError, match="camera mount"):
        select_model("panda", (0.0, 0.0, 0.0))
