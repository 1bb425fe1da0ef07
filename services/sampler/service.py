"""The sampler service: a thin loop around `services.sampler.pipeline`."""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import zenoh

from common.admission import Admission, too_large_reason
from common.bus import Bus, BusError
from common.config import Config
from common.messages import CaptureRequest, MessageError, PointCloud, RgbdFrame
from common.pipeline import PerceptionError, Timings
from common.service import RequestLog, release_freed_memory, service_main
from services.profiler.survey import SurveyCloud
from services.sampler.pipeline import frame_cloud, merge_samples
from services.sampler.stages import FrameCloud, same_pose

log = logging.getLogger("sampler")

CLOUDS_KEPT = 4  # merged clouds kept to send again (a few MB each)
VIEWS_KEPT = 64  # survey views' answers kept to send again (voxel means, tens of kB each)


class SamplerService:
    def __init__(self, bus: Bus, config: Config):
        self.bus, self.config = bus, config
        self.keys = bus.keys
        self.query_timeout_s = config.sampler.frame_query_timeout_s
        self.stream_timeout_s = config.sampler.stream_timeout_s
        self._debug_pubs: dict[str, object] = {}
        self._cond = threading.Condition()
        self._waiting = 0
        self._received = 0  # frames seen on the stream while some capture waited
        # Frames of the stream kept while a capture may still fall back to it: at most the
        # capture's own (key, count) from its start, none once the camera's query answers.
        self._stream: collections.deque = collections.deque()
        self._wanted: tuple[str, int] | None = None
        self.captures = 0
        # A capture asked for again (its cloud lost) gets the same cloud, not new frames.
        clouds = bus.publisher(self.keys.cloud, PointCloud).put
        self._captures = RequestLog("sampler", clouds, CLOUDS_KEPT,
                                    refuse=lambda *a: self.admission.refuse(*a))
        self._views = RequestLog("sampler", clouds, VIEWS_KEPT,
                                 refuse=lambda *a: self.admission.refuse(*a))
        self.admission: Admission | None = None
        # Every frame a capture merges, tagged with the capture: a recording then holds the
        # exact inputs of each cloud (the camera stream holds other frames than the query's).
        # Sent by one thread while the frame is processed, in order, and always before the
        # cloud, so a recording that holds a cloud holds its frames.
        self._used_frames = bus.publisher(self.keys.sampler_frame, RgbdFrame)
        self._frame_sender = ThreadPoolExecutor(1, thread_name_prefix="sampler-frames")

    def start(self) -> None:
        self.bus.subscribe_raw(self.keys.camera_frame("*"), self._on_frame, stream=True,
                               queue_size=self.config.admission.max_samples,
                               accept=lambda _: self._wanted is not None)
        self.admission = self.bus.commands(
            self.keys.capture, CaptureRequest, self._on_capture,
            per_sender=self.config.admission.captures_per_sender)

    def stop(self) -> None:
        with self._cond:
            self._cond.notify_all()
        self._frame_sender.shutdown(wait=True)

    # -- frames

    def _on_frame(self, item: tuple[str, bytes, object]) -> None:
        key, payload, _ = item
        with self._cond:
            if self._wanted is None or self._wanted[0] != key:
                return
            self._stream.append((self._received, key, payload))
            self._received += 1
            self._wanted = (key, self._wanted[1] - 1) if self._wanted[1] > 1 else None
            self._cond.notify_all()

    def acquire(self, request: CaptureRequest) -> Iterator[tuple[RgbdFrame, str]]:
        """`samples` consecutive frames as they arrive: from the camera's query, else (no
        camera answers, e.g. an MCAP replay) the next ones on the stream."""
        with self._cond:
            self._waiting += 1
            first = self._received
            self._wanted = (self.keys.camera_frame(request.camera_id), request.samples)
        try:
            got = 0
            try:
                for frame in self._query(request):
                    if not got:  # the camera answers: no fallback to the stream
                        with self._cond:
                            self._wanted = None
                            self._stream.clear()
                    got += 1
                    yield frame, "query"
                    if got == request.samples:
                        return
            except BusError as exc:
                if got:
                    raise PerceptionError(f"camera query failed after {got} frames: {exc}") \
                        from None
                log.info("capture %s: %s; taking frames from the stream", request.request_id,
                         exc)
            if got:
                raise PerceptionError(f"the camera sent {got} of {request.samples} frames")
            for frame in self._from_stream(request, first):
                yield frame, "stream"
        finally:
            with self._cond:
                self._waiting -= 1
                if not self._waiting:
                    self._wanted = None
                    self._stream.clear()

    def _query(self, request: CaptureRequest) -> Iterator[RgbdFrame]:
        """Like `Bus.query`, but yields each frame on arrival so it is processed while the
        camera takes the next."""
        key = self.keys.camera_frames_query(request.camera_id)
        timeout = self.query_timeout_s + 2.0 * request.samples / self.config.camera.fps
        replies = self.bus.session.get(key, payload=request.encode(), timeout=timeout,
                                       consolidation=zenoh.ConsolidationMode.NONE,
                                       target=zenoh.QueryTarget.ALL)
        got = 0
        limit = self.bus.payload_limit(self.keys.camera_frame(request.camera_id))
        for reply in replies:
            if reply.ok is None:
                raise BusError(f"{key}: {reply.err.payload.to_bytes().decode(errors='replace')}")
            if len(reply.ok.payload) > limit:
                raise PerceptionError(too_large_reason(key, len(reply.ok.payload), limit))
            try:
                frame = RgbdFrame.decode(reply.ok.payload.to_bytes())
            except MessageError as exc:
                raise PerceptionError(f"a frame from {key} does not decode: {exc}") from None
            got += 1
            yield frame
        if not got:
            raise BusError(f"{key}: no reply within {timeout:.1f} s")

    def _from_stream(self, request: CaptureRequest, first: int) -> Iterator[RgbdFrame]:
        key = self.keys.camera_frame(request.camera_id)
        fps = self.config.camera.fps
        deadline = time.monotonic() + self.stream_timeout_s + request.samples / fps
        taken = 0
        while taken < request.samples:
            with self._cond:
                while True:
                    mine = [(i, p) for i, k, p in self._stream if i >= first and k == key]
                    if mine or time.monotonic() >= deadline:
                        break
                    self._cond.wait(max(0.0, deadline - time.monotonic()))
            if not mine:
                raise PerceptionError(f"got {taken} of {request.samples} frames from {key} "
                                      f"within {self.stream_timeout_s:.0f} s (no camera?)")
            index, payload = mine[0]
            first = index + 1
            taken += 1
            try:
                yield RgbdFrame.decode(payload)
            except MessageError as exc:
                raise PerceptionError(f"a frame on {key} does not decode: {exc}") from None

    # -- captures

    def _on_capture(self, request: CaptureRequest) -> None:
        try:
            self._capture(request)
        finally:
            release_freed_memory()  # the frames and their clouds are gone now

    def _capture(self, request: CaptureRequest) -> None:
        most = self.config.admission.max_samples
        if request.samples > most:
            self.admission.refuse(request.request_id, "too_large", f"{request.samples} samples "
                                  f"asked for; at most admission.max_samples = {most}")
            return
        if request.role == "fuse":  # the profiler fuses a survey: no frames to take
            return
        answers = self._views if request.role == "view" else self._captures
        if answers.repeated(request.request_id):
            return
        t0 = time.perf_counter()
        params = self.config.pipeline
        timings = Timings()
        frames: list[RgbdFrame] = []
        clouds: list[FrameCloud] = []
        source = ""
        sent: list[Future] = []
        try:
            for frame, source in self.acquire(request):  # noqa: B007 - logged below
                t_last = time.perf_counter()
                used = dataclasses.replace(frame, request_id=request.request_id)
                sent.append(self._frame_sender.submit(self._used_frames.put, used))
                frames.append(frame)
                points = frame_cloud(frame, params, timings)
                if not params.debug and same_pose([frames[0].T_world_camera,
                                                   frame.T_world_camera]):
                    points = points.counted_only()
                clouds.append(points)
            if not frames:
                raise PerceptionError("no frames")
            cloud = self.merged(request, frames, clouds, timings)
        except PerceptionError as exc:
            self.bus.report_error(self.keys.capture, str(exc), request.request_id)
            answers.forget(request.request_id)
            return
        finally:
            for future in sent:  # the frames go out before the cloud
                future.result()
        if request.role == "view":  # the profiler keeps it, as voxel means, for the fusion
            view = SurveyCloud.of(cloud.points, cloud.viewpoint, cloud.view_axis,
                                  self.config.pipeline.spacing)
            cloud = dataclasses.replace(cloud, label="survey_view", points=view.points,
                                        colors=None, weights=view.weights)
        cloud.timings_ms["after_last_frame"] = round((time.perf_counter() - t_last) * 1e3, 3)
        answers.answer(request.request_id, cloud)
        self.captures += 1
        log.info("capture %s: %d frames from the %s in %.0f ms; merged %d points of samples "
                 "%s (counts %s), %.1f ms after the last frame", request.request_id,
                 len(frames), source, (t_last - t0) * 1e3, len(cloud.points),
                 cloud.kept_samples, cloud.sample_counts, cloud.timings_ms["after_last_frame"])

    def merged(self, request: CaptureRequest, frames: list[RgbdFrame], clouds: list[FrameCloud],
               timings: Timings) -> PointCloud:
        params = self.config.pipeline
        sample = merge_samples(frames, clouds, params, timings)
        if params.debug:
            for i, c in enumerate(clouds):
                self._debug(request, f"cropped_{i}", c.points, sample.viewpoint)
        return PointCloud(request_id=request.request_id, label="merged",
                          points=sample.points, colors=sample.colors,
                          viewpoint=sample.viewpoint, view_axis=sample.view_axis,
                          sample_counts=sample.sample_counts, kept_samples=sample.kept_samples,
                          session_id=request.session_id, iteration=request.iteration,
                          timings_ms={k: round(v, 3) for k, v in timings.items()})

    def _debug(self, request: CaptureRequest, stage: str, points: np.ndarray,
               viewpoint: np.ndarray) -> None:
        pub = self._debug_pubs.get(stage)
        if pub is None:
            pub = self._debug_pubs[stage] = self.bus.publisher(self.keys.debug(stage), PointCloud)
        pub.put(PointCloud(request_id=request.request_id, label=stage, points=points,
                           viewpoint=viewpoint, session_id=request.session_id,
                           iteration=request.iteration))


def main(argv: list[str] | None = None) -> int:
    return service_main("sampler", lambda bus, config, args: SamplerService(bus, config),
                        argv, description=__doc__)
