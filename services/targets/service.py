"""The targets service: Profiles in, InspectionTargets out, auto-mode iterations stitched."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time

import numpy as np

from common import messages as m
from common.admission import Admission
from common.bus import Bus
from common.config import Config
from common.service import RequestLog, service_main
from services.evaluation.score import CameraModel
from services.targets.generate import TargetError, TargetParams, Targets, stitch_targets
from services.targets.views import make_targets, stitch_views

log = logging.getLogger("surfpath.targets")

MAX_SESSIONS = 16  # accumulated auto-mode paths kept; the oldest session is forgotten first


class TargetsService:
    def __init__(self, bus: Bus, config: Config):
        self.bus, self.config = bus, config
        TargetParams.from_config(config.pipeline)  # a bad parameter fails at start-up
        # the views strategy judges candidates by the shots' camera and criteria
        self.camera = CameraModel.default(config.camera)
        self._sessions: dict[str, Targets] = {}  # session_id -> accumulated auto-mode path
        self._lock = threading.Lock()
        self._requests: RequestLog | None = None
        self.admission: Admission | None = None

    def start(self) -> None:
        # Profiles that come again (asked for again after a lost answer) get the same
        # targets: an auto-mode path is never stitched twice.
        self._requests = RequestLog("targets", self.bus.publisher(
            self.bus.keys.targets, m.InspectionTargets).put, MAX_SESSIONS,
            refuse=lambda *a: self.admission.refuse(*a))
        self.admission = self.bus.commands(self.bus.keys.profiles, m.Profiles, self.on_profiles,
                                           identity=profiles_identity)

    def stop(self) -> None:
        """Subscriptions and publishers close with the bus."""

    def on_profiles(self, msg: m.Profiles) -> None:
        if self._requests.repeated(msg.request_id, profiles_identity(msg)):
            return
        t0 = time.perf_counter()
        try:
            params = self._params(msg.parameters)
            targets = make_targets(msg.points, msg.normals, msg.profile_ids, params,
                                   self.camera, self.config.inspection, msg.viewpoint,
                                   self.config.motion.free_roll, _surface(msg))
        except (TargetError, ValueError, TypeError) as exc:
            self._reject(msg, f"cannot make targets: {exc}")
            return
        if len(targets) == 0:
            self._reject(msg, f"no targets left after the filters ({targets.counts})")
            return
        t1 = time.perf_counter()
        counts = targets.counts
        targets = self._accumulate(msg, targets, params)
        t2 = time.perf_counter()
        out = m.InspectionTargets(
            request_id=msg.request_id, camera_poses=targets.camera_poses,
            tcp_poses=targets.tcp_poses, surface_points=targets.surface_points,
            normals=targets.normals, profile_ids=targets.profile_ids,
            parameters={**params.as_dict(), **counts},
            path_length_m=targets.path_length_m, session_id=msg.session_id,
            iteration=msg.iteration,
            timings_ms={"targets": 1e3 * (t1 - t0), "stitch": 1e3 * (t2 - t1),
                        "total": 1e3 * (time.perf_counter() - t0)})
        self._requests.answer(msg.request_id, out, profiles_identity(msg))
        log.info("%s: %d profile points -> %d new targets, %d in path (%.3f m) in %.1f ms",
                 msg.request_id, counts["profile_points"], counts["targets"], len(targets),
                 out.path_length_m, out.timings_ms["total"])

    def _reject(self, msg: m.Profiles, reason: str) -> None:
        self.bus.report_error(self.bus.keys.profiles, reason, msg.request_id)
        self._requests.forget(msg.request_id, profiles_identity(msg))

    def _params(self, overrides: dict) -> TargetParams:
        """The config's target parameters with the request's overrides of them."""
        known = {f.name for f in dataclasses.fields(TargetParams)}
        return TargetParams.from_config(self.config.pipeline,
                                        **{k: v for k, v in overrides.items() if k in known})

    def _accumulate(self, msg: m.Profiles, targets: Targets, params: TargetParams) -> Targets:
        """Auto mode: iteration 0 starts a session's path, later ones are stitched onto it."""
        if not msg.session_id:
            return targets
        with self._lock:
            previous = self._sessions.get(msg.session_id)
            if msg.iteration > 0 and previous is None:
                log.warning("session %s iteration %d without an earlier one: path starts here",
                            msg.session_id, msg.iteration)
            if msg.iteration > 0 and previous is not None:
                targets = (stitch_views(previous, targets, params.z_offset)
                           if params.strategy == "views" else stitch_targets(previous, targets))
            self._sessions.pop(msg.session_id, None)
            self._sessions[msg.session_id] = targets
            while len(self._sessions) > MAX_SESSIONS:
                self._sessions.pop(next(iter(self._sessions)))
            return targets


def profiles_identity(msg: m.Profiles) -> str:
    """What makes profiles the same request: the capture's id names several (the survey's
    views of a capture are asked with `strategy` and `z_offset` overrides, its profiles
    without), and only the same ones twice are a repeat."""
    return repr((msg.request_id, msg.mode, sorted(msg.parameters.items())))


def _surface(msg: m.Profiles) -> tuple[np.ndarray, np.ndarray] | None:
    """The object's voxels the profiles came from (None from a profiler before them)."""
    if msg.surface_points is None or msg.surface_normals is None:
        return None
    return msg.surface_points, msg.surface_normals


def _factory(bus: Bus, config: Config, _args: argparse.Namespace) -> TargetsService:
    return TargetsService(bus, config)


def main(argv: list[str] | None = None) -> int:
    return service_main("targets", _factory, argv,
                        description="profiles -> inspection targets (Algorithm 2, or the "
                                    "covering views)")
