"""Scene files: shipped scenes, primitives, mesh files and the errors of bad files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.config import Config
from common.primitives import naca4, signed_volume
from common.scene import (
    PRIMITIVES,
    SCENES_DIR,
    SceneError,
    inspection_scene_names,
    load_scene,
    parse_scene,
    scene_names,
)
from conftest import ROOT

SHIPPED = ("default", "strobe_sheet", "suction_roll", "bench", "wave_sheet", "sphere",
           "distractor", "car", "pipe", "pipe_elbow", "stepped_block", "pyramids", "hull")


def test_every_shipped_scene_loads_with_an_inspected_object():
    assert set(SHIPPED) <= set(scene_names())
    for name in SHIPPED:
        scene = load_scene(name)
        assert scene.path.name == f"{name}.yaml"
        assert scene.start_pose in Config().start_poses
        assert len(scene.object_mesh().triangles) > 0
        assert all(o.role in ("object", "distractor", "ground") for o in scene.objects)
        assert len(scene.all_meshes()) == len(scene.objects)


def test_the_inspection_scenes_leave_out_the_calibration_board_and_load_without_opencv():
    assert set(inspection_scene_names()) == set(scene_names()) - {"calibration"}
    # `./run demo` installs no OpenCV, and `surfpath eval all` scores these scenes
    script = ("import sys; sys.modules['cv2'] = None\n"
              "from common.scene import inspection_scene_names, load_scene\n"
              "print(len([load_scene(name) for name in inspection_scene_names()]))")
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert int(result.stdout) == len(scene_names()) - 1
    board = subprocess.run([sys.executable, "-c", "import sys; sys.modules['cv2'] = None\n"
                            "from common.scene import load_scene\nload_scene('calibration')"],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert board.returncode != 0 and "need OpenCV" in board.stderr


def test_default_scene_is_an_aerofoil_in_front_of_the_robot_at_working_height():
    scene = load_scene("default")
    assert scene.ground and any(o.role == "ground" and o.name == "ground" for o in scene.objects)
    box = scene.object_mesh().get_axis_aligned_bounding_box()
    lo, hi = box.min_bound, box.max_bound
    np.testing.assert_allclose(hi - lo, [0.30, 0.40, 0.30 * 0.12], atol=0.01)
    assert lo[0] > 0.2 and hi[0] < 0.6 and lo[2] > 0.05  # above the ground crop (trim_base)
    assert scene.object_mesh().is_watertight()


def test_strobe_and_distractor_scenes():
    strobe = load_scene("strobe_sheet")
    assert strobe.noise == {"strobe": True}
    sheet = strobe.object_mesh()
    area = sheet.get_surface_area()
    assert 0.09 < area < 0.115  # both faces of a 0.20 x 0.25 plate, plus its rim
    distractor = load_scene("distractor")
    roles = [o.role for o in distractor.objects]
    assert roles.count("distractor") == 1
    obj = distractor.object_mesh().get_axis_aligned_bounding_box()
    other = next(o for o in distractor.objects if o.role == "distractor")
    gap = obj.min_bound[1] - other.mesh.get_axis_aligned_bounding_box().max_bound[1]
    assert gap > 0.05  # farther apart than DBSCAN's eps


def test_naca_section_thickness_and_camber():
    x, z = naca4("2412", 1.0, 200)
    assert x.min() == pytest.approx(0.0, abs=1e-3) and x.max() == pytest.approx(1.0, abs=1e-6)
    upper, lower = z[: len(z) // 2 + 1], z[len(z) // 2 + 1:]
    assert upper.max() - lower.min() == pytest.approx(0.12, abs=0.01)
    assert upper.max() == pytest.approx(0.02 + 0.06, abs=0.01)  # camber + half thickness


def test_closed_primitives_have_outward_normals():
    for kind, extra in (("aerofoil", {"chord": 0.3, "span": 0.2}),
                        ("suction_roll", {"inner_radius": 0.5, "length": 1.0}),
                        ("box", {"size": [0.1, 0.2, 0.3]}),
                        ("ellipsoid", {"semi_axes": [0.3, 0.1, 0.05]}),
                        ("pyramid", {"base": 0.1, "height": 0.08}),
                        ("stepped_block", {"size": [0.24, 0.18, 0.12], "steps": 3})):
        scene = parse_scene({"objects": [{"primitive": kind, **extra}], "ground": False},
                            Path("inline.yaml"))
        assert signed_volume(scene.object_mesh()) > 0, kind
    assert {"box", "cylinder", "sphere", "plane", "inclined_plane", "wave_sheet", "aerofoil",
            "suction_roll", "bench", "ellipsoid", "pyramid", "stepped_block",
            "pipe_elbow"} <= set(PRIMITIVES)


def test_solids_hold_their_volume_and_the_elbow_faces_away_from_its_axis():
    def mesh(spec: dict):
        return parse_scene({"objects": [spec], "ground": False}, Path("inline.yaml")).object_mesh()

    # steps of 0.04, 0.08, 0.12 m over thirds of 0.24 m, 0.18 m wide (its open bottom
    # adds nothing to the signed volume)
    steps = mesh({"primitive": "stepped_block", "size": [0.24, 0.18, 0.12], "steps": 3})
    assert signed_volume(steps) == pytest.approx(0.08 * 0.18 * (0.04 + 0.08 + 0.12))
    assert signed_volume(mesh({"primitive": "pyramid", "base": 0.1, "height": 0.09})) == \
        pytest.approx(0.1 ** 2 * 0.09 / 3)
    ellipsoid = mesh({"primitive": "ellipsoid", "semi_axes": [0.3, 0.1, 0.05]})
    assert signed_volume(ellipsoid) == pytest.approx(4 / 3 * np.pi * 0.3 * 0.1 * 0.05, rel=0.01)
    elbow = mesh({"primitive": "pipe_elbow", "radius": 0.05, "bend_radius": 0.15,
                  "angle_deg": 90})
    elbow.compute_triangle_normals()
    v, t = np.asarray(elbow.vertices), np.asarray(elbow.triangles)
    centre = v[t].mean(axis=1)
    angle = np.clip(np.arctan2(centre[:, 1], centre[:, 0]), 0.0, np.pi / 2)
    axis = np.stack([0.15 * np.cos(angle), 0.15 * np.sin(angle), np.zeros(len(t))], 1)
    radial = centre - axis
    assert np.linalg.norm(radial, axis=1) == pytest.approx(0.05, abs=0.002)
    assert (np.einsum("ij,ij->i", np.asarray(elbow.triangle_normals), radial) > 0).all()
    with pytest.raises(SceneError, match="bend_radius"):
        mesh({"primitive": "pipe_elbow", "radius": 0.05, "bend_radius": 0.04})


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scene.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("body, words", [
    ("- mesh: meshes/missing.stl\n  name: part\n",
     ["object 0", "'part'", "'mesh'", "does not exist"]),
    ("- primitive: teapot\n", ["object 0", "'teapot'", "'primitive'", "unknown primitive"]),
    ("- primitive: box\n  size: [0.1, 0.1, 0.1]\n- primitive: sphere\n  name: ball\n"
     "  radius: 0.1\n  pose: [0.5, 0, 0.1]\n", ["object 1", "'ball'", "'pose'", "6 numbers"]),
    ("- primitive: cylinder\n  radius: -0.1\n  height: 0.2\n",
     ["object 0", "'radius'", "positive"]),
    ("- primitive: box\n  size: [0.1, -0.2, 0.1]\n", ["object 0", "'size'", "positive"]),
    ("- primitive: sphere\n", ["object 0", "'radius'", "missing"]),
    ("- primitive: sphere\n  radius: 0.1\n  radius_m: 0.2\n", ["'radius_m'", "unknown field"]),
    ("- primitive: sphere\n  radius: 0.1\n  role: decoration\n", ["'role'", "decoration"]),
])
def test_bad_scene_files_name_the_object_and_the_field(tmp_path, body, words):
    path = _write(tmp_path, "objects:\n" + body)
    with pytest.raises(SceneError) as err:
        load_scene(path)
    for word in words:
        assert word in str(err.value), (word, str(err.value))


def test_bad_scene_level_keys(tmp_path):
    with pytest.raises(SceneError, match="noise.strobe_hz"):
        load_scene(_write(tmp_path, "objects:\n- primitive: sphere\n  radius: 0.1\n"
                                    "noise: {strobe_hz: -3}\n"))
    with pytest.raises(SceneError, match="unknown key 'noise_level'"):
        load_scene(_write(tmp_path, "objects:\n- primitive: sphere\n  radius: 0.1\n"
                                    "noise_level: 2\n"))
    with pytest.raises(SceneError, match="no object has role 'object'"):
        load_scene(_write(tmp_path, "objects:\n- primitive: sphere\n  radius: 0.1\n"
                                    "  role: distractor\n"))
    with pytest.raises(SceneError, match="no shipped scene 'nonesuch'"):
        load_scene("nonesuch")


def test_car_scene_mesh_relative_to_the_scene_with_scale_and_pose():
    scene = load_scene("car")
    mesh_file = SCENES_DIR / "meshes" / "Subaru.stl"
    assert scene.objects[0].spec["mesh"] == "meshes/Subaru.stl" and mesh_file.is_file()
    notice = (SCENES_DIR / "meshes" / "README.md").read_text()
    assert "Subaru.stl" in notice and "derben" in notice and "thing:1995220" in notice
    box = scene.object_mesh().get_axis_aligned_bounding_box()
    # the original's bounds (x -0.215..0.215, z -0.217..0.046 at scale 0.008) moved by the
    # original world's placement (0.5, 0, 0.15)
    np.testing.assert_allclose(box.min_bound[[0, 2]], [0.285, -0.067], atol=0.005)
    np.testing.assert_allclose(box.max_bound[[0, 2]], [0.715, 0.196], atol=0.005)
    assert 20000 < len(scene.object_mesh().triangles) < 26000


def test_car_is_in_view_from_its_start_pose():
    from services.camera.sim import SimulatedCamera

    scene = load_scene("car")
    config = Config()
    config.camera.noise.enabled = False
    frame = SimulatedCamera(scene, config.camera).render(
        np.array(config.start_poses[scene.start_pose].joints))
    v, u = np.nonzero(frame.depth)
    z = frame.depth[v, u] * frame.depth_scale
    rays = np.stack([(u - frame.K[0, 2]) / frame.K[0, 0], (v - frame.K[1, 2]) / frame.K[1, 1],
                     np.ones(len(u))], 1) * z[:, None]
    world = rays @ frame.T_world_camera[:3, :3].T + frame.T_world_camera[:3, 3]
    on_car = world[:, 2] > 0.05  # above the ground crop (trim_base): the car's body
    assert on_car.mean() > 0.25, on_car.mean()  # 38 % of the returns at 69.4 deg HFOV
    centre = (v == frame.height // 2) & (u == frame.width // 2)
    assert on_car[centre].all()  # the view is centred on it (cluster_centered picks it)


def test_the_calibration_scene_holds_a_charuco_board_on_its_table():
    scene = load_scene("calibration")
    (board,) = scene.boards()
    assert board.board is not None and board.board.squares == (7, 5)
    # printed side up, 0.1 mm above the table top, the texture a white-margined print
    assert board.T_world_board[2, 2] == pytest.approx(-1.0)
    assert board.T_world_board[2, 3] == pytest.approx(0.1001)
    assert board.image.min() < 0.05 and board.image[0, 0] == pytest.approx(1.0)
    bad = {"objects": [{"primitive": "charuco", "dictionary": "9X9_1"}]}
    with pytest.raises(SceneError, match="object 0 .*'dictionary'.*9X9_1"):
        parse_scene(bad, Path("x.yaml"))
