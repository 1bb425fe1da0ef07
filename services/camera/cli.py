"""`surfpath camera`: render a scene to files, list scenes and RealSense devices.

    surfpath camera render --scene FILE --out DIR [--frames N] [--noise on|off]
                           [--start-pose NAME]
    surfpath camera record --out FILE.db3 [--scene FILE] [--frames N] [--noise on|off]
                           [--start-pose NAME]
    surfpath camera list

`render` writes, per frame k, `depth_k.png` (uint16 millimetres), `color_k.png` and
`frame_k.json` (K, width, height, depth_scale, T_world_camera as a 4x4 list, seq, stamp).
`record` writes a RealSense recording (`.db3`, or `.bag` for older librealsense) that
`camera.backend = "bag"` plays: of the connected device with `camera.backend =
"realsense"`, else of the simulated camera.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from common.cli import command, known_start_pose
from common.config import Config, add_config_args, config_from_args
from common.messages import RgbdFrame
from common.robot import select_model
from common.scene import SceneError, load_scene, scene_names


def write_frame(frame: RgbdFrame, out: Path, index: int) -> list[Path]:
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    depth = out / f"depth_{index:04d}.png"
    color = out / f"color_{index:04d}.png"
    meta = out / f"frame_{index:04d}.json"
    Image.fromarray(frame.depth).save(depth)  # 16-bit greyscale PNG
    Image.fromarray(frame.color).save(color)
    meta.write_text(json.dumps({
        "camera_id": frame.camera_id, "seq": frame.seq, "stamp": frame.stamp,
        "width": frame.width, "height": frame.height, "K": frame.K.tolist(),
        "depth_scale": frame.depth_scale, "T_world_camera": frame.T_world_camera.tolist(),
        "distortion_model": frame.distortion_model,
        "distortion": None if frame.distortion is None else frame.distortion.tolist(),
    }, indent=2))
    return [depth, color, meta]


def _parse(parser: argparse.ArgumentParser, argv: list[str], frames: int,
           frames_help: str) -> tuple[argparse.Namespace, Config]:
    """The options render and record share: the scene, how many frames, noise, the pose."""
    parser.add_argument("--scene", default=None, help="scene file or shipped scene name")
    parser.add_argument("--frames", type=int, default=frames, help=frames_help)
    parser.add_argument("--noise", choices=("on", "off"), default="on")
    parser.add_argument("--start-pose", default=None,
                        help="named start pose (default: the scene's)")
    add_config_args(parser)
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be at least 1")
    config = config_from_args(args)
    select_model(config.robot.model, config.robot.camera_mount)  # the camera's kinematics
    return args, config


def _simulated_frames(args: argparse.Namespace, config: Config
                      ) -> tuple[str, str, Iterator[RgbdFrame]]:
    """(scene path, start pose, the simulated camera's frames there, 1/fps apart)."""
    from services.camera.sim import SimulatedCamera

    scene = load_scene(args.scene or config.camera.scene)
    pose = known_start_pose(config.start_poses, args.start_pose or scene.start_pose)
    config.camera.noise.enabled = args.noise == "on"
    camera = SimulatedCamera(scene, config.camera)
    q = np.array(config.start_poses[pose].joints)
    start = time.time()
    frames = (camera.render(q, seq=k, stamp=start + k / config.camera.fps)
              for k in range(args.frames))
    return str(scene.path), pose, frames


@command("surfpath camera render", (SceneError,))
def render_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="surfpath camera render",
                                     description="render frames of a scene to PNG + JSON")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    args, config = _parse(parser, argv, 1, "consecutive frames (1/fps apart)")
    scene, pose, frames = _simulated_frames(args, config)
    t0 = time.perf_counter()
    for k, frame in enumerate(frames):
        write_frame(frame, args.out, k)
        now = time.perf_counter()
        print(f"frame {k}: {np.count_nonzero(frame.depth)} depth returns, "
              f"{(now - t0) * 1e3:.1f} ms to render and write")
        t0 = now
    print(f"wrote {args.frames} frame(s) of {scene} from {pose} to {args.out}")
    return 0


@command("surfpath camera record", (SceneError,))
def record_main(argv: list[str]) -> int:
    from services.camera.realsense import RealSenseError
    from services.camera.rs_recording import record_device, write_recording

    parser = argparse.ArgumentParser(
        prog="surfpath camera record",
        description="write a RealSense recording (camera.backend realsense: the device; "
                    "else the simulated camera) that camera.backend bag plays")
    parser.add_argument("--out", required=True, type=Path, help="recording, .db3 or .bag")
    args, config = _parse(parser, argv, 30, "frames to record (1/fps apart)")
    cam = config.camera
    try:
        if cam.backend == "realsense":
            n = record_device(args.out, cam.width, cam.height, cam.fps, args.frames, cam.serial)
            print(f"recorded {n} frames of the RealSense device to {args.out}")
            return 0
        scene, pose, frames = _simulated_frames(args, config)
        n = write_recording(args.out, frames, cam.fps)
    except RealSenseError as exc:
        print(f"surfpath camera record: {exc}", file=sys.stderr)
        return 1
    print(f"recorded {n} simulated frames of {scene} from {pose} to {args.out}")
    return 0


def list_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="surfpath camera list",
                                     description="list shipped scenes and RealSense devices")
    parser.parse_args(argv)
    from services.camera.realsense import RealSenseError, list_devices

    print("shipped scenes: " + ", ".join(scene_names()))
    try:
        devices = list_devices()
    except RealSenseError as exc:
        print(f"RealSense devices: unavailable: {exc}", file=sys.stderr)
        return 1
    if not devices:
        print("RealSense devices: none connected")
    for dev in devices:
        print(f"RealSense device: {dev['name']} serial {dev['serial']} "
              f"firmware {dev['firmware']} usb {dev['usb']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    commands = {"render": render_main, "record": record_main, "list": list_main}
    if not argv or argv[0] not in commands:
        print("usage: surfpath camera {render,record,list} [options]", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])
