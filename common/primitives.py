"""Mesh primitives for scene files: each builds a mesh in its own frame from plain numbers
(the scene's pose places it). Closed solids are wound outward; open sheets face +z."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import open3d as o3d


def from_arrays(vertices: np.ndarray, triangles: np.ndarray) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, float)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))


def merge(meshes: Sequence[o3d.geometry.TriangleMesh]) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh()
    for mesh in meshes:
        out += mesh
    return out


def signed_volume(mesh: o3d.geometry.TriangleMesh) -> float:
    v = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def outward(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """Flip a closed mesh's winding so its normals point out of the material."""
    if signed_volume(mesh) < 0:
        mesh.triangles = o3d.utility.Vector3iVector(np.asarray(mesh.triangles)[:, ::-1].copy())
    return mesh


def centred_box(sx: float, sy: float, sz: float) -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    box.translate((-sx / 2, -sy / 2, -sz / 2))
    return box


def plane(sx: float, sy: float) -> o3d.geometry.TriangleMesh:
    """A rectangle in the xy plane centred at the origin, facing +z."""
    v = np.array([[-sx / 2, -sy / 2, 0], [sx / 2, -sy / 2, 0], [sx / 2, sy / 2, 0],
                  [-sx / 2, sy / 2, 0]])
    return from_arrays(v, np.array([[0, 1, 2], [0, 2, 3]]))


