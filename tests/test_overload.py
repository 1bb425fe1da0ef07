"""A flood of valid requests on every command key during an inspection (issue 19).

The real services (camera on the simulator, sampler, profiler, targets, motion, session)
run in this process on a real router on a free loopback port, as the services run. A
second client floods sampler/capture, profiler/request, profiler/profiles (the targets
service's requests), motion/command, motion/ik and session/command with valid requests
in bursts while an inspection runs: the inspection completes, every flood request gets
an answer (its result, or an error report naming it and, for a refusal, why), and each
kind of refusal happens and is counted where it should.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from common import messages as m
from common.bus import Bus, BusError, NoReply, Refused
from common.config import load_config
from conftest import bus_overrides, wait_until
from services.camera.service import CameraService, make_backend
from services.motion.service import MotionService
from services.profiler.service import ProfilerService
from services.sampler.service import SamplerService
from services.session.client import run_session
from services.session.service import SessionService
from services.targets.service import TargetsService

BURSTS = 6
BURST = 60  # requests per command key per burst


def _profiles(rid: str) -> m.Profiles:
    """A valid straight profile on a flat surface, 10 points 1 cm apart."""
    points = np.column_stack([np.linspace(0.4, 0.49, 10), np.zeros(10), np.full(10, 0.1)])
    normals = np.tile([0.0, 0.0, 1.0], (10, 1))
    return m.Profiles(request_id=rid, mode="centre-x", axes=["x"], slice_indices=[0],
                      points=points, normals=normals, profile_ids=np.zeros(10, np.int32),
                      viewpoint=np.array([0.45, 0.0, 0.6]))


def _ik_targets(rid: str) -> m.InspectionTargets:
    poses = np.array([[0.45, 0.0, 0.35, 1.0, 0.0, 0.0, 0.0]] * 3)
    return m.InspectionTargets(request_id=rid, camera_poses=poses, tcp_poses=poses,
                               surface_points=np.zeros((3, 3)),
                               normals=np.tile([0, 0, 1.0], (3, 1)),
                               profile_ids=np.zeros(3, np.int32))


class Answers:
    """Every answer the flooding client sees, by request id: (kind, refused why)."""

    def __init__(self, bus: Bus):
        self.by_id: dict[str, list[str]] = defaultdict(list)
        self._lock = threading.Lock()
        bus.subscribe(bus.keys.error, m.ErrorReport,
                      lambda e: [self.note(rid, e.refused or "error") for rid in e.answers])
        for key, cls in ((bus.keys.cloud, m.PointCloud), (bus.keys.profiles, m.Profiles),
                         (bus.keys.targets, m.InspectionTargets),
                         (bus.keys.motion_result, m.MotionResult)):
            bus.subscribe(key, cls, lambda msg, cls=cls: self.note(msg.request_id, cls.TYPE))

    def note(self, request_id: str, kind: str) -> None:
        with self._lock:
            self.by_id[request_id].append(kind)

    def of(self, request_id: str) -> list[str]:
        with self._lock:
            return list(self.by_id.get(request_id, ()))


def test_a_flood_on_every_command_key_leaves_an_inspection_to_complete_and_is_answered(
        port, router, tmp_path):
    config = load_config(overrides=[*bus_overrides(port),
                                    "camera.width=320", "camera.height=240",
                                    "motion.sim_speed=20.0",
                                    f'session.paths_directory="{tmp_path}"',
                                    f'shots.directory="{tmp_path}"'], env={})
    buses: list[Bus] = []

    def bus(name: str) -> Bus:
        buses.append(Bus(config, name))
        return buses[-1]

    start_q = np.array(config.start_poses[config.session.start_pose].joints)
    services = [CameraService(bus("camera"), config, make_backend(config, "sim", "default", ""),
                              start_q),
                SamplerService(bus("sampler"), config),
                ProfilerService(bus("profiler"), config),
                TargetsService(bus("targets"), config),
                MotionService(bus("motion"), config),
                SessionService(bus("session"), config)]
    try:
        for service in services:
            service.start()
            service.bus.announce()
        _, sampler, profiler, targets, motion, session = services
        client, flood = bus("inspect"), bus("flood")
        answers = Answers(flood)
        keys = flood.keys
        capture = flood.publisher(keys.capture, m.CaptureRequest)
        request = flood.publisher(keys.profile_request, m.ProfileRequest)
        profiles = flood.publisher(keys.profiles, m.Profiles)
        motion_cmd = flood.publisher(keys.motion_command, m.MotionCommand)
        session_cmd = flood.publisher(keys.session_command, m.SessionCommand)
        assert not client.wait_for_services(["camera", "sampler", "profiler", "targets",
                                             "motion", "session"], 20)
        time.sleep(0.5)

        # One of each refusal a flood can earn, on the sampler: the second capture waits
        # behind the first (10 frames at 30 fps), past its 10 ms deadline; it is sent
        # twice; one is too large.
        capture.put(m.CaptureRequest(request_id="probe-first", samples=10))
        time.sleep(0.1)
        capture.put(m.CaptureRequest(request_id="probe-late", samples=2, deadline_s=0.01))
        capture.put(m.CaptureRequest(request_id="probe-late", samples=2, deadline_s=0.01))
        capture.put(m.CaptureRequest(request_id="probe-big", samples=2,
                                     session_id="x" * 300_000))
        sent: list[str] = ["probe-first", "probe-late", "probe-big"]
        assert wait_until(lambda: len(answers.of("probe-late")) == 2, 10), answers.by_id

        result: dict[str, object] = {}
        started = threading.Event()

        def inspect() -> None:
            result["status"] = run_session(client, "inspect", {"yes": True, "mode": "centre-x"},
                                           timeout=60, echo=lambda line: started.set())

        thread = threading.Thread(target=inspect, daemon=True)
        thread.start()
        assert started.wait(20), "the inspection never started"
        ik_replies: list[str] = []

        def ik(rid: str) -> None:
            try:
                flood.query(keys.ik_query, _ik_targets(rid), m.MotionPlan, timeout=30)
                ik_replies.append("plan")
            except Refused as exc:
                ik_replies.append(exc.why)
            except NoReply:
                ik_replies.append("none")
            except BusError:
                ik_replies.append("error")

        with ThreadPoolExecutor(8) as pool:
            for b in range(BURSTS):
                for i in range(BURST):
                    n = f"{b}-{i}"
                    capture.put(m.CaptureRequest(request_id=f"fc{n}", samples=2))
                    request.put(m.ProfileRequest(request_id=f"fp{n}"))
                    profiles.put(_profiles(f"ft{n}"))
                    motion_cmd.put(m.MotionCommand(request_id=f"fm{n}", command="execute",
                                                   plan_request_id="no-such-plan"))
                    session_cmd.put(m.SessionCommand(request_id=f"fs{n}", command="status"))
                    sent += [f"fc{n}", f"fp{n}", f"ft{n}", f"fm{n}", f"fs{n}"]
                for i in range(8):
                    pool.submit(ik, f"fi{b}-{i}")
                time.sleep(0.4)
        thread.join(60)
        assert not thread.is_alive(), "the inspection hangs under the flood"
        status = result["status"]
        assert status.state == "done", (status.message, status.outcome)

        # Every flood request has its answer: a result, or an error report naming it.
        assert wait_until(lambda: all(answers.of(rid) for rid in sent), 30), \
            [rid for rid in sent if not answers.of(rid)][:10]
        assert len(ik_replies) == 8 * BURSTS and "none" not in ik_replies, ik_replies
        assert answers.of("probe-first") == ["PointCloud"]
        assert sorted(answers.of("probe-late")) == ["duplicate", "expired"]
        # every service that reads the key reports it (the sampler, and the profiler that
        # follows the captures on the way)
        assert set(answers.of("probe-big")) == {"too_large"}
        kinds = {kind for rid in sent for kind in answers.of(rid)}
        assert "busy" in kinds
        assert set(kinds) <= {"PointCloud", "Profiles", "InspectionTargets", "MotionResult",
                              "error", *m.ErrorReport.REFUSALS}, kinds
        # ... and is counted where it was refused.
        assert sampler.admission.counts["busy"] > 0
        assert {sampler.admission.counts[w] for w in ("duplicate", "expired", "too_large")} == {1}
        assert profiler.admission.served + profiler.admission.refused >= BURSTS * BURST
        assert targets.admission.served + targets.admission.refused >= BURSTS * BURST
        assert motion.admission.served + motion.admission.refused >= BURSTS * BURST
        assert session.admission.served + session.admission.refused >= BURSTS * BURST
        served_captures = sum(answers.of(f"fc{b}-{i}") == ["PointCloud"]
                              for b in range(BURSTS) for i in range(BURST))
        print(f"captures served {served_captures} of {BURSTS * BURST}; refusals: sampler "
              f"{dict(sampler.admission.counts)}, profiler {dict(profiler.admission.counts)}, "
              f"targets {dict(targets.admission.counts)}, motion {dict(motion.admission.counts)}"
              f", ik {dict(motion.ik_admission.counts)}, session "
              f"{dict(session.admission.counts)}")
    finally:
        for service in reversed(services):
            service.stop()
        for b in reversed(buses):
            b.close()


def test_the_profiler_answers_an_unknown_capture_at_once_while_one_on_the_way_waits(
        make_bus, router):
    from test_perception import clusters_of

    profiler = ProfilerService(make_bus("profiler"), router)
    profiler.start()
    client = make_bus("client")
    answers = Answers(client)
    capture = client.publisher(client.keys.capture, m.CaptureRequest)
    request = client.publisher(client.keys.profile_request, m.ProfileRequest)
    cloud = client.publisher(client.keys.cloud, m.PointCloud)
    points = clusters_of("default")[0].points
    time.sleep(0.3)
    try:
        # Nobody answers these captures: they are on the way until their clouds come.
        capture.put(m.CaptureRequest(request_id="coming", samples=1))
        capture.put(m.CaptureRequest(request_id="never", samples=1, deadline_s=1.0))
        time.sleep(0.2)
        request.put(m.ProfileRequest(request_id="coming", mode="centre-x"))
        request.put(m.ProfileRequest(request_id="never", mode="centre-x"))
        sent = time.monotonic()
        request.put(m.ProfileRequest(request_id="unknown", mode="centre-x"))
        assert wait_until(lambda: answers.of("unknown"), 2)
        took = time.monotonic() - sent
        assert answers.of("unknown") == ["error"] and took < 0.5, took
        assert not answers.of("coming") and not answers.of("never")
        cloud.put(m.PointCloud(request_id="coming", points=points,
                               viewpoint=np.array([0.4, 0.0, 0.6]),
                               view_axis=np.array([0.0, 0.0, -1.0])))
        assert wait_until(lambda: "Profiles" in answers.of("coming"), 10)
        assert answers.of("coming") == ["PointCloud", "Profiles"]  # ours, then the answer
        assert wait_until(lambda: answers.of("never"), 3)
        assert answers.of("never") == ["expired"]
        assert profiler.admission.counts["expired"] == 1
    finally:
        profiler.stop()


def test_requests_of_version_1_still_decode_and_deadlines_are_checked():
    import msgpack
    import pytest

    old = {"_type": "CaptureRequest", "_v": 1, "request_id": "r", "samples": 2}
    request = m.CaptureRequest.decode(msgpack.packb(old))
    assert request.deadline_s == 0.0 and request.samples == 2
    with pytest.raises(m.MessageError, match="_v"):  # newer than this code knows
        m.CaptureRequest.decode(msgpack.packb({**old, "_v": m.CaptureRequest.VERSION + 1}))
    with pytest.raises(m.MessageError, match="deadline_s"):
        m.MotionCommand(request_id="r", command="stop", deadline_s=-1.0)
    with pytest.raises(m.MessageError, match="refused"):
        m.ErrorReport(service="s", key="k", reason="r", refused="tired")


def test_a_senders_burst_of_refusals_is_answered_by_few_reports_naming_every_request(
        make_bus, router):
    from common import admission

    service = make_bus("service")
    in_hand, release = threading.Event(), threading.Event()
    service.commands(service.keys.capture, m.CaptureRequest,
                     lambda request: (in_hand.set(), release.wait(10)), per_sender=1)
    client = make_bus("client")
    reports: list[m.ErrorReport] = []
    client.subscribe(client.keys.error, m.ErrorReport, reports.append)
    capture = client.publisher(client.keys.capture, m.CaptureRequest)
    time.sleep(0.3)
    try:
        # the first is in hand, the second waits: the sender's share is full
        ids = [f"r{i}" for i in range(400)]
        capture.put(m.CaptureRequest(request_id=ids[0], samples=1))
        assert in_hand.wait(5)
        for rid in ids[1:]:
            capture.put(m.CaptureRequest(request_id=rid, samples=1))
        busy = set(ids[2:])
        answered = lambda: {rid for e in list(reports) for rid in e.answers}  # noqa: E731
        assert wait_until(lambda: answered() >= busy, 5), sorted(busy - answered())[:10]
        assert {e.refused for e in reports} == {"busy"}
        assert not answered() & {"r0", "r1"}
        # the first refusal alone, at once; the rest in few reports
        assert reports[0].answers == ["r2"]
        assert len(reports) <= 1 + len(busy) // 20, len(reports)
        assert max(len(e.answers) for e in reports) <= admission.BURST_MOST
    finally:
        release.set()
