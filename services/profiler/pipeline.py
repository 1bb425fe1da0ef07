"""Alg. 1 steps 5-6 composed from the profiler's stages, timed per stage."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from common.config import PipelineConfig
from common.pipeline import PerceptionError, Pipeline, Stage, StageHook, Timings
from services.profiler import stages
from services.profiler.profiles import Profile, ProfileError, make_profiles


@dataclass
class ClusterResult:
    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    summary: stages.ClusterSummary
    selected: list[int]
    viewpoint: np.ndarray
    view_axis: np.ndarray
    timings: Timings = field(default_factory=Timings)

    def object_points(self, cluster_ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
        mask = np.isin(self.labels, cluster_ids)
        return self.points[mask], self.normals[mask]


@dataclass
class CloudState:
    """What the cloud stages read and write, from the merged cloud to the default pick."""

    points: np.ndarray
    viewpoint: np.ndarray
    view_axis: np.ndarray
    params: PipelineConfig
    weights: np.ndarray | None = None  # returns per point (a survey's voxel means); None: 1
    visible: bool = False  # every point was seen by its source (a survey's fused cloud)
    counts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    summary: stages.ClusterSummary | None = None
    selected: list[int] = field(default_factory=list)


def _voxels(s: CloudState) -> None:
    s.points, _, s.counts = stages.voxel_downsample(s.points, s.params.spacing,
                                                    weights=s.weights)


# How high the floor's own returns reach above its fitted plane: its 1 cm voxel means
# scatter by 5 to 9 mm (one sigma) at 0.5 to 0.7 m on every shipped scene.
SUPPORT_NOISE_M = 0.02


def _support(s: CloudState) -> None:
    """The support surface found by a plane fit, and everything within `trim_base` of it
    or below it, removed, except the object's foot: points between the floor's noise
    (`SUPPORT_NOISE_M`) and `trim_base` joined to what stands above `trim_base` (with
    `ground_removal = "height"` the sampler trimmed at z = 0)."""
    if s.params.ground_removal != "plane":
        return
    plane = stages.support_plane(s.points, s.params.spacing, SUPPORT_NOISE_M)
    if plane is None:
        return
    normal, d = plane
    height = s.points @ normal + d
    keep = height >= s.params.trim_base
    # the object's own foot, below trim_base but above the floor's noise, stays: what
    # joins the points above trim_base through points of that band
    keep |= stages.grown_from(s.points, keep, (height >= SUPPORT_NOISE_M) & ~keep,
                              1.5 * s.params.spacing)
    if not keep.any():
        raise PerceptionError(f"nothing above the support plane (z = {-d / normal[2]:.3f} m "
                              f"at the origin) by more than trim_base {s.params.trim_base} m")
    s.points, s.counts = s.points[keep], s.counts[keep]


def _line_of_sight(s: CloudState) -> None:
    if s.visible:  # a fused cloud's points were each tested from their own viewpoint
        return
    visible = stages.line_of_sight(s.points, s.viewpoint, s.view_axis, s.params.spacing)
    s.points, s.counts = s.points[visible], s.counts[visible]


def _strays(s: CloudState) -> None:
    keep = ~stages.stray_mask(s.points, s.counts, s.params.spacing)
    s.points, s.counts = s.points[keep], s.counts[keep]


def _normals(s: CloudState) -> None:
    p = s.params
    s.points, s.normals, _ = stages.fit_surface(
        s.points, s.viewpoint, p.normal_radius, p.normal_max_nn, weights=s.counts,
        fit=p.normal_fit)


def _dbscan(s: CloudState) -> None:
    s.labels = stages.cluster(s.points, s.params.eps, s.params.min_points)


def _discard(s: CloudState) -> None:
    p = s.params
    s.labels = stages.discard_small(s.labels, p.cluster_discard, s.points)
    s.summary = stages.summarise(s.points, s.labels)
    if len(s.summary.ids) == 0:
        raise PerceptionError(
            f"no cluster of more than {p.cluster_discard} points "
            f"(DBSCAN eps {p.eps} m, min_points {p.min_points}, {len(s.points)} points)")


def _select(s: CloudState) -> None:
    assert s.summary is not None
    try:
        s.selected = stages.select_clusters(s.summary, s.viewpoint, s.view_axis,
                                            s.params.cluster_centered, s.params.cluster_idx, [])
    except ValueError as exc:
        raise PerceptionError(str(exc)) from None


def _clustered(s: CloudState) -> tuple[np.ndarray, np.ndarray | None]:
    keep = s.labels >= 0
    return s.points[keep], s.normals[keep]


# Alg. 1 steps 5 and 6, in order; the names are the timing keys and debug entities
CLOUD_PIPELINE: Pipeline[CloudState] = Pipeline("profiler", (
    Stage("voxel_downsample", _voxels, lambda s: (s.points, None)),
    Stage("support_plane", _support, lambda s: (s.points, None)),
    Stage("line_of_sight", _line_of_sight, lambda s: (s.points, None)),
    Stage("strays", _strays, lambda s: (s.points, None)),
    Stage("normals", _normals, lambda s: (s.points, s.normals)),
    Stage("dbscan", _dbscan),
    Stage("clusters", _discard, _clustered),
    Stage("select", _select),
))


def process_cloud(points: np.ndarray, viewpoint: np.ndarray, view_axis: np.ndarray | None,
                  params: PipelineConfig, hook: StageHook | None = None,
                  weights: np.ndarray | None = None, visible: bool = False) -> ClusterResult:
    """Merged cloud -> clean, voxelised cloud with normals, its clusters and the default pick
    (`weights`: the returns each point stands for, see `stages.voxel_downsample`; `visible`:
    the points are known to be visible, each from where it was seen: a survey's fused
    cloud, whose points `viewpoint` may not see)."""
    timings = Timings()
    if len(points) == 0:
        raise PerceptionError("the cloud is empty")
    viewpoint = np.asarray(viewpoint, dtype=float)
    if view_axis is None:  # a cloud without its camera axis: look at the cloud's centroid
        view_axis = points.mean(axis=0) - viewpoint
    state = CLOUD_PIPELINE.run(CloudState(points, viewpoint, np.asarray(view_axis), params,
                                          weights, visible), timings, hook)
    assert state.summary is not None
    return ClusterResult(points=state.points, normals=state.normals, labels=state.labels,
                         summary=state.summary, selected=state.selected, viewpoint=viewpoint,
                         view_axis=state.view_axis, timings=timings)


@dataclass
class ProfileState:
    result: ClusterResult
    mode: str
    cluster_ids: list[int]
    params: PipelineConfig
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    profiles: list[Profile] = field(default_factory=list)
    edge_points: int = 0


def object_surface(result: ClusterResult, cluster_ids: list[int],
                   params: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    """The object's voxels and normals: the clusters `cluster_ids` names (empty: the
    default pick)."""
    chosen = result.selected
    if cluster_ids:
        try:
            chosen = stages.select_clusters(result.summary, result.viewpoint, result.view_axis,
                                            params.cluster_centered, params.cluster_idx,
                                            cluster_ids)
        except ValueError as exc:
            raise PerceptionError(str(exc)) from None
    return result.object_points(chosen)


def _object(s: ProfileState) -> None:
    s.points, s.normals = object_surface(s.result, s.cluster_ids, s.params)


def _profiles(s: ProfileState) -> None:
    s.profiles = make_profiles(s.points, s.normals, s.mode, s.params.spacing,
                               s.params.cluster_trim)


def _edges(s: ProfileState) -> None:
    """Profile points at the object's edge are left out (counted in `edge_points`): a
    view centred there looks past the silhouette as much as at the surface. A slab most
    of whose points lie on the edge runs along the silhouette (a span's tip): it goes
    whole, instead of leaving a few points centimetres apart."""
    if not s.profiles:
        return
    edge = stages.boundary_mask(s.points, s.normals, s.params.spacing)
    tree = cKDTree(s.points)
    kept = []
    for p in s.profiles:
        on_edge = edge[tree.query(p.points)[1]]
        s.edge_points += int(on_edge.sum())
        if (~on_edge).sum() >= 2 and on_edge.mean() <= 0.5:
            kept.append(dataclasses.replace(p, points=p.points[~on_edge],
                                            normals=p.normals[~on_edge]))
    if not kept:
        raise ProfileError(f"every one of the {len(s.profiles)} profile(s) runs along the "
                           f"object's edge ({s.edge_points} of "
                           f"{sum(len(p.points) for p in s.profiles)} points on it): the "
                           "object is too small or too thin for its spacing "
                           f"({s.params.spacing} m)")
    s.profiles = kept


def _profile_points(s: ProfileState) -> tuple[np.ndarray, np.ndarray | None] | None:
    if not s.profiles:
        return None
    return (np.concatenate([p.points for p in s.profiles]),
            np.concatenate([p.normals for p in s.profiles]))


PROFILE_PIPELINE: Pipeline[ProfileState] = Pipeline("profiles", (
    Stage("object", _object, lambda s: (s.points, s.normals)),
    Stage("slices", _profiles),
    Stage("profiles", _edges, _profile_points),
))


def profile(result: ClusterResult, mode: str, cluster_ids: list[int],
            params: PipelineConfig, hook: StageHook | None = None) -> tuple[list[Profile], Timings]:
    """The object's profiles in `mode`; `cluster_ids` empty: the default selection."""
    timings = Timings()
    state = PROFILE_PIPELINE.run(ProfileState(result, mode, cluster_ids, params), timings, hook)
    return state.profiles, timings
