"""Recorded outputs against new ones, step by step: plain functions over messages.

Each comparison gives rows: one quantity of one step, its recorded and its new value,
the largest difference and whether it is within the tolerance. Counts and ids must be
equal; positions are compared as the largest distance between matching points (m),
normals and camera axes as the largest angle between them (deg), IK solutions as the
largest joint difference (rad) over the targets reachable in both. Rows only compare
positions when the counts agree (which point matches which is otherwise unknown).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from common import messages as m
from common.geometry import pose7_to_matrix

SAME, DIFFERS, NOT_RECORDED, MISSING_INPUT, FAILED = (
    "same", "differs", "not recorded", "missing input", "failed")


@dataclass(frozen=True)
class Tolerances:
    """Largest differences that still agree. The defaults allow float rounding only:
    with unchanged parameters on the same machine the outputs are bit for bit equal."""

    position_m: float = 1e-6
    angle_deg: float = 1e-3
    joint_rad: float = 1e-6


@dataclass
class Row:
    request_id: str
    step: str  # capture, clusters, profiles, targets, ik
    quantity: str
    recorded: str
    new: str
    diff: float | None = None  # largest difference, in the quantity's unit
    unit: str = ""
    status: str = SAME

    @property
    def differs(self) -> bool:
        return self.status in (DIFFERS, FAILED)


class Rows(list):
    """Rows of one step, with helpers that add a compared quantity."""

    def __init__(self, request_id: str, step: str):
        super().__init__()
        self.request_id, self.step = request_id, step

    def count(self, quantity: str, recorded: object, new: object) -> bool:
        same = recorded == new
        self.append(Row(self.request_id, self.step, quantity, _text(recorded), _text(new),
                        status=SAME if same else DIFFERS))
        return same

    def measure(self, quantity: str, diff: float, tolerance: float, unit: str) -> None:
        self.append(Row(self.request_id, self.step, quantity, "", "", float(diff), unit,
                        SAME if diff <= tolerance else DIFFERS))

    def note(self, quantity: str, recorded: str, new: str, status: str) -> None:
        self.append(Row(self.request_id, self.step, quantity, recorded, new, status=status))


def _text(value: object) -> str:
    if isinstance(value, (list, tuple)) and len(value) > 8:
        return f"[{', '.join(map(str, value[:8]))}, ... ({len(value)})]"
    return str(value)


def max_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between matching rows (0 for none)."""
    if not len(a):
        return 0.0
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float), axis=1).max())


