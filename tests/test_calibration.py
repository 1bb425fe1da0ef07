"""Hand-eye calibration in simulation: the rendered board, AX = XB, and the command.

Real IK, real rendering, real OpenCV detection: the simulated camera sits at a mount 5 mm
and 1 deg off the configured default, and `surfpath calibrate hand-eye` must find it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.config import load_config
from common.geometry import transform
from common.robot import DEFAULT_CAMERA_MOUNT, matrix_mount, mount_matrix
from common.scene import load_scene
from conftest import ROOT
from services.calibration.cli import board_centre, hand_eye_main
from services.calibration.handeye import (
    detect_board,
    mount_error,
    residuals,
    solve_hand_eye,
    view_poses,
)
from services.camera.sim import SimulatedCamera
from services.session.client import run_session

CONFIG = load_config(env={})
# the default mount moved by (3, 4, 0) mm and turned 1 deg about a tilted axis
_R_OFF = Rotation.from_rotvec(np.radians(1.0) * np.array([0.6, -0.48, 0.64]))
TRUE_T = mount_matrix(DEFAULT_CAMERA_MOUNT) @ transform(_R_OFF.as_matrix())
TRUE_T[:3, 3] += [0.003, 0.004, 0.0]
TRUE_MOUNT = list(matrix_mount(TRUE_T))


LENS = ["camera.sim_distortion_model=inverse_brown_conrady",
        "camera.sim_distortion=[0.12, -0.21, 0.0015, -0.0009, 0.08]"]


@pytest.mark.parametrize("lens", [[], LENS], ids=["pinhole", "distorted"])
def test_the_simulated_camera_prints_the_board_where_it_lies(lens: list[str]):
    scene = load_scene("calibration")
    (board,) = scene.boards()
    camera = SimulatedCamera(scene, load_config(overrides=lens, env={}).camera)
    # off the optical axis, where a lens distorts the board's corners the most
    T_world_camera = view_poses(board_centre(board), 1, 0.4)[0]
    T_world_camera[:3, 3] -= T_world_camera[:3, :3] @ np.array([0.08, 0.06, 0.0])
    frame = camera.render_at(T_world_camera)
    view = detect_board(frame.color, board.board, frame.K, frame.distortion_model,
                        frame.distortion)
    assert view is not None and len(view.corner_ids) == 24  # every inner corner of 7 x 5
    assert view.reprojection_px < 0.2
    truth = np.linalg.inv(T_world_camera) @ board.T_world_board
    position_mm, rotation_deg = mount_error(truth, view.T_camera_board)
    assert position_mm < 1.0 and rotation_deg < 0.3, (position_mm, rotation_deg)
    if lens:  # the same corners taken for a pinhole's are not where the board lies
        pinhole = detect_board(frame.color, board.board, frame.K)
        assert pinhole is not None and pinhole.reprojection_px > 2 * view.reprojection_px


def test_ax_xb_recovers_a_known_mount_from_exact_poses():
    rng = np.random.default_rng(1)
    hands = np.tile(np.eye(4), (8, 1, 1))
    hands[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (8, 3))).as_matrix()
    hands[:, :3, 3] = rng.normal([0.4, 0, 0.4], 0.1, (8, 3))
    T_base_board = transform(Rotation.from_rotvec([0.1, 3.0, 0.2]).as_matrix(), [0.5, 0, 0.1])
    boards = np.linalg.inv(hands @ TRUE_T) @ T_base_board
    for method in ("TSAI", "PARK"):
        X = solve_hand_eye(hands, boards, method)
        position_mm, rotation_deg = mount_error(X, TRUE_T)
        assert position_mm < 1e-6 and rotation_deg < 1e-6, method
        assert residuals(hands, boards, X).summary()["position_max_mm"] < 1e-6


def test_the_command_recovers_the_true_mount_and_writes_a_loadable_config(tmp_path, capsys):
    out = tmp_path / "mount.toml"
    assert mount_error(mount_matrix(CONFIG.robot.camera_mount), TRUE_T)[0] == pytest.approx(
        5.0, abs=1e-9)
    code = hand_eye_main(["--set", f"camera.sim_mount={TRUE_MOUNT!r}", "--views", "12",
                          "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "<- kept" in printed and "true mount (camera.sim_mount)" in printed
    measured = load_config(out, env={}).robot.camera_mount
    position_mm, rotation_deg = mount_error(mount_matrix(measured), TRUE_T)
    assert position_mm < 1.0 and rotation_deg < 0.2, (position_mm, rotation_deg)


def test_a_board_out_of_view_fails_naming_it(capsys):
    code = hand_eye_main(["--board-at", "0.45,0.45,0.1", "--views", "6"])
    err = capsys.readouterr().err
    assert code == 2
    assert "board 'board'" in err and "detected in 0 of" in err, err


def test_a_recording_that_is_none_or_holds_no_shots_fails_naming_it(tmp_path, capsys):
    bogus = tmp_path / "notes.mcap"
    bogus.write_text("not a recording")
    assert hand_eye_main(["--recording", str(bogus)]) == 2
    assert "is not an MCAP file" in capsys.readouterr().err
    assert hand_eye_main(["--recording", str(tmp_path / "gone.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    no_shots = ROOT / "tests" / "data" / "perception_default_320x240.mcap"  # frames only
    assert hand_eye_main(["--recording", str(no_shots)]) == 2
    assert "no shots recorded" in capsys.readouterr().err


def test_a_shots_folder_without_its_images_fails_naming_the_shot(tmp_path, capsys):
    assert hand_eye_main(["--shots", str(tmp_path)]) == 2
    assert "no shots/index.json" in capsys.readouterr().err
    (tmp_path / "shots").mkdir()
    (tmp_path / "shots" / "index.json").write_text(
        '{"shots": [{"target": 3, "q": [0, 0, 0, 0, 0, 0, 0], "K": [[1, 0, 0], [0, 1, 0], '
        '[0, 0, 1]], "color": "0003_color.png"}]}')
    assert hand_eye_main(["--shots", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "shot of target 3" in err and "0003_color.png" in err, err


def test_a_camera_off_its_configured_mount_sees_from_the_true_one_posed_by_the_configured():
    from common.robot import CAMERA_FRAME, PandaModel

    scene = load_scene("calibration")
    q = np.array(CONFIG.start_poses["down_med"].joints)
    true = SimulatedCamera(scene, CONFIG.camera, occlude_robot=False, camera_mount=TRUE_MOUNT)
    frame = true.render(q)
    np.testing.assert_array_equal(frame.T_world_camera, PandaModel().fk(q, CAMERA_FRAME))
    truth = SimulatedCamera(scene, CONFIG.camera, occlude_robot=False).render_at(
        PandaModel(camera_mount=TRUE_MOUNT).fk(q, CAMERA_FRAME))
    np.testing.assert_array_equal(frame.color, truth.color)


@pytest.mark.slow
def test_through_the_services_the_replayed_views_calibrate_the_camera(stack_factory, tmp_path,
                                                                      capsys):
    # The stack's simulated camera sits at the true mount; everything else believes the
    # default. The views go out as a path, the session replays it with a shot at each.
    views = tmp_path / "views.npz"
    assert hand_eye_main(["--write-path", str(views), "--views", "12"]) == 0
    stack, bus = stack_factory("calibration", {"SURFPATH__CAMERA__SIM_MOUNT": repr(TRUE_MOUNT),
                                               "SURFPATH__MOTION__SIM_SPEED": "10"})
    final = run_session(bus, "replay", {"yes": True, "execute": True, "path": str(views),
                                        "offset": [0.0, 0.0, 0.0]}, timeout=60, echo=lambda s: None)
    bus.close()  # an open session keeps pytest from exiting
    assert final.state == "done", final.message
    summary = final.outcome["summary"]
    assert summary["shots_taken"] == summary["executed_targets"] >= 6, summary
    out = tmp_path / "mount.toml"
    capsys.readouterr()
    code = hand_eye_main(["--shots", summary["inspection_folder"], "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    measured = load_config(out, env={}).robot.camera_mount
    position_mm, rotation_deg = mount_error(mount_matrix(measured), TRUE_T)
    assert position_mm < 1.0 and rotation_deg < 0.2, (position_mm, rotation_deg)
    # the same shots as the recorder wrote them: the same mount
    stack.stop()  # the recorder closes its file
    (recording,) = (tmp_path / "rec").glob("*.mcap")
    code = hand_eye_main(["--recording", str(recording), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    recorded = load_config(out, env={}).robot.camera_mount
    np.testing.assert_allclose(recorded, measured, atol=1e-9)
