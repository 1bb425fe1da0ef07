"""The survey: views close to the object, fused into the first capture cube by cube
(services/profiler/survey.py), in plain functions and through the sampler and the
profiler on a real bus."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.config import NoiseConfig, load_config
from common.messages import CaptureRequest, Clusters, MessageError, PointCloud, ProfileRequest
from common.scene import load_scene
from services.evaluation.pipeline import Evaluator
from services.profiler.pipeline import process_cloud
from services.profiler.stages import line_of_sight
from services.profiler.survey import (
    REVISIT_DEG,
    REVISIT_M,
    SurveyCloud,
    clusters_on,
    fuse_survey,
    new_views,
)
from services.sampler.pipeline import sample
from tests.test_perception import Collector, _bus_overrides, start_services

SPACING = 0.01


def _plane(rng: np.random.Generator, n: int, x_max: float, noise_m: float) -> np.ndarray:
    xy = rng.uniform([-0.2, -0.2], [x_max, 0.2], (n, 2))
    return np.c_[xy, 0.1 + rng.normal(0.0, noise_m, n)]


def test_each_cube_comes_from_its_least_noisy_source():
    """A sheet seen at grazing incidence from afar (noisy) and by one view square to half
    of it from close by: that half comes from the view alone, the other half stays the
    capture's, and what the view saw away from the capture's surface is left out."""
    rng = np.random.default_rng(0)
    capture = SurveyCloud.of(_plane(rng, 60000, 0.2, 0.006), np.array([-0.9, 0.0, 0.35]),
                             np.array([0.9, 0.0, -0.25]), SPACING)
    seen = _plane(rng, 80000, 0.05, 0.0005)
    box = rng.uniform([-0.1, -0.05, 0.3], [-0.05, 0.0, 0.32], (2000, 3))  # not on the sheet
    view = SurveyCloud.of(np.vstack([seen, box]), np.array([-0.07, 0.0, 0.4]),
                          np.array([0.0, 0.0, -1.0]), SPACING)
    up = np.tile([0.0, 0.0, 1.0], (len(capture.points), 1))
    points, weights, origin = fuse_survey(capture, [view], capture.points, up, SPACING,
                                          NoiseConfig())
    from_view = origin == 0
    # the view's half is the view's, at its precision; nothing of the box
    assert np.abs(points[from_view, 2] - 0.1).max() < 0.003
    assert points[from_view, 0].max() < 0.07 and not (points[:, 2] > 0.2).any()
    # the capture's points there go, but for its outliers more than a cube off the sheet
    left = ~from_view & (points[:, 0] < 0.02)
    assert left.sum() < 0.02 * (capture.points[:, 0] < 0.02).sum()
    assert (np.abs(points[left, 2] - 0.1) > 0.015).all()
    # the rest stays the capture's: what its camera sees of it (its own line of sight)
    visible = capture.points[line_of_sight(capture.points, capture.viewpoint,
                                           capture.view_axis, SPACING)]
    assert (~from_view & (points[:, 0] > 0.1)).sum() == (visible[:, 0] > 0.1).sum() > 100
    # the view's counts are scaled to the capture's typical voxel
    assert np.median(weights[from_view]) == pytest.approx(np.median(capture.weights), rel=0.5)
    assert np.median(view.weights) > 2 * np.median(capture.weights)


def test_a_surface_on_a_cube_face_keeps_both_halves_of_its_noise():
    """A sheet lying on a face of the fusion's cubes (z = 0.12, cubes of two voxels) has
    its noise's two halves in the cubes above and below, with voxel means about 0.8 sigma
    off it; the capture's fitted surface lies just below the face. The view's voxels on
    both sides stay, so the fused sheet is not shifted by half its noise."""
    rng = np.random.default_rng(3)
    sigma = 0.0015

    def sheet(n: int, noise_m: float) -> np.ndarray:
        return np.c_[rng.uniform(-0.1, 0.1, (n, 2)), 0.12 + rng.normal(0.0, noise_m, n)]

    down = np.array([0.0, 0.0, -1.0])
    capture = SurveyCloud.of(sheet(20000, 0.004), np.array([0.0, 0.0, 0.7]), down, SPACING)
    surface = capture.points.astype(float)
    surface[:, 2] = 0.1195
    view = SurveyCloud.of(sheet(80000, sigma), np.array([0.0, 0.0, 0.42]), down, SPACING)
    up = np.tile([0.0, 0.0, 1.0], (len(surface), 1))
    points, _, origin = fuse_survey(capture, [view], surface, up, SPACING, NoiseConfig())
    seen = points[origin == 0, 2]
    assert len(seen) > 0.9 * len(view.points)
    assert (seen >= 0.12).mean() > 0.4
    assert abs(seen.mean() - 0.12) < 0.2 * sigma


def test_without_views_the_capture_is_the_fused_cloud():
    rng = np.random.default_rng(1)
    capture = SurveyCloud.of(_plane(rng, 20000, 0.2, 0.002), np.array([0.0, 0.0, 0.6]),
                             np.array([0.0, 0.0, -1.0]), SPACING)
    up = np.tile([0.0, 0.0, 1.0], (len(capture.points), 1))
    points, _, origin = fuse_survey(capture, [], capture.points, up, SPACING, NoiseConfig())
    assert (origin == -1).all() and len(points) > 0.95 * len(capture.points)
    # nothing to rank views on (no surface cleaned from the capture): the capture stands
    view = SurveyCloud.of(_plane(rng, 20000, 0.2, 0.0005), np.array([0.0, 0.0, 0.4]),
                          np.array([0.0, 0.0, -1.0]), SPACING)
    alone, _, origin = fuse_survey(capture, [view], np.zeros((0, 3)), np.zeros((0, 3)),
                                   SPACING, NoiseConfig())
    assert (origin == -1).all() and len(alone) == len(points)


def test_the_object_is_found_again_among_the_fused_clusters():
    rng = np.random.default_rng(2)
    first = rng.uniform(0.0, 0.1, (500, 3))
    points = np.vstack([first + rng.normal(0, 0.005, first.shape), first + [1.0, 0, 0]])
    labels = np.r_[np.full(500, 1), np.full(500, 0)]
    assert clusters_on(first, points, labels, 0.05) == [1]
    assert clusters_on(first[:0], points, labels, 0.05) == []


def test_a_later_survey_round_takes_only_views_not_taken_already():
    """A view near a taken one and looking the same way is not new; one as near but
    turned past REVISIT_DEG, or as aligned but further than REVISIT_M, is."""
    down = [0.0, 0.0, -1.0]
    visited = np.array([[0.4, 0.0, 0.5, *down]])
    turn = np.radians(REVISIT_DEG + 5)
    views = np.array([[0.4 + 0.5 * REVISIT_M, 0.0, 0.5, *down],
                      [0.4, 0.0, 0.5, np.sin(turn), 0.0, -np.cos(turn)],
                      [0.4 + 1.5 * REVISIT_M, 0.0, 0.5, *down]])
    assert new_views(views, visited).tolist() == [1, 2]
    assert new_views(views, np.zeros((0, 6))).tolist() == [0, 1, 2]


def test_a_fuse_request_names_its_captures():
    with pytest.raises(MessageError, match="fuse"):
        CaptureRequest(request_id="f", samples=1, role="fuse")
    with pytest.raises(MessageError, match="fuse"):
        CaptureRequest(request_id="f", samples=1, fuse=["a", "b"])
    with pytest.raises(MessageError, match="role"):
        CaptureRequest(request_id="f", samples=1, role="survey")
    with pytest.raises(MessageError, match="fuse_surface"):
        CaptureRequest(request_id="f", samples=1, fuse_surface="a-fused")
    with pytest.raises(MessageError, match="weights"):
        PointCloud(request_id="p", points=np.zeros((2, 3), np.float32),
                   weights=np.array([1.0, 0.0], np.float32), viewpoint=np.zeros(3))


def _sphere_error_deg(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    outward = points - np.array([0.39, 0.0, 0.17])
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", normals, outward), -1, 1)))


def test_a_survey_through_the_sampler_and_the_profiler(make_bus, router):
    """The session's survey on a real bus: a capture, views captured and kept as voxel
    means (not clustered), their fusion clustered under its own id, with normals closer
    to the sphere's than the capture's; a fusion naming a view the profiler does not
    hold is refused, naming it; a second round's fusion ranks the views on the first
    fused cloud's normals, which it must hold."""
    config = load_config(overrides=_bus_overrides(router), env={})
    evaluator = Evaluator(load_scene("sphere"), config, "multi-x", 1)
    start = [evaluator.camera.render(evaluator.q_start, seq=0, stamp=1000.0)]
    merged = sample(start, config.pipeline)
    first = process_cloud(merged.points, merged.viewpoint, merged.view_axis, config.pipeline)
    joints, _ = evaluator.survey_views(merged, first, list(first.selected))
    assert len(joints) >= 4
    frames = {"c1": start} | {f"c1-view-{i}": [evaluator.camera.render(q, seq=1,
                                                                      stamp=1001.0 + i)]
                              for i, q in enumerate(joints)}
    camera = make_bus("camera", config)

    def answer(request: CaptureRequest):  # the frames the arm at each view would see
        yield from frames[request.request_id][:request.samples]

    camera.queryable(camera.keys.camera_frames_query("d435"), CaptureRequest, answer)
    _, profiler = start_services(make_bus, config)
    held_when_published: list[bool] = []
    publish = profiler._clusters_pub.put

    def put(clusters: Clusters) -> None:  # a profile request sent on them finds them held
        held_when_published.append(clusters.request_id in profiler._entries)
        publish(clusters)

    profiler._clusters_pub.put = put
    session = make_bus("session", config)
    seen = Collector(session)
    capture = session.publisher(session.keys.capture, CaptureRequest)
    request = session.publisher(session.keys.profile_request, ProfileRequest)
    session.subscribe(session.keys.clusters, Clusters, lambda c: c.request_id == "c1-fused"
                      and request.put(ProfileRequest(request_id="c1-fused", mode="multi-x")))
    time.sleep(0.3)
    capture.put(CaptureRequest(request_id="c1", samples=1))
    clusters = seen.wait("clusters")[0]
    views = [f"c1-view-{i}" for i in range(len(joints))]
    for n, view in enumerate(views):  # one at a time, as the session's arm visits them
        capture.put(CaptureRequest(request_id=view, samples=1, role="view"))
        seen.wait("cloud", 2 + n)
    view_clouds = [c for c in seen.items["cloud"] if c.label == "survey_view"]
    assert {c.request_id for c in view_clouds} == set(views)
    assert all(c.weights is not None and len(c.points) < 20000 for c in view_clouds)
    capture.put(CaptureRequest(request_id="c1-fused", samples=1, role="fuse",
                               fuse=["c1", *views]))
    fused = seen.wait("clusters", 2)[1]
    assert fused.request_id == "c1-fused"
    assert {c.request_id for c in seen.items["clusters"]} == {"c1", "c1-fused"}
    assert held_when_published == [True, True]
    assert seen.wait("profiles")[0].request_id == "c1-fused"  # asked the moment they came
    assert any(c.label == "fused" and c.weights is not None for c in seen.items["cloud"])
    before = np.isin(clusters.labels, clusters.selected)
    after = np.isin(fused.labels, clusters_on(clusters.points[before], fused.points,
                                              fused.labels, config.pipeline.eps))
    error_before = _sphere_error_deg(clusters.points[before], clusters.normals[before])
    error_after = _sphere_error_deg(fused.points[after], fused.normals[after])
    assert np.median(error_after) < 0.6 * np.median(error_before)
    capture.put(CaptureRequest(request_id="c1-fused2", samples=1, role="fuse",
                               fuse=["c1", *views], fuse_surface="c1-fused"))
    again = seen.wait("clusters", 3)[2]
    # the same captures ranked on the fused cloud's normals, not the capture's: other
    # sources win some cubes
    assert again.request_id == "c1-fused2"
    assert len(again.points) != len(fused.points) or not np.allclose(again.points, fused.points)
    capture.put(CaptureRequest(request_id="c1-lost", samples=1, role="fuse",
                               fuse=["c1", "c1-view-99"]))
    error = seen.wait("error")[0]
    assert error.request_id == "c1-lost" and "c1-view-99" in error.reason
    capture.put(CaptureRequest(request_id="c1-unranked", samples=1, role="fuse",
                               fuse=["c1", *views], fuse_surface="c1-nowhere"))
    unranked = seen.wait("error", 2)[1]
    assert unranked.request_id == "c1-unranked" and "c1-nowhere" in unranked.reason
    # a fusion of more views than the profiler keeps is refused by size, naming it
    capture.put(CaptureRequest(request_id="c1-huge", samples=1, role="fuse",
                               fuse=["c1", *[f"v{i}" for i in range(600)]]))
    huge = seen.wait("error", 3)[2]
    assert huge.request_id == "c1-huge" and huge.refused == "too_large", huge
    assert "601 captures to fuse" in huge.reason


