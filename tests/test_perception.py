"""Perception on frames rendered by the simulated camera, and the two services on a real bus.

`tests/data/perception_default_320x240.mcap` is a recording of a live run (capture
request, the camera stream, profile requests and the profiles the live services
published), written in the recorder's layout. Rebuild it with
`.venv/bin/python tests/test_perception.py --write-recording` after a change that alters
the profiles on purpose.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from common.bus import Bus, run_router
from common.config import Config, load_config
from common.geometry import angle_between_deg
from common.keys import Keys
from common.messages import (
    CaptureRequest,
    Clusters,
    ErrorReport,
    PointCloud,
    ProfileRequest,
    Profiles,
    RgbdFrame,
)
from common.scene import load_scene
from services.profiler.pipeline import process_cloud, profile
from services.profiler.service import ProfilerService
from services.sampler.pipeline import sample
from services.sampler.service import SamplerService

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "tests" / "data" / "perception_default_320x240.mcap"
SMALL = ["camera.width=320", "camera.height=240"]
REQUEST_ID = "recorded-1"
RECORDED_MODES = ("centre-x", "multi-y")


@functools.cache
def camera(scene: str, overrides: tuple[str, ...] = ()):
    from services.camera.sim import SimulatedCamera

    config = load_config(overrides=list(overrides), env={})
    sc = load_scene(scene)
    return SimulatedCamera(sc, config.camera), sc, config


@functools.cache
def rendered(scene: str, n: int, overrides: tuple[str, ...] = ()) -> tuple[RgbdFrame, ...]:
    cam, sc, config = camera(scene, overrides)
    q = np.array(config.start_poses[sc.start_pose].joints)
    return tuple(cam.render(q, seq=i, stamp=1000.0 + i / 30) for i in range(n))


@functools.cache
def clusters_of(scene: str, n: int = 3):
    cfg = load_config(env={}).pipeline
    s = sample(list(rendered(scene, n)), cfg)
    return s, process_cloud(s.points, s.viewpoint, s.view_axis, cfg), cfg


def object_distance(scene: str, points: np.ndarray) -> np.ndarray:
    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(load_scene(scene).object_mesh()))
    return raycast.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


# -- rendered frames, pipeline functions ---------------------------------------------------


@pytest.mark.parametrize("scene, size_x, size_y", [
    ("default", 0.30, 0.40),  # NACA 2412, chord 0.30 along x, span 0.40 along y
    pytest.param("strobe_sheet", 0.20 * math.cos(math.radians(25)), 0.25,  # pitched 25 deg
                 marks=pytest.mark.xfail(strict=True, reason=(
                     "the D435 noise model (Ahn et al., correlated) under the strobe: the "
                     "sheet's cluster holds returns up to 3.6 cm off its surface"))),
])
def test_one_object_cluster_and_the_profiles_its_size_implies(scene, size_x, size_y):
    _, result, cfg = clusters_of(scene)
    assert len(result.summary.ids) == 1 and result.selected == [0]
    assert object_distance(scene, result.points[result.labels == 0]).max() < 0.01
    multi_x, _ = profile(result, "multi-x", [], cfg)
    multi_y, _ = profile(result, "multi-y", [], cfg)
    assert abs(len(multi_x) - size_x / cfg.spacing) <= 2.5
    assert abs(len(multi_y) - size_y / cfg.spacing) <= 2.5


def test_distractor_gives_separate_clusters_and_the_centred_one_is_chosen():
    _, result, cfg = clusters_of("distractor")
    s = result.summary
    assert len(s.ids) == 2
    aerofoil = int(np.argmin(np.linalg.norm(s.centroids[:, :2] - [0.38, 0.05], axis=1)))
    block = 1 - aerofoil
    assert np.linalg.norm(s.centroids[block, :2] - [0.38, -0.21]) < 0.03
    assert result.selected == [aerofoil]
    # the object's profiles stay on the object
    profiles, _ = profile(result, "multi-x", [], cfg)
    pts = np.concatenate([p.points for p in profiles])
    assert np.all(pts[:, 1] > -0.12)
    # an explicit choice overrides the centred one
    other, _ = profile(result, "centre-x", [block], cfg)
    assert np.linalg.norm(other[0].points.mean(axis=0)[:2] - [0.38, -0.21]) < 0.05


@pytest.mark.xfail(strict=True, reason=(
    "the D435 noise model: normals on the strobe-lit sheet (noise about 15 mm) scatter by "
    "a median 7.8 deg, p95 19 deg"))
def test_normals_on_the_inclined_sheet_match_its_true_normal_with_noise_on():
    frames = rendered("strobe_sheet", 3)
    sc = camera("strobe_sheet")[1]
    assert sc.noise.get("strobe") is True  # the thesis' strobe experiment, noise on
    _, result, _ = clusters_of("strobe_sheet")
    angle = math.radians(25)
    true_normal = np.array([-math.sin(angle), 0.0, math.cos(angle)])
    pts, normals = result.object_points(result.selected)
    # away from the sheet's border, where a neighbourhood is cut by the edge
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    inner = np.all((pts[:, :2] > lo[:2] + 0.03) & (pts[:, :2] < hi[:2] - 0.03), axis=1)
    err = angle_between_deg(normals[inner], true_normal)
    assert inner.sum() > 300 and frames[0].depth.any()
    # 30-neighbour PCA on points with ~2 mm strobe-lit noise scatters by ~0.7 deg (1 sigma):
    # 95 % of the normals are within 2 deg; the worst of a thousand is a 3-sigma event.
    summary = f"median {np.median(err):.2f}, p95 {np.percentile(err, 95):.2f}, max {err.max():.2f}"
    assert np.percentile(err, 95) < 2.0 and err.max() < 3.0, summary


def test_every_mode_on_the_rendered_aerofoil():
    _, result, cfg = clusters_of("default")
    pts, _ = result.object_points(result.selected)
    n_x = len(np.unique(np.floor(pts[:, 0] / cfg.spacing)))
    n_y = len(np.unique(np.floor(pts[:, 1] / cfg.spacing)))
    got = {mode: profile(result, mode, [], cfg)[0] for mode in
           ("centre-x", "centre-y", "multi-x", "multi-y", "specific-x:3,7", "specific-y:3", "auto")}
    assert got["centre-x"][0].axis == "x" and abs(got["centre-x"][0].slice_index - n_x / 2) <= 1
    assert got["centre-y"][0].axis == "y" and abs(got["centre-y"][0].slice_index - n_y / 2) <= 1
    # every slab but those on the silhouette (a span tip, the leading or trailing edge)
    assert n_x - 3 <= len(got["multi-x"]) <= n_x and n_y - 3 <= len(got["multi-y"]) <= n_y
    assert [(p.axis, p.slice_index) for p in got["specific-x:3,7"]] == [("x", 3), ("x", 7)]
    assert [(p.axis, p.slice_index) for p in got["specific-y:3"]] == [("y", 3)]
    # the aerofoil's curvature is along its chord (x): auto slices across y
    assert [p.axis for p in got["auto"]] == ["y"]
    for mode, profiles in got.items():
        steps = []
        for p in profiles:
            k = 0 if p.axis == "x" else 1
            # flattened in its slab; a point where the surface turns towards the slicing
            # axis moves along the surface and may stop short of the mid-plane
            assert np.ptp(p.points[:, k]) < 1e-3, mode
            step = np.linalg.norm(np.diff(p.points, axis=0), axis=1)
            steps.append(step)
            # gaps only where points on a rim (the cloud's holes at the leading edge)
            # were left out
            assert step.max() < 0.1, mode
            assert len(p.points) >= 2, mode
            assert np.allclose(np.linalg.norm(p.normals, axis=1), 1.0)
            assert object_distance("default", p.points).max() < 0.012, mode
        # resampled every spacing (a short slab at the trailing edge may be mostly gaps)
        assert np.median(np.concatenate(steps)) < 1.5 * cfg.spacing, mode
    # a centre-y profile runs along the chord: over the aerofoil's top, front to back
    chord = got["centre-y"][0].points
    assert np.all(np.diff(chord[:, 0]) > 0) and np.ptp(chord[:, 0]) > 0.25


# -- the services on a real bus ------------------------------------------------------------


class Collector:
    def __init__(self, bus: Bus):
        self.items: dict[str, list] = {"cloud": [], "clusters": [], "profiles": [], "error": []}
        k = bus.keys
        for name, key, cls in (("cloud", k.cloud, PointCloud), ("clusters", k.clusters, Clusters),
                               ("profiles", k.profiles, Profiles), ("error", k.error, ErrorReport)):
            bus.subscribe(key, cls, self.items[name].append)

    def wait(self, name: str, count: int = 1, timeout: float = 20.0) -> list:
        deadline = time.monotonic() + timeout
        while len(self.items[name]) < count and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(self.items[name]) >= count, f"{name}: {self.items}"
        return self.items[name]


def serve_camera(bus: Bus, frames: list[RgbdFrame]) -> None:
    """A camera on the bus: answers frame queries with rendered frames and streams them too,
    as the camera service does."""
    stream = bus.publisher(bus.keys.camera_frame("d435"), RgbdFrame, stream=False)

    def answer(request: CaptureRequest):
        for frame in frames[:request.samples]:
            stream.put(frame)
            yield frame

    bus.queryable(bus.keys.camera_frames_query("d435"), CaptureRequest, answer)


def start_services(make_bus, config: Config) -> tuple[SamplerService, ProfilerService]:
    sampler = SamplerService(make_bus("sampler", config), config)
    profiler = ProfilerService(make_bus("profiler", config), config)
    sampler.start()
    profiler.start()
    return sampler, profiler


def test_capture_to_profiles_over_the_bus_with_debug_stages(make_bus, router):
    config = load_config(overrides=[*_bus_overrides(router), "pipeline.debug=true"], env={})
    frames = list(rendered("default", 3))
    serve_camera(make_bus("camera", config), frames)
    sampler, _ = start_services(make_bus, config)
    session = make_bus("session", config)
    seen = Collector(session)
    debug: list[PointCloud] = []
    session.subscribe(session.keys.debug("*"), PointCloud, debug.append)
    capture = session.publisher(session.keys.capture, CaptureRequest)
    request = session.publisher(session.keys.profile_request, ProfileRequest)
    time.sleep(0.3)
    capture.put(CaptureRequest(request_id="c1", samples=3, session_id="s1", iteration=2))
    cloud = seen.wait("cloud")[0]
    direct = sample(frames, config.pipeline)
    assert np.array_equal(cloud.points, direct.points)
    assert cloud.label == "merged" and cloud.sample_counts == direct.sample_counts
    assert cloud.kept_samples == direct.kept_samples and cloud.session_id == "s1"
    assert cloud.viewpoint == pytest.approx(frames[0].T_world_camera[:3, 3])
    stages = {"depth_to_points", "crop", "select", "merge", "after_last_frame"}
    assert stages <= set(cloud.timings_ms)
    # Asked for again (its cloud lost to a router restart): the same cloud, no new capture.
    capture.put(CaptureRequest(request_id="c1", samples=3, session_id="s1", iteration=2))
    again = seen.wait("cloud", 2)[1]
    assert np.array_equal(again.points, cloud.points) and sampler.captures == 1
    clusters = seen.wait("clusters")[0]
    assert clusters.selected == [0] and len(clusters.ids) == 1 and clusters.iteration == 2
    request.put(ProfileRequest(request_id="c1", mode="multi-x", session_id="s1", iteration=2))
    request.put(ProfileRequest(request_id="c1", mode="centre-y",
                               parameters={"spacing": 0.02}))
    # a request with an id of its own about capture c1 (the survey's views) answers under it
    request.put(ProfileRequest(request_id="c1-views", capture_id="c1", mode="multi-x"))
    first, second, third = seen.wait("profiles", 3)
    assert third.request_id == "c1-views" and np.array_equal(third.points, first.points)
    assert first.mode == "multi-x" and first.session_id == "s1" and first.iteration == 2
    # the object's voxels the profiles came from travel with them (the views strategy's
    # patches): the selected cluster's
    on_object = np.isin(clusters.labels, clusters.selected)
    assert np.allclose(first.surface_points, clusters.points[on_object])
    assert np.allclose(first.surface_normals, clusters.normals[on_object])
    assert len(first.axes) == len(set(first.profile_ids.tolist())) >= 28
    assert second.axes == ["y"] and np.median(
        np.linalg.norm(np.diff(second.points, axis=0), axis=1)) == pytest.approx(0.02, rel=0.1)
    stages = {c.label for c in debug}
    assert {"cropped_0", "voxel_downsample", "line_of_sight", "normals", "clusters",
            "object", "profiles"} <= stages
    assert not seen.items["error"]


def test_without_a_camera_query_the_capture_takes_the_next_frames_on_the_stream(
        make_bus, router):
    """A replay feeds the camera stream only: the sampler's query finds no camera and the
    capture takes the frames published after it began, and only those it needs."""
    config = load_config(overrides=_bus_overrides(router), env={})
    frames = list(rendered("default", 5))
    sampler, _ = start_services(make_bus, config)
    player = make_bus("replay", config)
    seen = Collector(player)
    stream = player.publisher(player.keys.camera_frame("d435"), RgbdFrame, stream=False)
    capture = player.publisher(player.keys.capture, CaptureRequest)
    time.sleep(0.3)
    stream.put(frames[0])  # before the capture: not one of its frames
    time.sleep(0.2)
    capture.put(CaptureRequest(request_id="c1", samples=3))
    time.sleep(0.5)  # the query has found no camera by now
    for frame in frames[1:]:
        stream.put(frame)
        time.sleep(0.05)
    cloud = seen.wait("cloud")[0]
    assert np.array_equal(cloud.points, sample(frames[1:4], config.pipeline).points)
    assert not sampler._stream and sampler._wanted is None  # nothing held after it
    assert not seen.items["error"]


def test_degenerate_input_is_reported_never_a_crash(make_bus, router):
    config = load_config(overrides=_bus_overrides(router), env={})
    blank = rendered("default", 1)[0]
    far = dataclasses.replace(blank, depth=np.zeros_like(blank.depth))  # no returns at all
    serve_camera(make_bus("camera", config), [far])
    start_services(make_bus, config)
    session = make_bus("session", config)
    seen = Collector(session)
    capture = session.publisher(session.keys.capture, CaptureRequest)
    request = session.publisher(session.keys.profile_request, ProfileRequest)
    cloud_pub = session.publisher(session.keys.cloud, PointCloud)
    time.sleep(0.3)
    capture.put(CaptureRequest(request_id="blank", samples=1))
    view = np.array([0.4, 0.0, 0.6])
    specks = np.array([[0.4, 0.0, 0.1], [0.5, 0.2, 0.1], [0.3, -0.2, 0.1]], np.float32)
    cloud_pub.put(PointCloud(request_id="sparse", points=specks, viewpoint=view))
    cloud_pub.put(PointCloud(request_id="good", points=clusters_of("default")[0].points,
                             viewpoint=view,
                             view_axis=np.array([0, 0, -1.0])))
    seen.wait("clusters")
    request.put(ProfileRequest(request_id="good", mode="centre-x", cluster_ids=[4]))
    request.put(ProfileRequest(request_id="good", mode="diagonal"))
    request.put(ProfileRequest(request_id="good", mode="centre-x", parameters={"spacing": -1}))
    request.put(ProfileRequest(request_id="good", mode="centre-x",
                               parameters={"cluster_trim": 0.9}))
    request.put(ProfileRequest(request_id="good", mode="specific-x:999"))
    request.put(ProfileRequest(request_id="sparse", mode="centre-x"))
    errors = seen.wait("error", 8)
    reasons = {e.request_id + ": " + e.reason for e in errors}
    text = "\n".join(sorted(reasons))
    for want in ("blank: no valid depth", "sparse: no cluster", "cluster ids [4] do not exist",
                 "is not one of", "spacing", "at least 2", "do not exist (the object has",
                 "sparse: no clusters for capture"):
        assert want in text, text
    # A failed capture is not remembered: asked for again, it is tried (and reported) again.
    capture.put(CaptureRequest(request_id="blank", samples=1))
    assert sum("blank: no valid depth" in f"{e.request_id}: {e.reason}"
               for e in seen.wait("error", 9)) == 2
    # still serving
    request.put(ProfileRequest(request_id="good", mode="centre-x"))
    assert seen.wait("profiles")[0].request_id == "good"


def test_replaying_the_recording_gives_the_live_profiles(make_bus, router):
    from services.recorder.replay import RecordingReader, decode_recorded, replay

    assert RECORDING.is_file() and RECORDING.stat().st_size < 1_500_000
    recorded = {}
    for msg in RecordingReader(RECORDING):
        if msg.key.endswith("/profiler/profiles"):
            p = decode_recorded(msg)
            recorded[p.mode] = p
    assert set(recorded) == set(RECORDED_MODES)
    config = load_config(overrides=[*_bus_overrides(router), *SMALL], env={})
    start_services(make_bus, config)
    player = make_bus("replay", config)
    seen = Collector(player)
    time.sleep(0.3)
    k = player.keys
    stats = replay(player, RECORDING, topics=[k.capture, k.camera_frame("*"), k.profile_request])
    assert stats.messages >= 6 and not stats.truncated
    replayed = {p.mode: p for p in seen.wait("profiles", len(RECORDED_MODES))}
    for mode in RECORDED_MODES:
        live, again = recorded[mode], replayed[mode]
        assert again.request_id == REQUEST_ID and again.axes == live.axes
        assert again.slice_indices == live.slice_indices
        assert np.allclose(again.points, live.points, atol=1e-9)
        assert np.allclose(again.normals, live.normals, atol=1e-9), (
            np.abs(again.normals - live.normals).max())
    assert not seen.items["error"]


def _bus_overrides(config: Config) -> list[str]:
    endpoint = f'["{config.bus.connect[0]}"]'
    # a short frame query: these tests' camera answers at once or not at all
    return [f"bus.router_listen={endpoint}", f"bus.connect={endpoint}",
            "sampler.frame_query_timeout_s=0.5"]


# -- writing the recording -----------------------------------------------------------------


def write_recording(path: Path = RECORDING) -> None:
    """A live run on a private router, recorded in the recorder's layout."""
    import socket

    from services.recorder.writer import McapRecorder

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f'["tcp/127.0.0.1:{port}"]'
    config = load_config(overrides=[f"bus.router_listen={endpoint}", f"bus.connect={endpoint}",
                                    *SMALL], env={})
    stop = threading.Event()
    threading.Thread(target=run_router, args=(config, stop), daemon=True).start()
    time.sleep(0.3)
    buses: list[Bus] = []

    def make_bus(name: str, cfg: Config) -> Bus:
        buses.append(Bus(cfg, name))
        return buses[-1]

    tmp = path.parent / "recording.tmp"
    recorder = McapRecorder(tmp, Keys(config.bus.prefix), chunk_size=1 << 16)
    rec_bus = make_bus("recorder", config)
    skip = (config.bus.prefix + "/sampler/cloud", config.bus.prefix + "/profiler/clusters")
    rec_bus.subscribe_raw(rec_bus.keys.everything,
                          lambda item: item[0] in skip or recorder.write(item[0], item[1]))
    serve_camera(make_bus("camera", config), list(rendered("default", 3, tuple(SMALL))))
    start_services(make_bus, config)
    session = make_bus("session", config)
    seen = Collector(session)
    time.sleep(0.5)
    session.publisher(session.keys.capture, CaptureRequest).put(
        CaptureRequest(request_id=REQUEST_ID, samples=3))
    seen.wait("clusters")
    request = session.publisher(session.keys.profile_request, ProfileRequest)
    for mode in RECORDED_MODES:
        request.put(ProfileRequest(request_id=REQUEST_ID, mode=mode))
    seen.wait("profiles", len(RECORDED_MODES))
    time.sleep(0.5)
    recorder.close()
    for bus in buses:
        bus.close()
    stop.set()
    written = recorder.stats.files[0]
    written.replace(path)
    tmp.rmdir()
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB, {recorder.stats.messages} messages)")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write-recording"]:
        raise SystemExit("usage: python tests/test_perception.py --write-recording")
    write_recording()


def test_the_services_run_as_processes(make_bus, router, port):
    from conftest import start_service, stop_service

    procs = [start_service("sampler", port), start_service("profiler", port)]
    try:
        session = make_bus("session")
        assert not session.wait_for_services(["sampler", "profiler"], timeout=30)
        seen = Collector(session)
        frames = list(rendered("default", 1))
        serve_camera(make_bus("camera"), frames)
        time.sleep(0.3)
        session.publisher(session.keys.capture, CaptureRequest).put(
            CaptureRequest(request_id="p1", samples=1))
        # as the session does: the profile request once the clusters are there (sent at
        # once, it can reach the profiler before the capture request and is then answered
        # "no capture of that id", the profiler's contract for an unknown capture)
        seen.wait("clusters", timeout=30)
        session.publisher(session.keys.profile_request, ProfileRequest).put(
            ProfileRequest(request_id="p1", mode="auto"))
        got = seen.wait("profiles", timeout=30)[0]
        assert got.request_id == "p1" and got.axes == ["y"] and len(got.points) > 20
    finally:
        logs = [stop_service(p) for p in procs]
    assert "ready" in logs[0] and "ready" in logs[1]
