"""The profiler service: a thin loop around `services.profiler.pipeline`.

A profile request is answered at once: with profiles when its clusters are known, with
an error when they are not and no capture of that id is on the way. A request for a
capture on the way (asked of the sampler, neither its cloud nor an error for it seen
yet, its deadline not passed) waits off the request queue, so the next request is served
meanwhile: it is answered when the clusters are done or the capture failed, or refused
as expired at its deadline."""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.admission import Admission
from common.bus import Bus, Publisher
from common.config import Config, ConfigError, PipelineConfig, build, to_dict
from common.messages import (
    CaptureRequest,
    Clusters,
    ErrorReport,
    PointCloud,
    ProfileRequest,
    Profiles,
)
from common.pipeline import PerceptionError
from common.service import release_freed_memory, service_main
from services.profiler.pipeline import ClusterResult, object_surface, process_cloud, profile
from services.profiler.profiles import parse_mode
from services.profiler.survey import SurveyCloud, fuse_survey

log = logging.getLogger("profiler")

KEEP_REQUESTS = 16  # newest clusters kept, by request id ...
KEEP_BYTES = 32 << 20  # ... and at most this much of their clouds (four of 10 frames)
COMING_KEPT = 256  # captures on the way remembered (the newest)
# Survey views kept for their fusion, as the sampler's voxel means (tens of kB each): a
# survey of a large object takes a hundred; a flood of view captures keeps no more.
VIEWS_KEPT = 512
VIEWS_BYTES = 24 << 20
# Parameters the cloud stages depend on: overriding one re-runs them on the stored cloud.
CLOUD_PARAMETERS = ("spacing", "normal_radius", "normal_max_nn", "eps", "min_points",
                    "cluster_discard", "cluster_centered", "cluster_idx")


@dataclass
class Entry:
    cloud: PointCloud
    params: PipelineConfig
    result: ClusterResult

    @property
    def nbytes(self) -> int:
        c = self.cloud
        return sum(a.nbytes for a in (c.points, c.normals, c.colors, c.weights)
                   if a is not None)


