"""`surfpath calibrate hand-eye`: measure the camera mount (`robot.camera_mount`).

    surfpath calibrate hand-eye [--scene calibration] [--views N] [--distance M]
                                [--board-at X,Y,Z] [--out FILE.toml] [--config FILE]
                                [--write-path FILE.npz | --shots DIR
                                 | --recording FILE [--session ID]]

Poses the camera around the ChArUco board at N views (`handeye.view_poses`, each checked
with IK and collisions against the scene; unreachable ones are left out), takes a colour
frame at each, detects the board and its pose, solves AX = XB with every method of
OpenCV's calibrateHandEye and keeps the one with the smallest residual. Prints the mount,
the residuals of every method, and how far the mount is from the configured one; `--out`
writes it as a config file (`[robot] camera_mount = [...]`) for `--config`.

Two ways to take the views:
- in this process (the default): the simulated arm is put at each IK solution and the
  simulated camera renders the scene's board (a textured plane), from `camera.sim_mount`
  when set (a camera whose real mount differs from the configured one), else from the
  configured mount;
- through the services, on whatever arm and camera they drive (tried on the simulated
  ones only): `--write-path FILE` saves the views as a path, `surfpath inspect --replay
  FILE` executes it and takes a shot at every view (docs/shots.md), and `--shots DIR`
  calibrates from the inspection folder's images, intrinsics and settled joints, or
  `--recording FILE.mcap` from the same shots as the recorder wrote them.
The board's geometry is the scene's (`--scene`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.camera import check_distortion
from common.charuco import BoardError, BoardSpec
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


def scene_board(scene: Scene) -> tuple[str, Texture, BoardSpec]:
    """The scene's (first) calibration board: its name, texture and spec."""
    for obj in scene.objects:
        for texture in obj.boards():
            assert texture.board is not None
            return obj.name, texture, texture.board
    raise CalibrationError(f"scene {scene.name!r} has no calibration board "
                           f"(a 'charuco' object)")


