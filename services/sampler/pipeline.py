"""Alg. 1 steps 3-4 composed from the sampler's stages, with the time each stage takes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.config import PipelineConfig
from common.messages import RgbdFrame
from common.pipeline import PerceptionError, Pipeline, Stage, Timings
from services.sampler.stages import (
    FrameCloud,
    crop_mask,
    depth_to_points,
    merge_clouds,
    same_pose,
    select_by_count_histogram,
    temporal_mean,
)


def flying_jump(params: PipelineConfig) -> float:
    """Depth jump between neighbouring pixels that marks a flying pixel: three voxels."""
    return 3.0 * params.spacing


@dataclass
class FrameState:
    frame: RgbdFrame
    params: PipelineConfig
    cloud: FrameCloud | None = None


def _depth_to_points(s: FrameState) -> None:
    f, p = s.frame, s.params
    s.cloud = depth_to_points(f.depth, f.K, f.depth_scale, f.T_world_camera,
                              p.depth_trunc + p.manual_offset, flying_jump_m=flying_jump(p),
                              color=f.color, distortion_model=f.distortion_model,
                              distortion=f.distortion)


def _crop(s: FrameState) -> None:
    assert s.cloud is not None
    # with the support plane fitted by the profiler, no fixed height trim here
    trim = s.params.trim_base if s.params.ground_removal == "height" else -np.inf
    keep = crop_mask(s.cloud.points, trim, s.params.offset_y, s.params.offset_z)
    s.cloud.points, s.cloud.colors = s.cloud.points[keep], s.cloud.colors[keep]


# Alg. 1 step 3 per frame (GeneratePointCloud, FilterPCD); the names are the timing keys
FRAME_PIPELINE: Pipeline[FrameState] = Pipeline("sampler", (
    Stage("depth_to_points", _depth_to_points),
    Stage("crop", _crop),
))


def frame_cloud(frame: RgbdFrame, params: PipelineConfig, timings: Timings) -> FrameCloud:
    """One frame -> its cropped world-frame cloud."""
    cloud = FRAME_PIPELINE.run(FrameState(frame, params), timings).cloud
    assert cloud is not None
    return cloud


@dataclass
class Sample:
    """The merged cloud of one capture and how it was made."""

    points: np.ndarray
    colors: np.ndarray
    viewpoint: np.ndarray
    view_axis: np.ndarray
    sample_counts: list[int]
    kept_samples: list[int]
    timings: Timings = field(default_factory=Timings)


def merge_samples(frames: list[RgbdFrame], clouds: list[FrameCloud], params: PipelineConfig,
                  timings: Timings) -> Sample:
    """Alg. 1 step 4: vote on the point counts, merge the kept samples: frames from one
    pose by the per-pixel mean of their depths (`stages.temporal_mean`), others by
    concatenating their clouds."""
    if not frames:
        raise PerceptionError("no frames to merge")
    if all(c.valid_pixels == 0 for c in clouds):
        raise PerceptionError(f"no valid depth in any of the {len(frames)} frames "
                              f"(within {params.depth_trunc + params.manual_offset:.2f} m)")
    counts = [c.count for c in clouds]
    if not any(counts):
        raise PerceptionError("everything was cropped away (trim_base, offset_y, offset_z)")
    with timings.stage("select"):
        kept = select_by_count_histogram(counts)
    with timings.stage("merge"):
        poses = [frames[i].T_world_camera for i in kept]
        if len(kept) > 1 and same_pose(poses):
            # one viewpoint: the depths averaged per pixel, then one cloud as a frame's
            mean = FrameState(frames[kept[0]], params)
            f = mean.frame
            mean.cloud = depth_to_points(
                temporal_mean([frames[i].depth for i in kept]), f.K, f.depth_scale,
                f.T_world_camera, params.depth_trunc + params.manual_offset,
                flying_jump_m=flying_jump(params), color=f.color,
                distortion_model=f.distortion_model, distortion=f.distortion)
            _crop(mean)
            points, colors = mean.cloud.points, mean.cloud.colors
        else:
            # frames from several poses: a cloud whose points were dropped is made again
            clouds = [frame_cloud(frames[i], params, timings)
                      if i in kept and not c.has_points else c for i, c in enumerate(clouds)]
            points, colors = merge_clouds(clouds, kept)
    # The frames of one capture share a pose: the viewpoint is the first kept frame's camera.
    T = frames[kept[0]].T_world_camera
    return Sample(points=points, colors=colors, viewpoint=T[:3, 3].copy(),
                  view_axis=T[:3, 2].copy(), sample_counts=counts, kept_samples=kept,
                  timings=timings)


def sample(frames: list[RgbdFrame], params: PipelineConfig) -> Sample:
    """Frames of one capture -> the merged cloud (steps 3 and 4 in one call)."""
    timings = Timings()
    clouds = [frame_cloud(f, params, timings) for f in frames]
    return merge_samples(frames, clouds, params, timings)
