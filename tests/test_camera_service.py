"""The camera service on a real bus: stream, info, capture query, joint-state pose, errors;
and the RealSense backend's failure paths."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from common.bus import BusError
from common.config import Config
from common.messages import CameraInfo, CaptureRequest, ErrorReport, JointState, RgbdFrame
from common.robot import ARM_JOINTS, CAMERA_FRAME, PandaModel
from tests.conftest import ROOT, bus_env, start_service, stop_service, wait_until

# Runs a module as `python -m` does, with pyrealsense2 hidden as if it were not installed
# (the test extra installs it, for the recording tests).
WITHOUT_RS = ("import runpy, sys; sys.modules['pyrealsense2'] = None; "
              "sys.argv[0] = 'services.camera'; "
              "runpy.run_module('services.camera', run_name='__main__', alter_sys=True)")


def test_camera_service_streams_follows_joints_and_answers_captures(make_bus, port):
    proc = start_service("camera", port, "--scene", "default")
    try:
        bus = make_bus("tester")
        keys = bus.keys
        frames: list[RgbdFrame] = []
        infos: list[CameraInfo] = []
        errors: list[ErrorReport] = []
        slow_seen: list[int] = []

        def slow(msg: RgbdFrame) -> None:  # a subscriber far slower than the stream
            slow_seen.append(msg.seq)
            time.sleep(0.5)

        bus.subscribe(keys.camera_frame("d435"), RgbdFrame, frames.append, stream=True,
                      queue_size=64)
        bus.subscribe(keys.camera_frame("d435"), RgbdFrame, slow, stream=True, queue_size=1)
        bus.subscribe(keys.camera_info("d435"), CameraInfo, infos.append)
        bus.subscribe(keys.error, ErrorReport, errors.append)
        assert wait_until(lambda: len(frames) >= 10 and infos, timeout=60), stop_service(proc)
        config = Config()
        model = PandaModel()
        start_T = model.fk(np.array(config.start_poses["down_med"].joints), CAMERA_FRAME)
        np.testing.assert_allclose(frames[0].T_world_camera, start_T, atol=1e-6)
        assert infos[0].width == 640 and infos[0].depth_scale == 0.001

        # the stream keeps its rate while a subscriber handles one frame per 0.5 s
        n0, s0, t0 = len(frames), len(slow_seen), time.monotonic()
        time.sleep(2.0)
        rate = (len(frames) - n0) / (time.monotonic() - t0)
        assert rate > 8.0, rate  # 30 fps wanted; the shared 2-core machine is slower
        assert len(slow_seen) - s0 <= 6

        # a capture: consecutive fresh frames 1/fps apart
        request = CaptureRequest(request_id="cap-1", samples=4)
        sent = time.time()
        got = bus.query(keys.camera_frames_query("d435"), request, RgbdFrame, timeout=20)
        assert [f.seq for f in got] == list(range(got[0].seq, got[0].seq + 4))
        np.testing.assert_allclose(np.diff([f.stamp for f in got]), 1 / 30.0, atol=1e-6)
        assert got[0].stamp > sent - 0.5

        # ... each answered as soon as it is rendered, not all after the last
        arrived = []
        for reply in bus.session.get(keys.camera_frames_query("d435"),
                                     payload=CaptureRequest(request_id="cap-2",
                                                            samples=6).encode(), timeout=20,
                                     consolidation=zenoh.ConsolidationMode.NONE):
            arrived.append(time.monotonic())
            assert reply.ok is not None
        assert len(arrived) == 6
        assert arrived[-1] - arrived[0] > 3 / 30.0, np.diff(arrived)

        # the camera pose follows a published joint state
        q = np.array(config.start_poses["down_high"].joints)
        pub = bus.publisher(keys.joint_state, JointState)
        pub.put(JointState(seq=1, names=list(ARM_JOINTS), position=q, velocity=np.zeros(7)))
        want = model.fk(q, CAMERA_FRAME)
        assert wait_until(lambda: np.allclose(frames[-1].T_world_camera, want, atol=1e-6),
                          timeout=10)

        # a joint state without the arm's joints is reported, and the stream goes on
        pub.put(JointState(seq=2, names=["a"], position=np.zeros(1), velocity=np.zeros(1)))
        assert wait_until(lambda: any("lacks panda_joint1" in e.reason for e in errors), 10)
        n1 = len(frames)
        assert wait_until(lambda: len(frames) > n1 + 5, timeout=10)
        assert np.allclose(frames[-1].T_world_camera, want, atol=1e-6)

        # a capture asked for right after the arm moved has only frames rendered since:
        # none posed where the arm was
        for name in ("front_med", "down_med", "front_low"):
            q = np.array(config.start_poses[name].joints)
            pub.put(JointState(seq=3, names=list(ARM_JOINTS), position=q, velocity=np.zeros(7)))
            got = bus.query(keys.camera_frames_query("d435"),
                            CaptureRequest(request_id=f"cap-{name}", samples=1), RgbdFrame,
                            timeout=20)
            np.testing.assert_allclose(got[0].T_world_camera, model.fk(q, CAMERA_FRAME),
                                       atol=1e-6, err_msg=name)

        # too many samples is refused with a reason
        with pytest.raises(BusError, match="samples"):
            bus.query(keys.camera_frames_query("d435"),
                      CaptureRequest(request_id="cap-2", samples=1000), RgbdFrame, timeout=10)
    finally:
        out = stop_service(proc)
    assert proc.returncode == 0, out


def test_camera_service_refuses_a_bad_scene(port, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("objects:\n- primitive: teapot\n")
    proc = subprocess.run([sys.executable, "-m", "services.camera", "--scene", str(bad)],
                          cwd=ROOT, env=bus_env(port), capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert "unknown primitive 'teapot'" in proc.stdout + proc.stderr


def test_realsense_without_pyrealsense2_fails_clearly(port, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # `import` raises ImportError
    from services.camera.cli import main
    from services.camera.realsense import RealSenseCamera, RealSenseError, list_devices

    with pytest.raises(RealSenseError, match="pip install 'surfpath\\[realsense\\]'"):
        list_devices()
    with pytest.raises(RealSenseError, match="pyrealsense2"):
        RealSenseCamera(Config().camera)
    assert main(["list"]) == 1
    proc = subprocess.run([sys.executable, "-c", WITHOUT_RS, "--backend", "realsense"],
                          cwd=ROOT, env=bus_env(port), capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert "pyrealsense2, which is not installed" in proc.stdout + proc.stderr


def test_bag_backend_names_a_missing_file(tmp_path):
    from services.camera.realsense import RealSenseCamera, RealSenseError

    missing = tmp_path / "run.bag"
    with pytest.raises(RealSenseError, match="run.bag does not exist"):
        RealSenseCamera(Config().camera, bag_file=missing)


def test_realsense_without_a_device_fails_clearly():
    from services.camera.realsense import RealSenseCamera, RealSenseError, list_devices

    if list_devices():
        pytest.skip("a RealSense device is connected")
    with pytest.raises(RealSenseError, match="no RealSense device"):
        RealSenseCamera(Config().camera)



def test_the_joint_history_gives_the_joints_between_the_states_around_a_stamp():
    from services.camera.service import JointHistory

    q0 = np.zeros(7)
    history = JointHistory(q0)
    np.testing.assert_array_equal(history.at(5.0), q0)  # no state yet: the start joints
    for k in range(11):  # joint 1 ramps 1 rad/s, states 10 ms apart
        history.add(10.0 + 0.01 * k, q0 + np.eye(7)[0] * 0.01 * k)
    history.add(10.05, q0 + 9.0)  # out of order: ignored
    np.testing.assert_allclose(history.at(10.035)[0], 0.035)
    np.testing.assert_allclose(history.at(9.0)[0], 0.0)  # before the history: its oldest
    np.testing.assert_allclose(history.at(11.0)[0], 0.1)  # after it: the newest
    np.testing.assert_allclose(history.newest[0], 0.1)
    history.add(10.1 + JointHistory.HISTORY_S + 0.5, q0)
    np.testing.assert_allclose(history.at(10.035), q0)  # older states are dropped
