"""Sampler stages on hand-made depth images: back-projection, crops, the count vote, merge."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import PipelineConfig
from common.messages import RgbdFrame
from common.pipeline import PerceptionError
from services.sampler.pipeline import sample
from services.sampler.stages import (
    crop_mask,
    depth_to_points,
    flying_pixel_mask,
    select_by_count_histogram,
    temporal_mean,
)

H, W, F = 48, 64, 50.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])


def looking_down(height: float, x: float = 0.4) -> np.ndarray:
    """Camera above (x, 0, height) looking down -z: image x along world -y, image y along -x."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [x, 0.0, height]
    return T


def frame(depth_mm: np.ndarray, T: np.ndarray, seq: int = 0) -> RgbdFrame:
    return RgbdFrame(camera_id="d435", seq=seq, width=W, height=H, K=K,
                     depth=depth_mm.astype(np.uint16), depth_scale=0.001,
                     color=np.full((H, W, 3), 128, np.uint8), T_world_camera=T)


def test_back_projection_puts_a_plane_where_it_is():
    T = looking_down(0.6)
    depth = np.full((H, W), 450, np.uint16)  # a plane 0.45 m below the camera: z = 0.15
    depth[0, 0] = 0  # no return
    cloud = depth_to_points(depth, K, 0.001, T, depth_trunc=1.0)
    assert len(cloud.points) == H * W - 1 and cloud.valid_pixels == H * W - 1
    assert np.allclose(cloud.points[:, 2], 0.15, atol=1e-6)
    # the pixel right of the principal point by F pixels is 0.45 m to the camera's x = world -y
    u, v = int(K[0, 2] + 0.5), int(K[1, 2] + 0.5)
    row = np.flatnonzero(np.arange(H * W) != 0)  # indices of valid pixels in raster order
    idx = np.searchsorted(row, v * W + u)
    expected_y = -(u - K[0, 2]) * 0.45 / F
    expected_x = 0.4 - (v - K[1, 2]) * 0.45 / F
    assert cloud.points[idx] == pytest.approx([expected_x, expected_y, 0.15], abs=1e-6)


def test_depth_truncation_and_no_valid_depth():
    T = looking_down(0.6)
    depth = np.full((H, W), 1500, np.uint16)
    assert len(depth_to_points(depth, K, 0.001, T, depth_trunc=1.0).points) == 0
    with pytest.raises(PerceptionError, match="no valid depth"):
        sample([frame(depth, T)], PipelineConfig())
    with pytest.raises(ValueError, match="2-D"):
        depth_to_points(depth[None], K, 0.001, T, 1.0)


