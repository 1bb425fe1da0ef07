"""`surfpath calibrate hand-eye`: measure the camera mount (`robot.camera_mount`).

    surfpath calibrate hand-eye [--scene calibration] [--views N] [--distance M]
                                [--board-at X,Y,Z] [--true-mount X,Y,Z,R,P,Y]
                                [--method NAME] [--out FILE.toml] [--config FILE]

Poses the camera around the ChArUco board at N views (`handeye.view_poses`, each checked
with IK and collisions against the scene; unreachable ones are left out), takes a colour
frame at each, detects the board and its pose, solves AX = XB with every method of
OpenCV's calibrateHandEye and keeps the one with the smallest residual. Prints the mount,
the residuals of every method, and how far the mount is from the configured one; `--out`
writes it as a config file (`[robot] camera_mount = [...]`) for `--config`.

The arm and camera are the simulation's, driven in this process: the simulated arm is
put at each IK solution and the simulated camera renders the scene's board (a textured
plane), from `--true-mount` when given (a camera whose real mount differs from the
configured one), else from the configured mount. Driving the arm through the motion
service, a Franka arm or a RealSense, and reading the frames from a recording, are not
done yet.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.charuco import BoardError
from common.cli import UsageError, command
from common.config import Config, add_config_args, config_from_args
from common.geometry import matrix_to_pose7, rpy_matrix, transform
from common.robot import HAND_FRAME, PandaModel, matrix_mount, mount_matrix, select_model
from common.scene import Scene, SceneError, Texture, load_scene
from services.calibration.handeye import (
    METHODS,
    MIN_VIEWS,
    BoardView,
    CalibrationError,
    Residuals,
    detect_board,
    mount_error,
    residuals,
    solve_hand_eye,
    view_poses,
)


@dataclass
class Calibration:
    method: str
    T_hand_camera: np.ndarray
    residuals: dict[str, Residuals]  # per method
    mounts: dict[str, np.ndarray]  # T_hand_camera per method
    failed: dict[str, str]  # methods that gave no solution, and why
    views: int  # views that saw the board
    planned: int  # views asked for
    reachable: int


def board_centre(texture: Texture) -> np.ndarray:
    """The board's centre with z out of its printed face (the cameras' side)."""
    assert texture.board is not None
    width, height = texture.board.size_m
    out: np.ndarray = texture.T_world_board @ transform(rpy_matrix(np.pi, 0.0, 0.0),
                                                        (width / 2, height / 2, 0.0))
    return out


def _numbers(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n:
        raise UsageError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return values


def calibrate(config: Config, scene: Scene, views: int, distance_m: float,
              centre: np.ndarray | None = None,
              true_mount: list[float] | None = None) -> Calibration:
    """Views of the scene's board from the simulated arm, and the mount they give."""
    from services.camera.sim import SimulatedCamera
    from services.motion.collision import CollisionChecker, obstacles_from_scene
    from services.motion.ik import IkSettings, IkSolver

    boards = scene.boards()
    if not boards:
        raise CalibrationError(f"scene {scene.name!r} has no calibration board "
                               f"(a 'charuco' object)")
    texture = boards[0]
    assert texture.board is not None
    name = next(o.name for o in scene.objects if o.texture is texture)
    centre = board_centre(texture) if centre is None else centre
    T_views = view_poses(centre, views, distance_m)
    solver = IkSolver(IkSettings.from_config(config.motion),
                      collision=CollisionChecker(obstacles_from_scene(scene)))
    q_start = np.array(config.start_poses[scene.start_pose].joints)
    ik = solver.solve_path(matrix_to_pose7(T_views), "camera", q_start)
    q_views = ik.q[ik.reachable]
    if len(q_views) < MIN_VIEWS:
        raise CalibrationError(f"only {len(q_views)} of {views} views of board {name!r} are "
                               f"reachable (need {MIN_VIEWS}): {ik.reasons[0] or ''}")
    camera = SimulatedCamera(scene, config.camera, camera_mount=true_mount)
    hand = PandaModel()
    T_base_hand, seen = [], []
    for q in q_views:
        frame = camera.render(q)
        view: BoardView | None = detect_board(frame.color, texture.board, frame.K)
        if view is not None:
            T_base_hand.append(hand.fk(q, HAND_FRAME))
            seen.append(view.T_camera_board)
    if len(seen) < MIN_VIEWS:
        raise CalibrationError(
            f"board {name!r} ({texture.board.squares[0]} x {texture.board.squares[1]} ChArUco, "
            f"{texture.board.dictionary}) was detected in {len(seen)} of {len(q_views)} "
            f"views (need {MIN_VIEWS}): is it in view around "
            f"{np.round(centre[:3, 3], 3).tolist()}?")
    A, B = np.array(T_base_hand), np.array(seen)
    mounts, failed = {}, {}
    for method in METHODS:
        try:
            mounts[method] = solve_hand_eye(A, B, method)
        except CalibrationError as exc:  # one method failing leaves the others
            failed[method] = str(exc)
    if not mounts:
        raise CalibrationError("every hand-eye method failed: " + "; ".join(failed.values()))
    errors = {method: residuals(A, B, X) for method, X in mounts.items()}
    best = min(mounts, key=lambda m: errors[m].summary()["position_rms_mm"])
    return Calibration(best, mounts[best], errors, mounts, failed, len(seen), views,
                       len(q_views))