def test_a_survey_with_no_reachable_view_profiles_the_first_capture(stack_factory):
    """Views 1.5 m from the sphere are out of the arm's reach: the session reports the
    survey skipped, naming why, and plans from the first capture."""
    from services.session.client import run_session

    _, bus = stack_factory("sphere", {"SURFPATH__SURVEY__STANDOFF": "1.5"})
    final = run_session(bus, "inspect", {"yes": True, "mode": "multi-x", "execute": False},
                        timeout=120, echo=lambda s: None)
    assert final.state == "done", final.message
    summary = final.outcome["summary"]
    assert summary["survey_views"] > 0 and summary["survey_views_reachable"] == 0
    assert summary["survey_skipped"] == "no view captured"
    assert summary["targets"] > 0 and summary["reachable"] > 0


def test_survey_max_views_bounds_the_views_of_every_round(stack_factory):
    """`survey.max_views` counts the views of both rounds: with 3, the first round takes 3
    and the second, planned again on the fused cloud, none; the plan is cut from the
    first round's fused cloud."""
    from services.session.client import run_session

    _, bus = stack_factory("sphere", {"SURFPATH__SURVEY__MAX_VIEWS": "3"})
    lines: list[str] = []
    final = run_session(bus, "inspect", {"yes": True, "mode": "multi-x", "execute": False},
                        timeout=120, echo=lines.append)
    assert final.state == "done", final.message
    summary = final.outcome["summary"]
    assert summary["survey_views_captured"] == 3 and "survey_skipped" not in summary
    assert any("round 1: 3 of" in line for line in lines), lines
    assert any("round 2: 0 of" in line for line in lines), lines
    assert any("3 views fused" in line for line in lines), lines
    assert summary["targets"] > 0 and summary["reachable"] > 0