def max_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Largest angle between matching vectors; atan2 keeps tiny angles exact. A zero
    vector matches only a zero vector."""
    if not len(a):
        return 0.0
    a, b = np.asarray(a, float), np.asarray(b, float)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    angle = np.degrees(np.arctan2(cross, np.einsum("ij,ij->i", a, b)))
    zero_a, zero_b = ~a.any(axis=1), ~b.any(axis=1)
    angle = np.where(zero_a & zero_b, 0.0, np.where(zero_a | zero_b, 180.0, angle))
    return float(angle.max())


def compare_cloud(rid: str, recorded: m.PointCloud, new: m.PointCloud,
                  tol: Tolerances, step: str = "capture") -> Rows:
    rows = Rows(rid, step)
    rows.count("kept samples", recorded.kept_samples, new.kept_samples)
    if rows.count("cloud points", len(recorded.points), len(new.points)):
        rows.measure("cloud positions", max_distance(recorded.points, new.points),
                     tol.position_m, "m")
    return rows


def compare_clusters(rid: str, recorded: m.Clusters, new: m.Clusters, tol: Tolerances) -> Rows:
    rows = Rows(rid, "clusters")
    if rows.count("clusters", len(recorded.ids), len(new.ids)):
        rows.count("cluster sizes", recorded.sizes.tolist(), new.sizes.tolist())
        rows.measure("centroids", max_distance(recorded.centroids, new.centroids),
                     tol.position_m, "m")
    rows.count("selected", recorded.selected, new.selected)
    if rows.count("voxels", len(recorded.points), len(new.points)):
        rows.measure("voxel positions", max_distance(recorded.points, new.points),
                     tol.position_m, "m")
        rows.measure("voxel normals", max_angle_deg(recorded.normals, new.normals),
                     tol.angle_deg, "deg")
        rows.count("labels differing", 0, int((recorded.labels != new.labels).sum()))
    return rows


def compare_profiles(rid: str, recorded: m.Profiles, new: m.Profiles, tol: Tolerances) -> Rows:
    rows = Rows(rid, f"profiles {recorded.mode}")
    if rows.count("profiles", len(recorded.axes), len(new.axes)):
        rows.count("slices", [f"{a}{i}" for a, i in zip(recorded.axes, recorded.slice_indices)],
                   [f"{a}{i}" for a, i in zip(new.axes, new.slice_indices)])
    if rows.count("profile points", len(recorded.points), len(new.points)):
        rows.count("points per profile", np.bincount(recorded.profile_ids).tolist(),
                   np.bincount(new.profile_ids).tolist())
        rows.measure("profile positions", max_distance(recorded.points, new.points),
                     tol.position_m, "m")
        rows.measure("profile normals", max_angle_deg(recorded.normals, new.normals),
                     tol.angle_deg, "deg")
    return rows


def camera_axes(poses: np.ndarray) -> np.ndarray:
    return pose7_to_matrix(poses)[:, :3, 2] if len(poses) else np.zeros((0, 3))


def compare_targets(rid: str, recorded: m.InspectionTargets, new: m.InspectionTargets,
                    tol: Tolerances, step: str = "targets") -> Rows:
    rows = Rows(rid, step)
    # The targets service lists the parameters it used and what each filter removed: a
    # difference there says why (and shows a recording made with another configuration).
    counts = {k for k in {*recorded.parameters, *new.parameters}
              if k.startswith("removed_") or k in ("profile_points", "targets")}
    for quantity, keys in (("target parameters", None), ("filter counts", counts)):
        changed = sorted(k for k in {*recorded.parameters, *new.parameters}
                         if (k in counts) == (keys is not None)
                         and recorded.parameters.get(k) != new.parameters.get(k))
        rows.count(quantity, ", ".join(f"{k}={recorded.parameters.get(k)}" for k in changed),
                   ", ".join(f"{k}={new.parameters.get(k)}" for k in changed))
    if rows.count("targets", len(recorded.camera_poses), len(new.camera_poses)):
        rows.count("targets per profile", np.bincount(recorded.profile_ids).tolist(),
                   np.bincount(new.profile_ids).tolist())
        rows.measure("camera positions", max_distance(recorded.camera_poses[:, :3],
                                                      new.camera_poses[:, :3]),
                     tol.position_m, "m")
        rows.measure("camera axes", max_angle_deg(camera_axes(recorded.camera_poses),
                                                  camera_axes(new.camera_poses)),
                     tol.angle_deg, "deg")
        rows.measure("surface points", max_distance(recorded.surface_points,
                                                    new.surface_points), tol.position_m, "m")
        rows.measure("target normals", max_angle_deg(recorded.normals, new.normals),
                     tol.angle_deg, "deg")
    return rows


def compare_plans(rid: str, recorded: m.MotionPlan, new: m.MotionPlan, tol: Tolerances,
                  step: str = "ik") -> Rows:
    rows = Rows(rid, step)
    if not rows.count("planned targets", len(recorded.q), len(new.q)):
        rows.count("reachable", int(recorded.reachable.sum()), int(new.reachable.sum()))
        return rows
    rows.count("reachable", int(recorded.reachable.sum()), int(new.reachable.sum()))
    rows.count("reachability differing", 0, int((recorded.reachable != new.reachable).sum()))
    both = recorded.reachable & new.reachable
    diff = float(np.abs(recorded.q[both] - new.q[both]).max()) if both.any() else 0.0
    rows.measure("joint angles", diff, tol.joint_rad, "rad")
    return rows


# -- reports --------------------------------------------------------------------------


def agree(rows: list[Row]) -> bool:
    return not any(r.differs for r in rows)


# The counts that head a step's line in the table, and their short names.
HEADLINE = {"cloud points": "points", "clusters": "clusters", "voxels": "voxels",
            "profiles": "profiles", "profile points": "points", "targets": "targets",
            "planned targets": "planned", "reachable": "reachable", "frames": "frames"}


def _columns(head: tuple[str, ...], body: list[tuple[str, ...]]) -> str:
    widths = [max(len(str(c)) for c in col) for col in zip(head, *body)]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(line, widths)).rstrip()
             for line in (head, *body)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _headline(value: str, row: Row) -> str:
    if value == "-" or row.status in (FAILED, MISSING_INPUT):
        return value
    return f"{value} {HEADLINE[row.quantity]}"


def table(rows: list[Row]) -> str:
    """One line per step (its counts, recorded and new, and its largest differences),
    then every quantity that does not agree."""
    body = []
    for rid, step, outcome, group in step_summary(rows):
        heads = [r for r in group if r.quantity in HEADLINE]
        recorded = ", ".join(_headline(r.recorded, r) for r in heads)
        new = ", ".join(_headline(r.new, r) for r in heads)
        worst: dict[str, float] = {}
        for r in group:
            if r.diff is not None:
                worst[r.unit] = max(worst.get(r.unit, 0.0), r.diff)
        diffs = ", ".join(f"{v:.3g} {u}" for u, v in worst.items()) or "-"
        body.append((step, rid, recorded, new, diffs, outcome))
    out = _columns(("step", "request", "recorded", "new", "max diff", "result"), body)
    odd = [r for r in rows if r.status in (DIFFERS, FAILED, MISSING_INPUT)]
    if odd:
        out += "\n\nnot agreeing:\n" + "\n".join(
            f"  {r.step} {r.request_id}: {r.quantity}: "
            + (f"max diff {r.diff:.3g} {r.unit}" if r.diff is not None
               else f"recorded {r.recorded}, new {r.new}") + f" ({r.status})" for r in odd)
    return out


def details(rows: list[Row]) -> str:
    """Every compared quantity, one line each."""
    return _columns(("step", "request", "quantity", "recorded", "new", "max diff", "result"),
                    [(r.step, r.request_id, r.quantity, r.recorded, r.new,
                      "" if r.diff is None else f"{r.diff:.3g} {r.unit}", r.status)
                     for r in rows])


def step_summary(rows: list[Row]) -> list[tuple[str, str, str, list[Row]]]:
    """(request id, step, outcome, its rows) per step, in order; outcome is the worst row's."""
    steps: dict[tuple[str, str], list[Row]] = {}
    for r in rows:
        steps.setdefault((r.request_id, r.step), []).append(r)
    order = (FAILED, DIFFERS, MISSING_INPUT, NOT_RECORDED, SAME)
    return [(rid, step, next(s for s in order if any(r.status == s for r in group)), group)
            for (rid, step), group in steps.items()]