def mount_toml(config: Config, calibration: Calibration) -> str:
    mount = matrix_mount(calibration.T_hand_camera)
    figures = calibration.residuals[calibration.method].summary()
    return (f"# surfpath calibrate hand-eye: {calibration.method}, {calibration.views} views; "
            f"residuals {figures['position_rms_mm']:.3f} mm, "
            f"{figures['rotation_rms_deg']:.4f} deg RMS\n"
            f"[robot]\nmodel = \"{config.robot.model}\"\n"
            f"camera_mount = [{', '.join(repr(float(v)) for v in mount)}]\n")


@command("surfpath calibrate hand-eye", errors=(CalibrationError, SceneError, BoardError))
def hand_eye_main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(prog="surfpath calibrate hand-eye",
                                     description="measure the camera mount from views of a "
                                                 "ChArUco board")
    parser.add_argument("--scene", default="calibration", help="scene with the board")
    parser.add_argument("--views", type=int, default=15, help="camera poses asked for")
    parser.add_argument("--distance", type=float, default=0.4,
                        help="camera distance from the board centre (m)")
    parser.add_argument("--board-at", metavar="X,Y,Z",
                        help="board centre in the base frame, face up (default: the scene's)")
    parser.add_argument("--true-mount", metavar="X,Y,Z,R,P,Y",
                        help="simulation: the mount the camera really has (m, rad)")
    parser.add_argument("--out", type=Path, help="write the mount to this config file")
    add_config_args(parser)
    args = parser.parse_args(argv)
    if not 3 <= args.views <= 200:
        raise UsageError(f"--views: {args.views} is not within 3..200")
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)
    scene = load_scene(args.scene)
    centre = (None if args.board_at is None
              else transform(t=_numbers(args.board_at, 3, "--board-at")))
    true_mount = (None if args.true_mount is None
                  else _numbers(args.true_mount, 6, "--true-mount"))
    result = calibrate(config, scene, args.views, args.distance, centre, true_mount)
    print(f"views: {result.views} saw the board of {result.reachable} reachable "
          f"({result.planned} asked for)")
    print(f"{'method':<11} {'rms mm':>8} {'max mm':>8} {'rms deg':>8} {'max deg':>8}")
    for method in result.mounts:
        s = result.residuals[method].summary()
        mark = "  <- kept" if method == result.method else ""
        print(f"{method:<11} {s['position_rms_mm']:8.3f} {s['position_max_mm']:8.3f} "
              f"{s['rotation_rms_deg']:8.4f} {s['rotation_max_deg']:8.4f}{mark}")
    for reason in result.failed.values():
        print(f"failed: {reason}")
    mount = matrix_mount(result.T_hand_camera)
    print("camera_mount = [" + ", ".join(f"{v:.6f}" for v in mount) + "]  # x y z (m), "
          "roll pitch yaw (rad)")
    moved = mount_error(mount_matrix(config.robot.camera_mount), result.T_hand_camera)
    print(f"from the configured mount: {moved[0]:.3f} mm, {moved[1]:.4f} deg")
    if true_mount is not None:
        off = mount_error(mount_matrix(true_mount), result.T_hand_camera)
        print(f"from the true mount: {off[0]:.3f} mm, {off[1]:.4f} deg")
    if args.out is not None:
        args.out.write_text(mount_toml(config, result))
        print(f"wrote {args.out} (use it with --config {args.out})")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    commands = {"hand-eye": hand_eye_main}
    if not argv or argv[0] not in commands:
        print("usage: surfpath calibrate {hand-eye} [options]", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])
