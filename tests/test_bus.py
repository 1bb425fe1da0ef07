"""The Zenoh bus on real loopback sessions: frames, garbage, queries, liveliness, drops."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common import messages as m
from common.bus import Bus, BusError
from conftest import wait_until


def frame(seq: int) -> m.RgbdFrame:
    rng = np.random.default_rng(seq)
    return m.RgbdFrame(camera_id="d435", seq=seq, width=640, height=480,
                       K=np.array([[615.0, 0, 320], [0, 615.0, 240], [0, 0, 1]]),
                       depth=rng.integers(0, 5000, (480, 640), dtype=np.uint16),
                       depth_scale=0.001,
                       color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                       T_world_camera=np.eye(4))


def test_two_sessions_exchange_a_full_frame(make_bus):
    sender, receiver = make_bus("camera"), make_bus("sampler")
    got: list[m.RgbdFrame] = []
    receiver.subscribe(receiver.keys.camera_frame("d435"), m.RgbdFrame, got.append)
    pub = sender.publisher(sender.keys.camera_frame("d435"), m.RgbdFrame)
    assert wait_until(lambda: pub.has_subscribers, 5)
    sent = frame(1)
    pub.put(sent)
    assert wait_until(lambda: got, 5)
    assert np.array_equal(got[0].depth, sent.depth) and np.array_equal(got[0].color, sent.color)
    assert np.array_equal(got[0].K, sent.K)


def test_garbage_is_reported_and_good_messages_still_arrive(make_bus):
    sender, receiver, watcher = make_bus("camera"), make_bus("sampler"), make_bus("watcher")
    key = receiver.keys.capture
    got: list[m.CaptureRequest] = []
    errors: list[m.ErrorReport] = []
    receiver.subscribe(key, m.CaptureRequest, got.append)
    watcher.subscribe(watcher.keys.error, m.ErrorReport, errors.append)
    pub = sender.publisher(key, m.CaptureRequest)
    assert wait_until(lambda: pub.has_subscribers, 5)
    time.sleep(0.2)
    for garbage in (b"", b"\xff\x00garbage", m.CameraInfo(
            camera_id="x", model="x", width=1, height=1, K=np.eye(3), depth_scale=1.0,
            fps=1.0, depth_min_m=0.1, depth_max_m=1.0, T_hand_camera=np.eye(4)).encode()):
        pub.put_encoded(garbage)
    pub.put(m.CaptureRequest(request_id="good", samples=2))
    assert wait_until(lambda: got and len(errors) >= 3, 5)
    assert [g.request_id for g in got] == ["good"]
    assert all(e.service == "sampler" and e.key == key for e in errors)
    assert any("_type" in e.reason for e in errors)
    assert receiver.errors_reported == 3


def test_handler_exception_is_reported_and_service_keeps_running(make_bus):
    sender, receiver, watcher = make_bus("a"), make_bus("b"), make_bus("w")
    errors: list[m.ErrorReport] = []
    seen: list[int] = []

    def handler(msg: m.CaptureRequest) -> None:
        seen.append(msg.samples)
        if msg.samples == 1:
            raise ValueError("cannot sample one")

    receiver.subscribe(receiver.keys.capture, m.CaptureRequest, handler)
    watcher.subscribe(watcher.keys.error, m.ErrorReport, errors.append)
    pub = sender.publisher(sender.keys.capture, m.CaptureRequest)
    assert wait_until(lambda: pub.has_subscribers, 5)
    time.sleep(0.2)
    pub.put(m.CaptureRequest(request_id="r1", samples=1))
    pub.put(m.CaptureRequest(request_id="r2", samples=2))
    assert wait_until(lambda: seen == [1, 2] and errors, 5)
    assert errors[0].request_id == "r1" and "cannot sample one" in errors[0].reason


def test_query_collects_every_reply_and_fails_clearly(make_bus):
    server, client = make_bus("camera"), make_bus("sampler")
    key = server.keys.camera_frames_query("d435")
    server.queryable(key, m.CaptureRequest, lambda req: [frame(i) for i in range(req.samples)])
    time.sleep(0.3)
    replies = client.query(key, m.CaptureRequest(request_id="q", samples=3), m.RgbdFrame)
    assert [r.seq for r in replies] == [0, 1, 2]
    with pytest.raises(BusError, match="no reply"):
        client.query(client.keys.camera_frames_query("nobody"),
                     m.CaptureRequest(request_id="q", samples=1), m.RgbdFrame, timeout=0.5)


def test_query_handler_failure_is_an_error_reply(make_bus):
    server, client = make_bus("motion"), make_bus("session")

    def fail(_req: m.CaptureRequest):
        raise RuntimeError("solver exploded")

    server.queryable(server.keys.ik_query, m.CaptureRequest, fail)
    time.sleep(0.3)
    with pytest.raises(BusError, match="solver exploded"):
        client.query(client.keys.ik_query, m.CaptureRequest(request_id="q", samples=1),
                     m.MotionPlan, timeout=2)


def test_liveliness_lists_services(make_bus):
    a = make_bus("camera")
    make_bus("motion")
    assert not a.wait_for_services({"camera", "motion", "router"}, timeout=5)
    assert a.wait_for_services({"nonexistent"}, timeout=0.3) == {"nonexistent"}


def test_a_restart_between_two_looks_is_a_new_process(make_bus, router):
    watcher = make_bus("session")
    with pytest.raises(BusError, match="track_alive"):
        watcher.started_since("motion", 0.0)
    watcher.track_alive()
    first = Bus(router, "motion")
    first.announce()
    first.track_alive()
    assert wait_until(lambda: "motion" in watcher.alive_services(), 5)
    before = time.monotonic()
    assert not watcher.started_since("motion", before)
    first.close()
    first.close()  # closing again (a test and its fixture both close) does nothing
    second = Bus(router, "motion")  # back before anyone looked again
    second.announce()
    try:
        assert wait_until(lambda: watcher.started_since("motion", before), 5)
        assert second.instance != first.instance and "motion" in watcher.alive_services()
        # The same process announcing again (as after a router restart) is no restart.
        again = time.monotonic()
        second._token.undeclare()
        assert wait_until(lambda: "motion" not in watcher.alive_services(), 5)
        second._token = None
        second.announce()
        assert wait_until(lambda: "motion" in watcher.alive_services(), 5)
        assert not watcher.started_since("motion", again)
        assert "motion" in second.alive_services()  # the liveliness query agrees
    finally:
        second.close()


def test_slow_stream_subscriber_drops_oldest_and_counts(make_bus):
    sender, receiver = make_bus("camera"), make_bus("slow")
    release = threading.Event()
    got: list[int] = []

    def slow(msg: m.JointState) -> None:
        release.wait(5)
        got.append(msg.seq)

    sub = receiver.subscribe(receiver.keys.joint_state, m.JointState, slow, stream=True,
                             queue_size=2)
    pub = sender.publisher(sender.keys.joint_state, m.JointState, stream=True)
    assert wait_until(lambda: pub.has_subscribers, 5)
    time.sleep(0.2)
    for seq in range(20):
        pub.put(m.JointState(seq=seq, names=["j"], position=np.zeros(1), velocity=np.zeros(1)))
    assert wait_until(lambda: sub.stats.received == 20, 5)
    release.set()
    # at most one was already in the handler when the burst came; the queue kept the newest
    assert wait_until(lambda: got[-2:] == [18, 19], 5), got
    assert len(got) in (2, 3) and sub.stats.dropped == 20 - len(got)


def test_a_raw_subscription_never_copies_a_key_it_excludes(make_bus):
    # the recorder's reliable, never-dropping queue of "**" without the camera's frames,
    # which pile up there at 1.2 MB each whenever its writer falls behind
    sender, recorder = make_bus("camera"), make_bus("recorder")
    release = threading.Event()
    keys: list[str] = []

    def blocked(item: tuple) -> None:
        release.wait(5)
        keys.append(item[0])

    frames = recorder.keys.camera_frame("*")
    sub = recorder.subscribe_raw(f"{recorder.keys.prefix}/**", blocked, exclude=frames)
    frame_pub = sender.publisher(sender.keys.camera_frame("d435"), m.RgbdFrame)
    state_pub = sender.publisher(sender.keys.joint_state, m.JointState)
    assert wait_until(lambda: frame_pub.has_subscribers and state_pub.has_subscribers, 5)
    for seq in range(5):
        frame_pub.put(frame(seq))
        state_pub.put(m.JointState(seq=seq, names=["j"], position=np.zeros(1),
                                   velocity=np.zeros(1)))
    assert wait_until(lambda: sub.stats.received == 5, 5)
    time.sleep(0.3)
    assert sub.stats.received == 5  # the five frames never entered the queue
    release.set()
    assert wait_until(lambda: len(keys) == 5, 5)
    assert set(keys) == {sender.keys.joint_state}
