"""The targets service: Profiles in, InspectionTargets out, auto-mode iterations stitched."""

from __future__ import annotations

import argparse
import collections
import dataclasses
import logging
import threading
import time

from common import messages as m
from common.bus import Bus
from common.config import Config
from common.service import service_main
from services.targets.generate import (TargetError, TargetParams, Targets, plan_targets,
                                       stitch_targets)

log = logging.getLogger("surfpath.targets")

MAX_SESSIONS = 16  # accumulated auto-mode paths kept; the oldest session is forgotten first


class TargetsService:
    def __init__(self, bus: Bus, config: Config):
        self.bus, self.config = bus, config
        TargetParams.from_config(config.pipeline)  # a bad parameter fails at start-up
        self._sessions: dict[str, Targets] = {}  # session_id -> accumulated auto-mode path
        # The targets sent per request id: profiles that come again (asked for again after a
        # router restart) get the same targets, and an auto-mode path is not stitched twice.
        self._sent: collections.OrderedDict[str, m.InspectionTargets] = \
            collections.OrderedDict()
        self._lock = threading.Lock()
        self._pub = None

    def start(self) -> None:
        self._pub = self.bus.publisher(self.bus.keys.targets, m.InspectionTargets)
        self.bus.subscribe(self.bus.keys.profiles, m.Profiles, self.on_profiles)

    def stop(self) -> None:
        """Subscriptions and publishers close with the bus."""

    def on_profiles(self, msg: m.Profiles) -> None:
        with self._lock:
            again = self._sent.get(msg.request_id)
        if again is not None:  # profiles sent again: the same targets, never stitched twice
            log.info("%s again: sending its targets again", msg.request_id)
            self._pub.put(again)
            return
        t0 = time.perf_counter()
        try:
            params = self._params(msg.parameters)
            targets = plan_targets(msg.points, msg.normals, msg.profile_ids, params)
        except (TargetError, ValueError, TypeError) as exc:
            self.bus.report_error(self.bus.keys.profiles, f"cannot make targets: {exc}",
                                  msg.request_id)
            return
        if len(targets) == 0:
            self.bus.report_error(self.bus.keys.profiles,
                                  f"no targets left after the filters ({targets.counts})",
                                  msg.request_id)
            return
        t1 = time.perf_counter()
        counts = targets.counts
        targets = self._accumulate(msg, targets)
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
        with self._lock:
            self._sent[msg.request_id] = out
            while len(self._sent) > MAX_SESSIONS:
                self._sent.popitem(last=False)
        self._pub.put(out)
        log.info("%s: %d profile points -> %d new targets, %d in path (%.3f m) in %.1f ms",
                 msg.request_id, counts["profile_points"], counts["targets"], len(targets),
                 out.path_length_m, out.timings_ms["total"])

    def _params(self, overrides: dict) -> TargetParams:
        """The config's target parameters with the request's overrides of them."""
        known = {f.name for f in dataclasses.fields(TargetParams)}
        return TargetParams.from_config(self.config.pipeline,
                                        **{k: v for k, v in overrides.items() if k in known})

    def _accumulate(self, msg: m.Profiles, targets: Targets) -> Targets:
        """Auto mode: iteration 0 starts a session's path, later ones are stitched onto it."""
        if not msg.session_id:
            return targets
        with self._lock:
            previous = self._sessions.get(msg.session_id)
            if msg.iteration > 0 and previous is None:
                log.warning("session %s iteration %d without an earlier one: path starts here",
                            msg.session_id, msg.iteration)
            if msg.iteration > 0 and previous is not None:
                targets = stitch_targets(previous, targets)
            self._sessions.pop(msg.session_id, None)
            self._sessions[msg.session_id] = targets
            while len(self._sessions) > MAX_SESSIONS:
                self._sessions.pop(next(iter(self._sessions)))
            return targets


def _factory(bus: Bus, config: Config, _args: argparse.Namespace) -> TargetsService:
    return TargetsService(bus, config)


def main(argv: list[str] | None = None) -> int:
    return service_main("targets", _factory, argv,
                        description="profiles -> inspection targets (Algorithm 2)")