def grid(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> o3d.geometry.TriangleMesh:
    """A height field z[i, j] over x[i], y[j] as a triangle mesh."""
    nx, ny = len(xs), len(ys)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.stack([X.ravel(), Y.ravel(), zs.ravel()], axis=1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return from_arrays(vertices, triangles)


def inclined_plane(length: float, width: float, angle_deg: float,
                   thickness: float = 0.0) -> o3d.geometry.TriangleMesh:
    """A sheet (length along x, width along y) pitched up by `angle_deg` about y, its
    lower edge on the local origin's xy plane; `thickness` > 0 makes it a plate."""
    angle = math.radians(angle_deg)
    sheet = centred_box(length, width, thickness) if thickness > 0 else plane(length, width)
    R = sheet.get_rotation_matrix_from_xyz((0.0, -angle, 0.0))
    sheet.rotate(R, center=(0.0, 0.0, 0.0))
    sheet.translate((0.0, 0.0, abs(length / 2 * math.sin(angle)) + thickness / 2))
    return sheet


def wave_sheet(sx: float, sy: float, amplitude: float, wavelength: float,
               step: float) -> o3d.geometry.TriangleMesh:
    """z = amplitude * sin(2 pi x / wavelength) over sx x sy, centred, at `step` grid."""
    xs = np.linspace(-sx / 2, sx / 2, max(2, int(math.ceil(sx / step)) + 1))
    ys = np.linspace(-sy / 2, sy / 2, max(2, int(math.ceil(sy / step)) + 1))
    zs = np.repeat((amplitude * np.sin(2 * np.pi * xs / wavelength))[:, None], len(ys), axis=1)
    return grid(xs, ys, zs)


def naca4(code: str, chord: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed NACA 4-digit section (x, z), x from the leading edge; cosine spacing."""
    m, p, t = int(code[0]) / 100.0, int(code[1]) / 10.0, int(code[2:]) / 100.0
    beta = np.linspace(0.0, np.pi, n)
    x = (1 - np.cos(beta)) / 2
    # closed trailing edge (-0.1036 instead of -0.1015)
    yt = 5 * t * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3
                  - 0.1036 * x**4)
    if m > 0 and p > 0:
        front = x < p
        yc = np.where(front, m / p**2 * (2 * p * x - x**2),
                      m / (1 - p) ** 2 * ((1 - 2 * p) + 2 * p * x - x**2))
        dyc = np.where(front, 2 * m / p**2 * (p - x), 2 * m / (1 - p) ** 2 * (p - x))
    else:
        yc, dyc = np.zeros_like(x), np.zeros_like(x)
    theta = np.arctan(dyc)
    xu, zu = x - yt * np.sin(theta), yc + yt * np.cos(theta)
    xl, zl = x + yt * np.sin(theta), yc - yt * np.cos(theta)
    # one loop: trailing edge over the upper surface to the leading edge, back underneath
    xs = np.concatenate([xu[::-1], xl[1:-1]]) * chord
    zs = np.concatenate([zu[::-1], zl[1:-1]]) * chord
    return xs, zs


def aerofoil(code: str, chord: float, span: float, n: int) -> o3d.geometry.TriangleMesh:
    """NACA 4-digit section `code` (chord along x, thickness along z) of `n` outline
    points, extruded along y (span), centred on the mid-chord; closed with end caps."""
    xs, zs = naca4(code, chord, n)
    xs = xs - chord / 2
    k = len(xs)
    spans = max(2, int(math.ceil(span / 0.01)) + 1)
    ys = np.linspace(-span / 2, span / 2, spans)
    vertices = np.concatenate([np.stack([xs, np.full(k, y), zs], 1) for y in ys])
    ring = np.arange(k)
    nxt = (ring + 1) % k
    station = np.arange(spans - 1)[:, None] * k
    a, b = (station + ring).ravel(), (station + nxt).ravel()
    c, d = (station + k + nxt).ravel(), (station + k + ring).ravel()
    sides = [np.stack([a, c, b], 1), np.stack([a, d, c], 1)]
    # end caps: fans from the section's centroid
    caps_v = np.array([[xs.mean(), -span / 2, zs.mean()], [xs.mean(), span / 2, zs.mean()]])
    c0, c1 = len(vertices), len(vertices) + 1
    last = (spans - 1) * k
    caps = [np.stack([np.full(k, c0), ring, nxt], 1),
            np.stack([np.full(k, c1), last + nxt, last + ring], 1)]
    return outward(from_arrays(np.concatenate([vertices, caps_v]),
                                 np.concatenate(sides + caps)))


def suction_roll(inner: float, wall: float, length: float,
                 n: int) -> o3d.geometry.TriangleMesh:
    """A hollow cylinder (axis along x, centred) whose inside the robot can stand in."""
    outer = inner + wall
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    xs = np.array([-length / 2, length / 2])
    rings = []
    for radius in (inner, outer):
        for x in xs:
            rings.append(np.stack([np.full(n, x), radius * np.cos(angles),
                                   radius * np.sin(angles)], 1))
    vertices = np.concatenate(rings)  # rings: inner-, inner+, outer-, outer+
    i = np.arange(n)
    j = (i + 1) % n

    def band(r0: int, r1: int) -> list[np.ndarray]:
        a, b, c, d = r0 * n + i, r0 * n + j, r1 * n + j, r1 * n + i
        return [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]

    triangles = np.concatenate(band(0, 1) + band(3, 2) + band(2, 0) + band(1, 3))
    return outward(from_arrays(vertices, triangles))


def bench(length: float, depth: float, height: float, seat: float,
          leg: float) -> o3d.geometry.TriangleMesh:
    """A bench: seat slab (`seat` thick) on four legs (`leg` wide); length along x, depth
    along y, height to the seat top."""
    slab = centred_box(length, depth, seat)
    slab.translate((0, 0, height - seat / 2))
    parts = [slab]
    leg_h = height - seat
    for sx in (-1, 1):
        for sy in (-1, 1):
            post = centred_box(leg, leg, leg_h)
            post.translate((sx * (length / 2 - leg / 2), sy * (depth / 2 - leg / 2), leg_h / 2))
            parts.append(post)
    return merge(parts)


def ellipsoid(semi_axes: Sequence[float], n: int) -> o3d.geometry.TriangleMesh:
    """An ellipsoid with semi-axes (a, b, c) along x, y, z, centred: a unit sphere of
    resolution `n` stretched."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=n)
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices)
                                               * np.asarray(semi_axes, float))
    return mesh


def pyramid(base: float, height: float) -> o3d.geometry.TriangleMesh:
    """A square pyramid: base `base` wide on the local xy plane, centred, apex at
    `height` on +z."""
    h = base / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0], [0, 0, height]])
    triangles = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    return outward(from_arrays(v, triangles))