def plan_views(config: Config, scene: Scene, centre: np.ndarray, views: int,
               distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The reachable view poses around `centre` ((M, 4, 4) camera poses) and the joints
    that reach them ((M, 7)), checked with IK and collisions against the scene."""
    from services.motion.collision import CollisionChecker, obstacles_from_scene
    from services.motion.ik import IkSettings, IkSolver

    T_views = view_poses(centre, views, distance_m)
    solver = IkSolver(IkSettings.from_config(config.motion),
                      collision=CollisionChecker(obstacles_from_scene(scene)))
    q_start = np.array(config.start_poses[scene.start_pose].joints)
    ik = solver.solve_path(matrix_to_pose7(T_views), "camera", q_start)
    if ik.reachable.sum() < MIN_VIEWS:
        raise CalibrationError(f"only {ik.reachable.sum()} of {views} views around "
                               f"{np.round(centre[:3, 3], 3).tolist()} are reachable (need "
                               f"{MIN_VIEWS}): {next(r for r in ik.reasons if r)}")
    return T_views[ik.reachable], ik.q[ik.reachable]


Frame = tuple[np.ndarray, np.ndarray, np.ndarray, str, np.ndarray | None]


def solve(name: str, board: BoardSpec, frames: list[Frame], planned: int) -> Calibration:
    """The mount from frames (joints q, RGB image, K, distortion model and coefficients)
    of the board."""
    hand = PandaModel()
    T_base_hand, seen = [], []
    for q, rgb, K, distortion_model, distortion in frames:
        view: BoardView | None = detect_board(rgb, board, K, distortion_model, distortion)
        if view is not None:
            T_base_hand.append(hand.fk(q, HAND_FRAME))
            seen.append(view.T_camera_board)
    if len(seen) < MIN_VIEWS:
        raise CalibrationError(
            f"board {name!r} ({board.squares[0]} x {board.squares[1]} ChArUco, "
            f"{board.dictionary}) was detected in {len(seen)} of {len(frames)} views "
            f"(need {MIN_VIEWS}): is it in view where the views look?")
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
    return Calibration(best, mounts[best], errors, mounts, failed, len(seen), planned,
                       len(frames))


def calibrate(config: Config, scene: Scene, views: int, distance_m: float,
              centre: np.ndarray | None = None) -> Calibration:
    """Views of the scene's board from the simulated arm, and the mount they give."""
    from services.camera.sim import SimulatedCamera

    name, texture, board = scene_board(scene)
    centre = board_centre(texture) if centre is None else centre
    _, q_views = plan_views(config, scene, centre, views, distance_m)
    camera = SimulatedCamera(scene, config.camera, camera_mount=config.camera.sim_mount or None)
    frames = []
    for q in q_views:
        frame = camera.render(q)
        frames.append((q, frame.color, frame.K, frame.distortion_model, frame.distortion))
    return solve(name, board, frames, views)


def read_shots(directory: Path) -> list[Frame]:
    """(q, RGB image, K, distortion model and coefficients) of every shot in an
    inspection folder (docs/shots.md)."""
    from PIL import Image

    shots = directory / "shots" if (directory / "shots").is_dir() else directory
    index = shots / "index.json"
    if not index.is_file():
        raise CalibrationError(f"{directory}: no shots/index.json (an inspection folder)")
    try:
        entries = json.loads(index.read_text())["shots"]
    except (ValueError, KeyError) as exc:
        raise CalibrationError(f"{index}: not a shots index ({exc})") from None
    frames = []
    for entry in entries:
        where = f"{index}: shot of target {entry.get('target', '?')}"
        try:
            q = np.array(entry["q"], dtype=float)
            K = np.array(entry["K"], dtype=float)
            # a folder written before shots named their lens: a pinhole
            model = str(entry.get("distortion_model", "none"))
            coeffs = entry.get("distortion")
            coeffs = None if coeffs is None else np.array(coeffs, dtype=float)
            with Image.open(shots / entry["color"]) as image:
                rgb = np.asarray(image.convert("RGB"))
        except KeyError as exc:
            raise CalibrationError(f"{where}: no {exc}") from None
        except OSError as exc:
            raise CalibrationError(f"{where}: {exc}") from None
        if q.shape != (7,) or K.shape != (3, 3):
            raise CalibrationError(f"{where}: q {q.shape} and K {K.shape}, expected (7,) "
                                   f"and (3, 3)")
        try:
            check_distortion(model, coeffs)
        except ValueError as exc:
            raise CalibrationError(f"{where}: {exc}") from None
        frames.append((q, rgb, K, model, coeffs))
    return frames


def read_recording(path: Path, session: str | None = None) -> list[Frame]:
    """(q, RGB image, K, distortion model and coefficients) of every Shot of one session
    in an MCAP recording (the recorder's), in the order recorded: the only session's, or
    `session`'s; several sessions (views of a board moved between them) fail, naming
    them."""
    from common.messages import MessageError, Shot
    from services.recorder.replay import RecordingError, RecordingReader

    sessions: dict[str, list[Frame]] = {}
    try:
        reader = RecordingReader(path)
        for recorded in reader:
            if recorded.message_type != Shot.TYPE:
                continue
            try:
                shot = Shot.decode(recorded.payload)
            except MessageError as exc:
                raise CalibrationError(f"{path}: a recorded shot does not decode: {exc}") from None
            sessions.setdefault(shot.session_id, []).append(
                (shot.q, shot.color, shot.K, shot.distortion_model, shot.distortion))
    except (FileNotFoundError, RecordingError) as exc:
        raise CalibrationError(str(exc)) from None
    if reader.truncated:
        print(f"warning: {path} is truncated ({reader.truncation_reason}): read its shots up "
              "to its last complete chunk", file=sys.stderr)
    if not sessions:
        raise CalibrationError(f"{path}: no shots recorded (record a replayed --write-path)")
    listed = ", ".join(f"{s} ({len(f)} shots)" for s, f in sessions.items())
    if session is not None:
        if session not in sessions:
            raise CalibrationError(f"{path}: no shots of session {session!r} (sessions: "
                                   f"{listed})")
        return sessions[session]
    if len(sessions) > 1:
        raise CalibrationError(f"{path} holds the shots of {len(sessions)} sessions: {listed}; "
                               "name one with --session")
    return next(iter(sessions.values()))


def write_views_path(path: Path, scene: Scene, T_views: np.ndarray, q_views: np.ndarray,
                     distance_m: float) -> Path:
    """The views as a saved path, for `surfpath inspect --replay` on the services."""
    from services.targets.generate import targets_from_camera_poses
    from services.targets.paths import SavedPath, new_metadata, save_path

    # a profile of its own per view: shots.execution = "sweep" stops at one-target
    # profiles, and a calibration shot needs the arm at rest
    targets = targets_from_camera_poses(matrix_to_pose7(T_views), distance_m,
                                        np.arange(len(T_views), dtype=np.int32))
    return save_path(path, SavedPath(targets, new_metadata(scene.name, source="calibration"),
                                     q_views))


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
    parser.add_argument("--out", type=Path, help="write the mount to this config file")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--write-path", type=Path, metavar="FILE.npz",
                          help="only plan the views and save them as a path, for surfpath "
                               "inspect --replay on the services")
    source.add_argument("--shots", type=Path, metavar="DIR",
                          help="calibrate from the shots of an inspection folder (a "
                               "replayed --write-path) instead of the simulated arm")
    source.add_argument("--recording", type=Path, metavar="FILE.mcap",
                          help="calibrate from the shots in the recorder's MCAP file of such "
                               "a session")
    parser.add_argument("--session", metavar="ID",
                        help="with --recording: the session whose shots to use, when the "
                             "file holds several")
    add_config_args(parser)
    args = parser.parse_args(argv)
    if args.session is not None and args.recording is None:
        raise UsageError("--session names a session of a --recording")
    if not 3 <= args.views <= 200:
        raise UsageError(f"--views: {args.views} is not within 3..200")
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)
    scene = load_scene(args.scene)
    centre = (None if args.board_at is None
              else transform(t=_numbers(args.board_at, 3, "--board-at")))
    if args.write_path is not None:
        name, texture, _ = scene_board(scene)
        T_views, q_views = plan_views(config, scene, board_centre(texture) if centre is None
                                      else centre, args.views, args.distance)
        written = write_views_path(args.write_path, scene, T_views, q_views, args.distance)
        print(f"wrote {written}: {len(q_views)} reachable views of board {name!r} "
              f"({args.views} asked for)")
        return 0
    if args.shots is not None:
        name, _, board = scene_board(scene)
        frames = read_shots(args.shots)
        result = solve(name, board, frames, len(frames))
    elif args.recording is not None:
        name, _, board = scene_board(scene)
        frames = read_recording(args.recording, args.session)
        result = solve(name, board, frames, len(frames))
    else:
        result = calibrate(config, scene, args.views, args.distance, centre)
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
    if config.camera.sim_mount and args.shots is None and args.recording is None:
        off = mount_error(mount_matrix(config.camera.sim_mount), result.T_hand_camera)
        print(f"from the simulated camera's true mount (camera.sim_mount): {off[0]:.3f} mm, "
              f"{off[1]:.4f} deg")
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
