"""Saved paths: the .npz format, append, offset, the original's N x 7 layout, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.geometry import matrix_to_pose7, pose7_to_matrix
from services.targets import cli, paths
from services.targets.generate import TargetParams, camera_from_tcp, plan_targets
from tests.test_targets import plane_profiles, sphere_profiles


@pytest.fixture
def plane_path() -> paths.SavedPath:
    pts, normals, ids = plane_profiles()
    targets = plan_targets(pts, normals, ids)
    return paths.SavedPath(targets, paths.new_metadata(scene="inclined-plane",
                                                       parameters=TargetParams().as_dict()))


def assert_same_targets(a, b):
    for name in ("camera_poses", "tcp_poses", "surface_points", "normals", "profile_ids"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name


def test_save_load_round_trip_is_exact(tmp_path, plane_path):
    file = paths.save_path(tmp_path / "plane", plane_path)
    assert file.suffix == ".npz"
    loaded = paths.load_path(file)
    assert_same_targets(loaded.targets, plane_path.targets)
    meta = loaded.metadata
    assert meta["format"] == "surfpath-path" and meta["version"] == 1
    assert meta["scene"] == "inclined-plane" and meta["frame"] == "world" and meta["units"] == "m"
    assert meta["parameters"]["z_offset"] == 0.25 and meta["targets"] == len(plane_path)
    again = paths.load_path(paths.save_path(tmp_path / "again.npz", loaded))
    assert again.metadata == meta
    assert_same_targets(again.targets, loaded.targets)


def test_append_round_trips_and_keeps_both_parts(tmp_path, plane_path):
    pts, normals, ids = sphere_profiles()
    sphere = paths.SavedPath(plan_targets(pts, normals, ids), paths.new_metadata(scene="sphere"))
    joined = paths.append_paths(plane_path, sphere)
    n = len(plane_path)
    assert len(joined) == n + len(sphere)
    assert np.array_equal(joined.targets.camera_poses[:n], plane_path.targets.camera_poses)
    assert np.array_equal(joined.targets.camera_poses[n:], sphere.targets.camera_poses)
    assert joined.targets.profile_ids[n:].min() > joined.targets.profile_ids[:n].max()
    assert joined.metadata["history"][-1]["op"] == "append"
    loaded = paths.load_path(paths.save_path(tmp_path / "joined.npz", joined))
    assert_same_targets(loaded.targets, joined.targets)


def test_joint_angles_round_trip_and_follow_append_and_offset(tmp_path, plane_path, capsys):
    n = len(plane_path)
    joints = np.random.default_rng(3).uniform(-1, 1, (n, 7))
    joints[[1, 4]] = np.nan  # unreachable targets
    planned = paths.SavedPath(plane_path.targets, plane_path.metadata, joints)
    loaded = paths.load_path(paths.save_path(tmp_path / "planned.npz", planned))
    assert np.array_equal(loaded.joints, joints, equal_nan=True)
    assert paths.load_path(paths.save_path(tmp_path / "plain.npz", plane_path)).joints is None
    both = paths.append_paths(loaded, loaded)
    assert both.joints.shape == (2 * n, 7)
    assert paths.append_paths(loaded, plane_path).joints is None  # unknown for a part
    assert paths.offset_path(loaded, np.zeros(3)).joints is loaded.joints
    assert paths.offset_path(loaded, np.array([0.0, 0.05, 0.0])).joints is None
    capsys.readouterr()
    assert cli.main(["show", str(tmp_path / "planned.npz")]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["joints"] == n - 2
    half = joints.copy()
    half[0, :3] = np.nan  # a row must be a whole solution or none
    with pytest.raises(paths.PathFileError, match="all-NaN rows"):
        paths.save_path(tmp_path / "bad.npz", paths.SavedPath(plane_path.targets, {}, half))
    with pytest.raises(paths.PathFileError, match=r"joints has shape \(3, 7\)"):
        paths.save_path(tmp_path / "bad.npz", paths.SavedPath(plane_path.targets, {}, joints[:3]))


def test_offset_moves_every_pose_and_keeps_orientations(plane_path):
    moved = paths.offset_path(plane_path, np.array([0.1, -0.02, 0.03]))
    t0, t1 = plane_path.targets, moved.targets
    assert np.allclose(t1.camera_poses[:, :3] - t0.camera_poses[:, :3], [0.1, -0.02, 0.03])
    assert np.allclose(t1.tcp_poses[:, :3] - t0.tcp_poses[:, :3], [0.1, -0.02, 0.03])
    assert np.array_equal(t1.camera_poses[:, 3:], t0.camera_poses[:, 3:])
    assert paths.mount_mismatch_m(moved) < 1e-9
    with pytest.raises(ValueError, match="three finite"):
        paths.offset_path(plane_path, np.array([0.0, np.nan, 0.0]))


def test_original_layout_imports_and_exports(tmp_path, plane_path):
    original = plane_path.targets.tcp_poses.copy()
    npy = tmp_path / "original.npy"
    np.save(npy, original)
    imported = paths.import_original(npy, frame="tcp", z_offset=0.25)
    assert np.array_equal(imported.targets.tcp_poses, original)
    assert np.allclose(imported.targets.camera_poses, plane_path.targets.camera_poses, atol=1e-9)
    # surface points are estimated along the optical axis at the standoff: exact here
    assert np.allclose(imported.targets.surface_points, plane_path.targets.surface_points,
                       atol=1e-9)
    out = paths.export_original(tmp_path / "back.npy", imported)
    assert np.array_equal(np.load(out), original)
    cam = paths.import_original(paths.export_original(tmp_path / "cam.npy", plane_path, "camera"),
                                frame="camera")
    assert np.allclose(matrix_to_pose7(camera_from_tcp(pose7_to_matrix(cam.targets.tcp_poses))),
                       cam.targets.camera_poses, atol=1e-9)


@pytest.mark.parametrize("array, words", [
    (np.zeros((4, 6)), "not N x 7"),
    (np.c_[np.zeros((2, 3)), np.tile([0, 0, 0, 2.0], (2, 1))], "quaternion"),
    (np.full((2, 7), np.nan), "NaN"),
])
def test_bad_original_files_are_named(tmp_path, array, words):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(paths.PathFileError, match=words):
        paths.import_original(tmp_path / "bad.npy")


def test_bad_path_files_are_named(tmp_path, plane_path):
    with pytest.raises(paths.PathFileError, match="no such file"):
        paths.load_path(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", camera_poses=np.zeros((1, 7)))
    with pytest.raises(paths.PathFileError, match="missing array"):
        paths.load_path(tmp_path / "other.npz")
    t = plane_path.targets
    np.savez(tmp_path / "wrong.npz", camera_poses=t.camera_poses, tcp_poses=t.tcp_poses[:-1],
             surface_points=t.surface_points, normals=t.normals, profile_ids=t.profile_ids,
             metadata=np.array(json.dumps(paths.new_metadata())))
    with pytest.raises(paths.PathFileError, match="tcp_poses has shape"):
        paths.load_path(tmp_path / "wrong.npz")


def test_cli_show_import_export_offset_append(tmp_path, plane_path, capsys):
    npy = tmp_path / "orig.npy"
    np.save(npy, plane_path.targets.tcp_poses)
    assert cli.main(["import", str(npy), str(tmp_path / "a.npz")]) == 0
    assert cli.main(["offset", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"),
                     "--z", "0.05"]) == 0
    assert cli.main(["append", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"),
                     "-o", str(tmp_path / "ab.npz")]) == 0
    assert cli.main(["export", str(tmp_path / "ab.npz"), str(tmp_path / "ab.npy")]) == 0
    capsys.readouterr()
    assert cli.main(["show", str(tmp_path / "ab.npz")]) == 0
    shown = json.loads(capsys.readouterr().out)
    n = len(plane_path)
    assert shown["summary"]["targets"] == 2 * n
    assert [h["op"] for h in shown["metadata"]["history"]] == ["append"]
    exported = np.load(tmp_path / "ab.npy")
    assert np.allclose(exported[n:, :3] - exported[:n, :3], [0, 0, 0.05])
    assert cli.main(["show", str(tmp_path / "nothing.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
