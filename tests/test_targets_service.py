"""The targets service as a process on a real Zenoh bus: profiles in, targets out, errors."""

from __future__ import annotations

import threading

import msgpack
import numpy as np

from common import messages as m
from common.config import InspectionConfig
from services.evaluation.score import CameraModel
from services.targets.generate import TargetParams, plan_targets, stitch_targets
from services.targets.views import plan_views
from tests.conftest import start_service, stop_service, wait_until
from tests.test_targets import plane_profiles


def _profiles(request_id: str, pts, normals, ids, session_id="", iteration=0) -> m.Profiles:
    k = int(ids.max()) + 1
    return m.Profiles(request_id=request_id, mode="multiple-x", axes=["x"] * k,
                      slice_indices=list(range(k)), points=pts, normals=normals,
                      profile_ids=ids.astype(np.int32), viewpoint=np.array([0.3, 0, 0.8]),
                      session_id=session_id, iteration=iteration)


def test_service_publishes_stitches_and_reports(port, make_bus):
    proc = start_service("targets", port)
    try:
        bus = make_bus("test")
        got: list[m.InspectionTargets] = []
        errors: list[m.ErrorReport] = []
        lock = threading.Lock()

        def keep(store):
            def _h(msg):
                with lock:
                    store.append(msg)
            return _h

        bus.subscribe(bus.keys.targets, m.InspectionTargets, keep(got))
        bus.subscribe(bus.keys.error, m.ErrorReport, keep(errors))
        pub = bus.publisher(bus.keys.profiles, m.Profiles)
        assert not bus.wait_for_services(["targets"], timeout=20), stop_service(proc)

        pts, normals, ids = plane_profiles()
        pub.put(_profiles("r1", pts, normals, ids, session_id="s1", iteration=0))
        assert wait_until(lambda: len(got) == 1, 10), stop_service(proc)
        first = got[0]
        expected = plan_targets(pts, normals, ids, TargetParams())
        assert np.allclose(first.camera_poses, expected.camera_poses)
        assert np.allclose(first.tcp_poses, expected.tcp_poses)
        assert first.request_id == "r1" and first.session_id == "s1"
        assert first.parameters["z_offset"] == 0.25 and first.parameters["coord_skip"] == 2
        assert first.path_length_m == np.float64(expected.path_length_m)
        assert "targets" in first.timings_ms

        # auto mode: the next iteration moves on along the plane and is stitched on
        shifted = pts + np.array([0.1, 0.0, 0.0])
        pub.put(_profiles("r2", shifted, normals, ids, session_id="s1", iteration=1))
        assert wait_until(lambda: len(got) == 2, 10), stop_service(proc)
        second = got[1]
        joined = stitch_targets(expected, plan_targets(shifted, normals, ids, TargetParams()))
        assert second.iteration == 1 and len(second.camera_poses) == len(joined)
        assert np.allclose(second.camera_poses, joined.camera_poses)
        assert np.array_equal(second.camera_poses[:len(first.camera_poses)], first.camera_poses)
        # the same profiles again (asked for again after a lost answer): the same targets,
        # the path not stitched twice
        pub.put(_profiles("r2", shifted, normals, ids, session_id="s1", iteration=1))
        assert wait_until(lambda: len(got) == 3, 10), stop_service(proc)
        assert got[2].encode() == second.encode()
        got.pop()

        # zero-length normals and NaN on the wire are reported, the service keeps going
        bad = normals.copy()
        bad[5] = 0.0
        pub.put(_profiles("r3", pts, bad, ids))
        nan_normals = normals.copy()
        nan_normals[2, 0] = np.nan
        raw = msgpack.unpackb(_profiles("r4", pts, normals, ids).encode())
        raw["normals"]["data"] = nan_normals.astype("<f8").tobytes()
        pub.put_encoded(msgpack.packb(raw, use_bin_type=True))
        empty = np.zeros((0, 3))
        pub.put(m.Profiles(request_id="r5", mode="centre-x", axes=[], slice_indices=[],
                           points=empty, normals=empty, profile_ids=np.zeros(0, np.int32),
                           viewpoint=np.zeros(3)))
        assert wait_until(lambda: len(errors) >= 3, 10), stop_service(proc)
        by_id = {e.request_id: e for e in errors if e.service == "targets"}
        assert "zero length" in by_id["r3"].reason
        assert "empty" in by_id["r5"].reason
        assert any("NaN" in e.reason for e in errors if e.service == "targets")

        pub.put(_profiles("r6", pts, normals, ids))
        assert wait_until(lambda: any(t.request_id == "r6" for t in got), 10)

        # the profile request's overrides reach Algorithm 2 (and are reported as used)
        override = _profiles("r7", pts, normals, ids)
        override.parameters = {"z_offset": 0.3, "coord_skip": 0, "eps": 0.1}
        pub.put(override)
        assert wait_until(lambda: any(t.request_id == "r7" for t in got), 10)
        r7 = next(t for t in got if t.request_id == "r7")
        want = plan_targets(pts, normals, ids, TargetParams(z_offset=0.3, coord_skip=0))
        assert r7.parameters["z_offset"] == 0.3 and r7.parameters["coord_skip"] == 0
        assert np.allclose(r7.camera_poses, want.camera_poses)
        assert proc.poll() is None
    finally:
        log = stop_service(proc)
    assert "Traceback" not in log, log


def test_with_strategy_views_the_service_publishes_the_covering_views(port, make_bus):
    proc = start_service("targets", port, env={"SURFPATH__PIPELINE__STRATEGY": "views"})
    try:
        bus = make_bus("test")
        got: list[m.InspectionTargets] = []
        bus.subscribe(bus.keys.targets, m.InspectionTargets, got.append)
        pub = bus.publisher(bus.keys.profiles, m.Profiles)
        assert not bus.wait_for_services(["targets"], timeout=20), stop_service(proc)
        pts, normals, ids = plane_profiles()
        profiles = _profiles("v1", pts, normals, ids)
        pub.put(profiles)
        assert wait_until(lambda: len(got) == 1, 20), stop_service(proc)
        params = TargetParams(strategy="views")
        expected = plan_views(pts, normals, ids, params, CameraModel.default(),
                              InspectionConfig(), profiles.viewpoint)
        assert got[0].parameters["strategy"] == "views"
        assert np.allclose(got[0].camera_poses, expected.camera_poses)
        assert np.array_equal(got[0].profile_ids, expected.profile_ids)
        assert got[0].parameters["candidates"] == expected.counts["candidates"]
        assert 0 < len(expected) < len(plan_targets(pts, normals, ids, params)) / 4

        # the object's voxels sent with the profiles are what the views cover; a part
        # 25 cm beside the profiles, which no candidate inspects, asks for no view
        wide = _profiles("v2", pts, normals, ids)
        shift = np.array([0.0, 0.25, 0.0])
        wide.surface_points = np.vstack([pts, pts + shift])
        wide.surface_normals = np.vstack([normals, normals])
        pub.put(wide)
        assert wait_until(lambda: len(got) == 2, 20), stop_service(proc)
        surface = (wide.surface_points, wide.surface_normals)
        covering = plan_views(pts, normals, ids, params, CameraModel.default(),
                              InspectionConfig(), wide.viewpoint, surface=surface)
        assert np.allclose(got[1].camera_poses, covering.camera_poses)
        assert got[1].parameters["patches"] == 2 * len(pts)
        assert got[1].parameters["coverable_patches"] == len(pts)
    finally:
        log = stop_service(proc)
    assert "Traceback" not in log, log