def write_json(path: Path, report: dict, rows: list[Row]) -> None:
    out = {**report, "agree": agree(rows), "rows": [asdict(r) for r in rows]}
    Path(path).write_text(json.dumps(out, indent=2) + "\n")


def write_junit(path: Path, suite: str, rows: list[Row]) -> None:
    """One test case per step: a failure when it differs, an error when the recording
    lacks its inputs, skipped when the recording ends before its outputs."""
    steps = step_summary(rows)
    root = ET.Element("testsuites")
    el = ET.SubElement(root, "testsuite", name=suite, tests=str(len(steps)),
                       failures=str(sum(s[2] in (DIFFERS, FAILED) for s in steps)),
                       errors=str(sum(s[2] == MISSING_INPUT for s in steps)),
                       skipped=str(sum(s[2] == NOT_RECORDED for s in steps)))
    for rid, step, outcome, group in steps:
        case = ET.SubElement(el, "testcase", classname=suite, name=f"{step} {rid}")
        detail = "\n".join(f"{r.quantity}: recorded {r.recorded} new {r.new}"
                           + ("" if r.diff is None else f" max diff {r.diff:.3g} {r.unit}")
                           + f" ({r.status})" for r in group if r.status != SAME)
        if outcome in (DIFFERS, FAILED):
            ET.SubElement(case, "failure", message=f"{step} {rid} {outcome}").text = detail
        elif outcome == MISSING_INPUT:
            ET.SubElement(case, "error", message=f"{step} {rid}: missing input").text = detail
        elif outcome == NOT_RECORDED:
            ET.SubElement(case, "skipped", message=detail or outcome)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
