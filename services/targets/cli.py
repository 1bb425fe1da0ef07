"""`surfpath path show|import|export|offset|append`: saved inspection paths."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from common.cli import command
from services.targets import paths


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surfpath path", description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    show = sub.add_parser("show", help="print a path file's metadata and a summary")
    show.add_argument("file")
    show.add_argument("--poses", action="store_true", help="also print every camera pose")
    imp = sub.add_parser("import", help="original layout (N x 7 .npy) -> path file")
    imp.add_argument("npy")
    imp.add_argument("out")
    imp.add_argument("--frame", choices=paths.FRAMES, default="tcp",
                     help="whose poses the .npy holds (default tcp)")
    imp.add_argument("--z-offset", type=float, default=0.25,
                     help="standoff used to estimate the surface points (m)")
    exp = sub.add_parser("export", help="path file -> original layout (N x 7 .npy)")
    exp.add_argument("file")
    exp.add_argument("npy")
    exp.add_argument("--frame", choices=paths.FRAMES, default="tcp")
    off = sub.add_parser("offset", help="write a copy moved by x/y/z (m) for replay")
    off.add_argument("file")
    off.add_argument("out")
    for axis in "xyz":
        off.add_argument(f"--{axis}", type=float, default=0.0)
    app = sub.add_parser("append", help="join path files in order into one")
    app.add_argument("files", nargs="+")
    app.add_argument("-o", "--out", required=True)
    return parser


def _summary(saved: paths.SavedPath) -> dict:
    t = saved.targets
    summary = {"targets": len(t), "profiles": int(len(np.unique(t.profile_ids))),
               "path_length_m": round(t.path_length_m, 6),
               "mount_mismatch_m": paths.mount_mismatch_m(saved),
               "joints": None if saved.joints is None
               else int(np.isfinite(saved.joints).all(axis=1).sum())}
    if len(t):
        summary["camera_bounds_m"] = [t.camera_poses[:, :3].min(0).round(4).tolist(),
                                      t.camera_poses[:, :3].max(0).round(4).tolist()]
    return summary


@command("surfpath path", (paths.PathFileError, ValueError))
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.action == "show":
        saved = paths.load_path(args.file)
        print(json.dumps({"metadata": saved.metadata, "summary": _summary(saved)}, indent=2))
        if args.poses:
            np.savetxt(sys.stdout, saved.targets.camera_poses, fmt="%.6f",
                       header="camera poses: x y z qx qy qz qw")
    elif args.action == "import":
        saved = paths.import_original(args.npy, frame=args.frame, z_offset=args.z_offset)
        out = paths.save_path(args.out, saved)
        print(f"imported {len(saved)} {args.frame} poses from {args.npy} into {out}")
    elif args.action == "export":
        saved = paths.load_path(args.file)
        out = paths.export_original(args.npy, saved, frame=args.frame)
        print(f"exported {len(saved)} {args.frame} poses to {out}")
    elif args.action == "offset":
        offset = np.array([args.x, args.y, args.z])
        saved = paths.offset_path(paths.load_path(args.file), offset)
        out = paths.save_path(args.out, saved)
        print(f"wrote {len(saved)} targets moved by ({args.x}, {args.y}, {args.z}) m to {out}")
    else:
        saved = paths.load_path(args.files[0])
        for name in args.files[1:]:
            saved = paths.append_paths(saved, paths.load_path(name))
        out = paths.save_path(args.out, saved)
        print(f"wrote {len(saved)} targets from {len(args.files)} files to {out}")
    return 0