def test_a_fused_cloud_that_cannot_be_profiled_leaves_the_first_capture(make_bus, router):
    """Where the survey's fused cloud gives no profiles (here a profiler that refuses it),
    the session profiles the first capture instead, reports why, and completes: the
    survey only ever adds to what one capture gives. Every service runs in this process,
    on a real bus."""
    import threading

    from services.camera.service import _factory as camera_factory
    from services.motion.service import MotionService
    from services.profiler.profiles import ProfileError
    from services.session.controller import InspectionSession
    from services.session.requests import Inbox
    from services.targets.service import TargetsService

    config = load_config(overrides=[*_bus_overrides(router), 'camera.scene="sphere"',
                                    "motion.sim_speed=50", "shots.enabled=false",
                                    "session.step_timeout_s=20", "survey.passes=1"], env={})
    camera = camera_factory(make_bus("camera", config), config,
                            type("Args", (), {"scene": None, "backend": None, "bag": None}))
    motion = MotionService(make_bus("motion", config), config, scene="sphere")
    sampler, profiler = start_services(make_bus, config)
    targets = TargetsService(make_bus("targets", config), config)
    for service in (camera, motion, targets):
        service.start()
    profile = profiler.profiles
    refused: list[str] = []

    def profiles(request: ProfileRequest):
        if "-fused" in request.capture and request.capture == request.request_id:
            refused.append(request.request_id)
            raise ProfileError("no slice across x has two points")
        return profile(request)

    profiler.profiles = profiles
    try:
        bus = make_bus("session", config)
        bus.track_alive()
        inbox = Inbox(bus)
        inbox.expect("s1")
        session = InspectionSession(bus, config, inbox, "s1", lambda s: None,
                                    lambda *a: "yes", threading.Event())
        time.sleep(0.5)  # the session's bus sees the services
        summary = session.run({"yes": True, "mode": "multi-x", "execute": False,
                               "save": False})
        session.close()
    finally:
        for service in (camera, motion, targets, sampler, profiler):
            service.stop()
    assert refused == ["s1-0-fused"]  # the views were profiled; the fused cloud was not
    assert summary["survey_views_captured"] > 0
    assert summary["survey_skipped"].startswith("the survey's fused cloud gave no profiles "
                                                "(profiler: ")
    assert "no slice across x" in summary["survey_skipped"]
    assert summary["targets"] > 0 and summary["reachable"] > 0


def test_the_evaluation_profiles_the_first_capture_when_the_fused_cloud_fails(monkeypatch):
    """`surfpath eval` mirrors the session: a fused cloud that gives no profiles leaves
    the first capture's, and the run is scored on them."""
    import services.evaluation.pipeline as evaluation
    from services.profiler.profiles import ProfileError

    config = load_config(overrides=["survey.passes=1"], env={})
    evaluator = Evaluator(load_scene("sphere"), config, "multi-x", 1)
    first, fused = [], []
    survey, profile = evaluator.survey, evaluation.profile

    def surveyed(merged, clusters, stamp):
        out = survey(merged, clusters, stamp)
        first.append(clusters)
        fused.append(out[0])
        return out

    after: list[object] = []

    def profiled(clusters, *args, **kwargs):
        if fused and clusters is fused[0]:
            raise ProfileError("no slice across x has two points")
        if fused:
            after.append(clusters)
        return profile(clusters, *args, **kwargs)

    evaluator.survey = surveyed
    monkeypatch.setattr(evaluation, "profile", profiled)
    result = evaluator.run(0, 0)
    assert result.survey_views > 0 and result.targets > 0
    assert fused[0] is not first[0] and after == first  # the first capture's clusters
