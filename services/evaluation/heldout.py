"""Held-out shapes: free-form objects made at run time, never shipped as scenes, to see
whether the figures of the shipped scenes carry over to shapes nobody tuned for.

    surfpath eval heldout --out DIR [eval all options]

writes each shape's mesh (STL) and scene file into DIR, then runs `surfpath eval all` on
them. The meshes are fine (about 1 mm chords on the curved ones), so that the truth's
facets do not add normal error of their own; each rests where the arm sees it from the
default start pose.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d
import yaml

STAND = {"name": "stand", "role": "ground", "primitive": "cylinder", "radius": 0.04,
         "height": 0.06, "pose": [0.42, 0.0, 0.03, 0, 0, 0]}


def _torus() -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh.create_torus(torus_radius=0.12, tube_radius=0.04,
                                                  radial_resolution=240,
                                                  tubular_resolution=120)


def _cone() -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh.create_cone(radius=0.12, height=0.2, resolution=240,
                                                 split=4)


def _blob() -> o3d.geometry.TriangleMesh:
    """An egg-like body with gentle bumps: radius a smooth function of the direction."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=200)
    d = np.asarray(mesh.vertices)
    r = 0.12 * (1.0 + 0.12 * np.sin(4.0 * d[:, 0] + 1.0) * np.cos(3.0 * d[:, 1])
                + 0.08 * np.sin(5.0 * d[:, 2] + 0.5 * d[:, 0]))
    mesh.vertices = o3d.utility.Vector3dVector(d * r[:, None] * np.array([1.3, 1.0, 0.6]))
    return mesh


def _turned_box() -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(0.25, 0.18, 0.1)
    mesh.translate(-mesh.get_center())
    mesh.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, np.radians(30.0))),
                center=(0.0, 0.0, 0.0))
    return mesh


# name: (mesh, its pose x y z roll pitch yaw, on a stand, profile mode, what makes it hard)
SHAPES: dict[str, tuple[Callable[[], o3d.geometry.TriangleMesh], list[float], bool, str,
                        str]] = {
    "torus": (_torus, [0.45, 0.0, 0.04, 0, 0, 0], False, "multi-x",
              "a torus lying on the floor, tube radius 4 cm: curvature in two directions, "
              "a hole, and flanks meeting the floor"),
    "cone": (_cone, [0.45, 0.0, 0.0, 0, 0, 0], False, "multi-x",
             "a cone 0.2 m high standing on its base: steep ruled flanks and an apex"),
    "blob": (_blob, [0.42, 0.0, 0.12, 0, 0, 0], True, "multi-x",
             "an egg-like body 0.31 x 0.24 x 0.14 m with bumps of a few centimetres, on a "
             "stand: curvature that changes from point to point"),
    "turned_box": (_turned_box, [0.45, 0.0, 0.05, 0, 0, 0], False, "multi-y",
                   "a box turned 30 degrees about z: sharp edges not along the profiles"),
}


def write_heldout(directory: Path) -> list[Path]:
    """Each shape's STL and scene file in `directory`; returns the scene files."""
    directory.mkdir(parents=True, exist_ok=True)
    scenes = []
    for name, (make, pose, stand, mode, description) in SHAPES.items():
        mesh = make()
        mesh.compute_triangle_normals()
        o3d.io.write_triangle_mesh(str(directory / f"{name}.stl"), mesh)
        objects = [{"name": name, "mesh": f"{name}.stl", "pose": pose}]
        if stand:
            objects.append(STAND)
        scene = directory / f"{name}.yaml"
        scene.write_text(yaml.safe_dump({"description": f"Held out: {description}.",
                                         "objects": objects, "ground": True,
                                         "mode": mode}, sort_keys=False))
        scenes.append(scene)
    return scenes