def extruded_profile(xs: np.ndarray, zs: np.ndarray, width: float) -> o3d.geometry.TriangleMesh:
    """A solid whose section is the profile z(x) >= 0 (vertices xs, zs; a repeated x is
    a vertical step) above the local xy plane, extruded over `width` along y, centred in
    y; its ends are closed, its bottom is left open (it rests on something)."""
    xs, zs = np.asarray(xs, float), np.asarray(zs, float)
    xs = np.concatenate([[xs[0]], xs, [xs[-1]]])  # down to the base at both ends
    zs = np.concatenate([[0.0], zs, [0.0]])
    top = grid(xs, np.array([-width / 2, width / 2]), np.repeat(zs[:, None], 2, axis=1))
    n = len(xs)
    # each end: a strip of quads between the profile and the base
    ends = []
    for y, flip in ((-width / 2, True), (width / 2, False)):
        v = np.concatenate([np.stack([xs, np.full(n, y), zs], 1),
                            np.stack([xs, np.full(n, y), np.zeros(n)], 1)])
        i = np.arange(n - 1)
        quads = np.concatenate([np.stack([i, i + 1, n + i + 1], 1),
                                np.stack([i, n + i + 1, n + i], 1)])
        ends.append(from_arrays(v, quads[:, ::-1] if flip else quads))
    mesh = merge([top, *ends])
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    area = np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    return from_arrays(v, t[area > 1e-12])  # a riser's end strip has no area


def stepped_block(size: Sequence[float], steps: int) -> o3d.geometry.TriangleMesh:
    """A staircase block: `steps` equal steps rising along x to the full height, length
    sx along x, width sy along y, height sz; centred in x and y, on the local xy plane."""
    sx, sy, sz = size
    edges = np.linspace(-sx / 2, sx / 2, steps + 1)
    heights = sz * np.arange(1, steps + 1) / steps
    xs = np.repeat(edges, 2)[1:-1]  # each inner edge twice: a riser
    zs = np.repeat(heights, 2)
    return extruded_profile(xs, zs, sy)


def pipe_elbow(radius: float, bend_radius: float, angle_deg: float, n: int,
               straight: float = 0.0) -> o3d.geometry.TriangleMesh:
    """A pipe bend: a tube of `radius` along an arc of `bend_radius` through `angle_deg`
    in the local xy plane (centred on the origin, starting on +x heading +y), with a
    straight run of `straight` at each end; open ends."""
    angle = math.radians(angle_deg)
    arc = max(2, int(math.ceil(n * angle / (2 * np.pi))) + 1)
    t = np.linspace(0.0, angle, arc)
    centres = np.stack([bend_radius * np.cos(t), bend_radius * np.sin(t), np.zeros(arc)], 1)
    tangents = np.stack([-np.sin(t), np.cos(t), np.zeros(arc)], 1)
    if straight > 0:
        first, last = centres[0] - straight * tangents[0], centres[-1] + straight * tangents[-1]
        centres = np.concatenate([[first], centres, [last]])
        tangents = np.concatenate([[tangents[0]], tangents, [tangents[-1]]])
    outwards = np.cross(tangents, [0.0, 0.0, 1.0])  # in-plane, away from the bend's centre
    around = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = (np.cos(around)[None, :, None] * outwards[:, None, :]
            + np.sin(around)[None, :, None] * np.array([0.0, 0.0, 1.0]))
    vertices = (centres[:, None, :] + radius * ring).reshape(-1, 3)
    rows = len(centres)
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(n), indexing="ij")
    a, b = i * n + j, i * n + (j + 1) % n
    c, d = (i + 1) * n + (j + 1) % n, (i + 1) * n + j
    # wound so that the normals point away from the tube's axis (an open tube has no
    # volume to orient by)
    triangles = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                                np.stack([a, d, c], -1).reshape(-1, 3)])
    return from_arrays(vertices, triangles)