def test_flying_pixels_at_a_step_are_masked_on_the_far_side_only():
    z = np.full((H, W), 0.6, np.float32)
    z[:, W // 2:] = 0.45  # an object edge: 15 cm step
    mask = flying_pixel_mask(z, jump_m=0.03)
    assert mask[:, W // 2 - 2:W // 2].all() and not mask[:, W // 2:].any()
    assert mask.sum() == 2 * H  # two columns: the far pixels next to the edge
    z[5, 5] = 0.0  # a hole is no discontinuity
    assert not flying_pixel_mask(z, 0.03)[5, 4:7].any()


def test_mixed_pixels_between_the_sides_of_a_step_are_masked():
    z = np.full((H, W), 0.6, np.float32)
    z[:, W // 2:] = 0.45
    edge = W // 2 - 1
    z[:, edge] = 0.47  # mixed, 2 cm behind the near side: no 3 cm jump to either side
    z[: H // 2, edge + 1] = 0.0  # and beside a hole in the upper half
    mask = flying_pixel_mask(z, jump_m=0.03)
    assert mask[:, edge].all() and not mask[H // 2:, edge + 1:].any()
    # a slope of 5 mm per pixel (80 deg incidence at 0.5 m) is a surface, not an edge
    slope = np.tile(0.4 + 0.005 * np.arange(W, dtype=np.float32), (H, 1))
    assert not flying_pixel_mask(slope, 0.03).any()


def test_crop_trims_the_ground_and_the_robot_shadow_edge():
    y = np.linspace(-0.5, 0.5, 101)
    pts = np.stack([np.zeros_like(y), y, np.full_like(y, 0.2)], axis=1)
    pts[:10, 2] = 0.01  # ground points
    keep = crop_mask(pts, trim_base=0.05, offset_y=0.13, offset_z=0.0)
    assert not keep[:10].any()
    assert pts[keep, 1].max() <= 0.5 - 0.13 + 1e-9 and pts[keep, 1].max() > 0.5 - 0.14
    keep_z = crop_mask(pts, trim_base=0.0, offset_y=0.0, offset_z=0.1)
    assert (pts[keep_z, 2] <= 0.1 + 1e-9).all()


def test_everything_cropped_away_is_an_error():
    depth = np.full((H, W), 590, np.uint16)  # the ground only: z = 0.01, under trim_base
    with pytest.raises(PerceptionError, match="cropped away"):  # the original's height trim
        sample([frame(depth, looking_down(0.6))], PipelineConfig(ground_removal="height"))


def test_count_vote_keeps_the_majority_bin():
    assert select_by_count_histogram([715]) == [0]
    assert select_by_count_histogram([100, 101, 50, 99, 102]) == [0, 1, 3, 4]
    # s = 5 -> 2 bins; strobe-hit frames with fewer points are the majority here
    assert select_by_count_histogram([674, 674, 519, 521, 519]) == [2, 3, 4]
    # s = 10 -> 4 bins
    counts = [800, 805, 790, 810, 400, 420, 795, 600, 798, 802]
    assert select_by_count_histogram(counts) == [0, 1, 2, 3, 6, 8, 9]
    with pytest.raises(ValueError):
        select_by_count_histogram([])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 100_000), min_size=1, max_size=30))
def test_count_vote_is_a_nonempty_majority(counts):
    kept = select_by_count_histogram(counts)
    bins = math.ceil(len(counts) / 3)
    assert kept and len(kept) >= math.ceil(len(counts) / bins)  # pigeonhole
    hist, _ = np.histogram(counts, bins=bins)
    assert len(kept) == hist.max()


def test_merge_keeps_only_the_voted_samples():
    T = looking_down(0.6)
    full = np.full((H, W), 450, np.uint16)
    holey = full.copy()
    holey[: H // 2] = 0  # a bad frame: half of it lost
    # s = 4 -> 2 bins (s = 3 would be one bin: everything kept, as in the thesis)
    frames = [frame(full, T, 0), frame(holey, T, 1), frame(full, T, 2), frame(full, T, 3)]
    s = sample(frames, PipelineConfig(offset_y=0.0))
    assert s.sample_counts[1] < s.sample_counts[0] == s.sample_counts[2]
    assert s.kept_samples == [0, 2, 3]
    # one pose: the kept frames' depths averaged per pixel, one frame's worth of points
    assert len(s.points) == s.sample_counts[0]
    assert s.viewpoint == pytest.approx([0.4, 0.0, 0.6])
    assert s.view_axis == pytest.approx([0, 0, -1])


def test_frames_of_one_pose_are_averaged_per_pixel_and_frames_of_two_concatenated():
    """The frames of a capture share a pose and have independent noise along each ray:
    their per-pixel mean has a sqrt(s) smaller spread than any one frame's points (which
    concatenating would keep). A pixel with a return in fewer than half of the frames is
    left out. Frames from two poses are concatenated."""
    rng = np.random.default_rng(2)
    T = looking_down(0.6)
    depths = [np.round(450 + rng.normal(0, 4.0, (H, W))).astype(np.uint16) for _ in range(8)]
    cfg = PipelineConfig(offset_y=0.0)
    merged = sample([frame(d, T, i) for i, d in enumerate(depths)], cfg)
    single = sample([frame(depths[7], T, 0)], cfg)
    assert len(merged.kept_samples) >= 6  # the vote's majority bin
    z_merged, z_single = np.std(merged.points[:, 2]), np.std(single.points[:, 2])
    assert z_merged < 0.5 * z_single  # sqrt(8) = 2.8 in theory
    assert len(merged.points) <= H * W  # one frame's worth, not the kept frames' sum
    holes = [d.copy() for d in depths[:4]]
    for d in holes[:3]:
        d[:4] = 0  # the first rows return in 1 of these 4 frames only: left out
    holes[3][4:6] = 0  # these in 3 of 4: the mean of those 3
    mean = temporal_mean(holes)
    assert not mean[:4].any()
    assert mean[4:6] == pytest.approx(np.mean([d[4:6] for d in holes[:3]], axis=0))
    moved = looking_down(0.6)
    moved[0, 3] += 0.05
    two = sample([frame(depths[6], T, 0), frame(depths[7], moved, 1)], cfg)
    assert len(two.points) == sum(two.sample_counts) > H * W


def test_a_cloud_kept_only_as_counts_is_made_again_when_the_poses_differ():
    from common.pipeline import Timings
    from services.sampler.pipeline import frame_cloud, merge_samples

    params = PipelineConfig()
    depth = np.full((H, W), 500, np.uint16)
    frames = [frame(depth, looking_down(0.5), 0), frame(depth, looking_down(0.5, x=0.45), 1)]
    full = [frame_cloud(f, params, Timings()) for f in frames]
    whole = merge_samples(frames, full, params, Timings())
    counted = merge_samples(frames, [full[0].counted_only(), full[1]], params, Timings())
    assert full[0].counted_only().count == len(full[0].points) > 0
    assert whole.sample_counts == counted.sample_counts
    np.testing.assert_array_equal(whole.points, counted.points)
    assert len(whole.points) == sum(len(c.points) for c in full)  # concatenated, two poses
