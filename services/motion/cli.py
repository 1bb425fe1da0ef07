"""`surfpath ik`: check world-frame poses with the Panda's inverse kinematics."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from common.cli import command, known_start_pose
from common.config import add_config_args, config_from_args
from common.log import setup_logging
from common.robot import select_model
from common.scene import SceneError
from services.motion.collision import CollisionChecker, load_scene_obstacles
from services.motion.ik import IkError, IkSettings, IkSolver


class PoseFileError(ValueError):
    """A poses file that cannot be read as N x 7."""


def load_poses(path: Path) -> np.ndarray:
    """N x 7 poses from .npy, or JSON: a list of 7-lists or {"poses": [...]}."""
    if not path.is_file():
        raise PoseFileError(f"{path} does not exist")
    if path.suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise PoseFileError(f"{path}: not a numpy array file ({exc})") from None
    elif path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise PoseFileError(f"{path}: not valid JSON ({exc})") from None
        if isinstance(data, dict):
            if "poses" not in data:
                raise PoseFileError(f"{path}: a JSON object needs a 'poses' list")
            data = data["poses"]
        try:
            arr = np.array(data, dtype=float)
        except (TypeError, ValueError):
            raise PoseFileError(f"{path}: poses must be lists of 7 numbers") from None
    else:
        raise PoseFileError(f"{path}: expected a .json or .npy file")
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise PoseFileError(f"{path}: expected N x 7 poses (x y z qx qy qz qw), "
                            f"got shape {arr.shape}")
    return arr


@command("surfpath ik", (PoseFileError, SceneError, IkError))
def ik_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="surfpath ik", description="Inverse kinematics of world-frame poses on the Panda.")
    parser.add_argument("--poses", required=True, type=Path, help="N x 7 poses, .json or .npy")
    parser.add_argument("--frame", choices=("camera", "tcp"), default="camera")
    parser.add_argument("--free-roll", action="store_true",
                        help="let the roll about the optical (z) axis vary")
    parser.add_argument("--seed", default=None,
                        help="start pose name to seed from (default: session.start_pose)")
    parser.add_argument("--scene", default=None,
                        help="scene to check collisions against (default: none)")
    parser.add_argument("--no-collisions", action="store_true",
                        help="skip the self-collision check as well")
    parser.add_argument("--json", type=Path, required=True, help="write the results here")
    add_config_args(parser)
    args = parser.parse_args(argv)
    log = setup_logging("ik")
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)
    poses = load_poses(args.poses)
    seed_name = known_start_pose(config.start_poses, args.seed or config.session.start_pose)
    checker = None
    if not args.no_collisions:
        checker = CollisionChecker(load_scene_obstacles(args.scene) if args.scene else [])
    solver = IkSolver(IkSettings.from_config(config.motion), collision=checker)
    t0 = time.perf_counter()
    result = solver.solve_path(poses, args.frame, config.start_poses[seed_name].joints,
                               args.free_roll)
    totals = result.totals()
    totals["wall_time_s"] = time.perf_counter() - t0
    totals["seed"] = seed_name
    out = {"totals": totals, "poses": result.per_pose()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    log.info("%d/%d poses reachable (%s frame, free roll %s) in %.1f ms -> %s",
             totals["reachable"], totals["poses"], args.frame, args.free_roll,
             totals["wall_time_s"] * 1e3, args.json)
    return 0