class ProfilerService:
    def __init__(self, bus: Bus, config: Config):
        self.bus, self.config = bus, config
        self.keys = bus.keys
        self.admission: Admission | None = None
        # capture request id -> its deadline (time.monotonic), while its cloud is awaited
        self._coming: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._parked: list[tuple[float, ProfileRequest]] = []  # (deadline, request)
        self._stopped = False
        self._clusters_pub = bus.publisher(self.keys.clusters, Clusters)
        self._profiles_pub = bus.publisher(self.keys.profiles, Profiles)
        self._debug_pubs: dict[str, Publisher] = {}
        self._entries: collections.OrderedDict[str, Entry] = collections.OrderedDict()
        self._failed: collections.OrderedDict[str, None] = collections.OrderedDict()
        self._views: collections.OrderedDict[str, SurveyCloud] = collections.OrderedDict()
        # fusions waiting for views on the way (a view's cloud and the fuse request travel
        # on different keys): (deadline, request)
        self._fusions: list[tuple[float, CaptureRequest]] = []
        self._fused_pub = bus.publisher(self.keys.cloud, PointCloud)
        self._cond = threading.Condition()

    def start(self) -> None:
        self.bus.subscribe(self.keys.capture, CaptureRequest, self._on_capture)
        self.bus.subscribe(self.keys.error, ErrorReport, self._on_capture_error,
                           accept=lambda received: received.request_id in self._coming)
        self.bus.subscribe(self.keys.cloud, PointCloud, self._on_cloud)
        threading.Thread(target=self._expire, name="profiler-expire", daemon=True).start()
        # Several requests (modes, clusters, overrides) may ask about one capture under
        # one id, and only the same request twice is a duplicate.
        self.admission = self.bus.commands(
            self.keys.profile_request, ProfileRequest, self._on_request,
            identity=lambda r: repr((r.request_id, r.capture, r.mode, r.cluster_ids,
                                     sorted(r.parameters.items()))))

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    # -- captures on the way

    def _on_capture(self, request: CaptureRequest) -> None:
        if request.role == "fuse":
            self._fuse(request)
            return
        deadline = time.monotonic() + (request.deadline_s or self.config.session.step_timeout_s)
        with self._cond:
            if request.request_id in self._entries:
                return
            self._coming[request.request_id] = deadline
            self._coming.move_to_end(request.request_id)
            while len(self._coming) > COMING_KEPT:
                self._coming.popitem(last=False)
            self._cond.notify_all()

    def _on_capture_error(self, report: ErrorReport) -> None:
        if report.key == self.keys.capture and report.refused != "duplicate":
            for request_id in report.answers:  # the capture failed or was refused
                self._arrived(request_id)

    def _arrived(self, request_id: str) -> None:
        """Its clusters (a survey view: its cloud) are known now, or will never be: answer
        who waits for them."""
        with self._cond:
            self._coming.pop(request_id, None)
            ready = [r for _, r in self._parked if r.capture == request_id]
            self._parked = [(d, r) for d, r in self._parked if r.capture != request_id]
        for request in ready:
            self._on_request(request)
        self._try_fusions()

    def _expire(self) -> None:
        while True:
            with self._cond:
                if self._stopped:
                    return
                now = time.monotonic()
                for rid in [rid for rid, d in self._coming.items() if d <= now]:
                    del self._coming[rid]
                late = [(d, r) for d, r in self._parked
                        if d <= now or r.capture not in self._coming]
                self._parked = [p for p in self._parked if p not in late]
                due = min([d for d, _ in self._parked] + list(self._coming.values())
                          + [d for d, _ in self._fusions], default=now + 1.0)
            for _, request in late:
                self.admission.refuse(request.request_id, "expired", "no cloud of its "
                                      "capture came before its deadline")
            self._try_fusions()
            with self._cond:
                self._cond.wait(max(0.01, min(due - time.monotonic(), 1.0)))

    # -- clouds -> clusters

    def _on_cloud(self, cloud: PointCloud) -> None:
        if cloud.label == "survey_view":
            self._keep_view(cloud)
        elif cloud.label == "merged":
            self._clustered(cloud)

    def _clustered(self, cloud: PointCloud) -> None:
        """Cluster a merged or fused cloud and answer who waits for it."""
        try:
            entry = self.cluster(cloud, self.config.pipeline)
        except PerceptionError as exc:
            self._fail(cloud.request_id, self.keys.cloud, str(exc))
        else:
            self._store(entry)
            self._arrived(cloud.request_id)
        finally:
            release_freed_memory()

    def _fail(self, request_id: str, key: str, reason: str) -> None:
        with self._cond:
            self._failed[request_id] = None
            while len(self._failed) > KEEP_REQUESTS:
                self._failed.popitem(last=False)
        self.bus.report_error(key, reason, request_id)
        self._arrived(request_id)

    # -- surveys

    def _keep_view(self, cloud: PointCloud) -> None:
        axis = (cloud.view_axis if cloud.view_axis is not None
                else cloud.points.mean(axis=0) - cloud.viewpoint)
        view = SurveyCloud(cloud.points, np.ones(len(cloud.points), np.float32)
                           if cloud.weights is None else cloud.weights, cloud.viewpoint,
                           axis / np.linalg.norm(axis))  # unit: depths are taken along it
        with self._cond:
            self._views[cloud.request_id] = view
            self._views.move_to_end(cloud.request_id)
            while len(self._views) > VIEWS_KEPT or (
                    len(self._views) > 1
                    and sum(v.nbytes for v in self._views.values()) > VIEWS_BYTES):
                self._views.popitem(last=False)
        self._arrived(cloud.request_id)

    def _try_fusions(self) -> None:
        """Fuse the parked fusions whose views have all come; fail those past their
        deadline or waiting for a view that failed."""
        now = time.monotonic()
        with self._cond:
            parked, self._fusions = self._fusions, []
            waiting = []
            for deadline, request in parked:
                missing = [v for v in request.fuse[1:] if v not in self._views]
                if missing and deadline > now and all(v in self._coming for v in missing):
                    waiting.append((deadline, request))
            self._fusions = waiting
        for deadline, request in parked:
            if (deadline, request) not in waiting:
                self._fuse(request, park=False)

    def _fuse(self, request: CaptureRequest, park: bool = True) -> None:
        """A survey's fused cloud (`services.profiler.survey`): the capture `fuse[0]` with
        its surface replaced, cube by cube, by the least noisy of the views `fuse[1:]`;
        published (label "fused") and clustered under the request's id. A view whose
        capture is on the way is waited for (`park`), until the request's deadline."""
        rid = request.request_id
        if len(request.fuse) > VIEWS_KEPT + 1:
            self.admission.refuse(rid, "too_large", f"{len(request.fuse)} captures to fuse; "
                                  f"at most {VIEWS_KEPT + 1}")
            return
        t0 = time.perf_counter()
        first, view_ids = request.fuse[0], request.fuse[1:]
        with self._cond:
            entry = self._entries.get(first)
            ranked_on = self._entries.get(request.fuse_surface) if request.fuse_surface \
                else entry
            views = [self._views.get(v) for v in view_ids]
            missing = [v for v, view in zip(view_ids, views, strict=True) if view is None]
            if park and entry is not None and missing and all(
                    v in self._coming for v in missing):
                if len(self._fusions) < self.config.admission.queue:
                    deadline = time.monotonic() + (request.deadline_s
                                                   or self.config.session.step_timeout_s)
                    self._fusions.append((deadline, request))
                    self._cond.notify_all()
                    return
                busy = len(self._fusions)
            else:
                busy = -1
        if busy >= 0:
            self.admission.refuse(rid, "busy", f"{busy} fusions already wait for their views")
            return
        if entry is None or ranked_on is None or missing:
            lost = ([f"the clusters of capture {first!r}"] if entry is None else []) + \
                ([f"the clusters of capture {request.fuse_surface!r}"]
                 if entry is not None and ranked_on is None else []) + \
                [f"view {v!r}" for v in missing[:5]] + \
                ([f"{len(missing) - 5} more views"] if len(missing) > 5 else [])
            self._fail(rid, self.keys.capture, f"cannot fuse {rid!r}: the profiler does not "
                       f"hold {', '.join(lost)}")
            return
        params = entry.params
        base = entry.cloud
        capture = SurveyCloud.of(base.points, base.viewpoint, base.view_axis
                                 if base.view_axis is not None else entry.result.view_axis,
                                 params.spacing, base.weights)
        points, weights, origin = fuse_survey(
            capture, [v for v in views if v is not None], ranked_on.result.points,
            ranked_on.result.normals, params.spacing, self.config.camera.noise)
        fused = PointCloud(request_id=rid, label="fused", points=points.astype(np.float32),
                           weights=weights.astype(np.float32), viewpoint=base.viewpoint,
                           view_axis=base.view_axis, sample_counts=base.sample_counts,
                           kept_samples=base.kept_samples, session_id=request.session_id,
                           iteration=request.iteration,
                           timings_ms={"fuse": round((time.perf_counter() - t0) * 1e3, 3)})
        self._fused_pub.put(fused)
        log.info("fusion %s: capture %s and %d views -> %d voxels (%d from the views) in "
                 "%.0f ms", rid, first, len(views), len(points), int((origin >= 0).sum()),
                 fused.timings_ms["fuse"])
        self._clustered(fused)

    def cluster(self, cloud: PointCloud, params: PipelineConfig) -> Entry:
        """Cluster `cloud`; the caller `_store`s the entry, which publishes its clusters."""
        t0 = time.perf_counter()
        hook = self._hook(cloud) if params.debug else None
        result = process_cloud(cloud.points, cloud.viewpoint, cloud.view_axis, params, hook,
                               cloud.weights, visible=cloud.label == "fused")
        s = result.summary
        log.info("cloud %s: %d points -> %d voxels, %d clusters of sizes %s, selected %s "
                 "in %.1f ms", cloud.request_id, len(cloud.points), len(result.points),
                 len(s.ids), s.sizes.tolist(), result.selected, (time.perf_counter() - t0) * 1e3)
        return Entry(cloud=cloud, params=params, result=result)

    def _store(self, entry: Entry) -> None:
        """Keep the entry, then publish its clusters: a profile request sent on them
        finds them held (a fused cloud's id is never `_coming`, so nothing parks it)."""
        with self._cond:
            rid = entry.cloud.request_id
            self._entries[rid] = entry
            self._entries.move_to_end(rid)
            self._failed.pop(rid, None)
            while len(self._entries) > 1 and (
                    len(self._entries) > KEEP_REQUESTS
                    or sum(e.nbytes for e in self._entries.values()) > KEEP_BYTES):
                self._evict()
            self._cond.notify_all()
        cloud, result = entry.cloud, entry.result
        s = result.summary
        self._clusters_pub.put(Clusters(
            request_id=cloud.request_id, points=result.points, normals=result.normals,
            labels=result.labels, ids=s.ids, sizes=s.sizes, centroids=s.centroids,
            extents=s.extents, selected=result.selected, viewpoint=result.viewpoint,
            session_id=cloud.session_id, iteration=cloud.iteration,
            timings_ms={k: round(v, 3) for k, v in result.timings.items()}))

    def _evict(self) -> None:
        """Forget the oldest clusters of the session holding the most: one client's
        captures never push another session's out."""
        held = collections.Counter(e.cloud.session_id for e in self._entries.values())
        most = max(held.values())
        del self._entries[next(rid for rid, e in self._entries.items()
                               if held[e.cloud.session_id] == most)]

    # -- requests -> profiles

    def _on_request(self, request: ProfileRequest) -> None:
        deadline = time.monotonic() + (request.deadline_s or self.config.session.step_timeout_s)
        with self._cond:
            coming = request.capture in self._coming
            waiting = len(self._parked)
            if coming and waiting < self.config.admission.queue:
                self._parked.append((deadline, request))
                self._cond.notify_all()
                return
        if coming:
            self.admission.refuse(request.request_id, "busy", f"{waiting} requests already "
                                  "wait for the clouds of their captures")
            return
        try:
            self._profiles_pub.put(self.profiles(request))
        except (PerceptionError, ConfigError) as exc:  # a ProfileError is a PerceptionError
            self.bus.report_error(self.keys.profile_request, str(exc), request.request_id)

    def profiles(self, request: ProfileRequest) -> Profiles:
        # the capture first: a request for an unknown one (a flood's) is answered before
        # any work on its parameters
        with self._cond:
            entry = self._entries.get(request.capture)
            failed = request.capture in self._failed
            known = ", ".join(self._entries) or "none"
        if failed:
            raise PerceptionError(f"no clusters for capture {request.capture!r}: its "
                                  "cloud gave none (reported on the cloud key)")
        if entry is None:
            raise PerceptionError(f"no clusters for capture {request.capture!r}, and no "
                                  f"capture of that id on the way (known: {known})")
        try:
            params = build(PipelineConfig, {**to_dict(self.config.pipeline),
                                            **request.parameters}, "parameters")
        except ConfigError as exc:
            raise ConfigError(f"ProfileRequest.{exc}") from None
        mode = parse_mode(request.mode)
        if any(getattr(params, k) != getattr(entry.params, k) for k in CLOUD_PARAMETERS):
            entry = self.cluster(entry.cloud, params)
            self._store(entry)
        hook = self._hook(entry.cloud) if params.debug else None
        found, timings = profile(entry.result, request.mode, request.cluster_ids, params, hook)
        surface, surface_normals = object_surface(entry.result, request.cluster_ids, params)
        points = np.concatenate([p.points for p in found])
        normals = np.concatenate([p.normals for p in found])
        ids = np.concatenate([np.full(len(p.points), i, np.int32) for i, p in enumerate(found)])
        log.info("request %s: %s (%s) -> %d profiles of %s points in %.1f ms",
                 request.request_id, request.mode, mode.kind, len(found),
                 [len(p.points) for p in found], sum(timings.values()))
        return Profiles(request_id=request.request_id, mode=request.mode,
                        axes=[p.axis for p in found], slice_indices=[p.slice_index for p in found],
                        points=points, normals=normals, profile_ids=ids,
                        viewpoint=entry.result.viewpoint, surface_points=surface.astype(float),
                        surface_normals=surface_normals.astype(float),
                        session_id=request.session_id,
                        iteration=request.iteration, parameters=request.parameters,
                        timings_ms={k: round(v, 3) for k, v in timings.items()})

    def _hook(self, cloud: PointCloud):
        def emit(stage: str, points: np.ndarray, normals: np.ndarray | None) -> None:
            pub = self._debug_pubs.get(stage)
            if pub is None:
                pub = self._debug_pubs[stage] = self.bus.publisher(self.keys.debug(stage),
                                                                   PointCloud)
            pub.put(PointCloud(request_id=cloud.request_id, label=stage, points=points,
                               normals=normals, viewpoint=cloud.viewpoint,
                               session_id=cloud.session_id, iteration=cloud.iteration))
        return emit


def main(argv: list[str] | None = None) -> int:
    return service_main("profiler", lambda bus, config, args: ProfilerService(bus, config),
                        argv, description=__doc__.splitlines()[0])
