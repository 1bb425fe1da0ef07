"""Every Zenoh key expression surfpath uses, under one configurable prefix.

| key (after the prefix)          | message           | who writes      | kind             |
|---------------------------------|-------------------|-----------------|------------------|
| camera/<id>/frame               | RgbdFrame         | camera          | stream (drops)   |
| camera/<id>/info                | CameraInfo        | camera          | stream           |
| camera/<id>/frames              | RgbdFrame replies | camera          | query: N frames  |
| robot/joint_state               | JointState        | motion          | stream (100 Hz)  |
| sampler/capture                 | CaptureRequest    | session         | command          |
| sampler/cloud                   | PointCloud        | sampler         | result           |
| sampler/frame                   | RgbdFrame         | sampler         | frames it merged |
| profiler/request                | ProfileRequest    | session         | command          |
| profiler/clusters               | Clusters          | profiler        | result           |
| profiler/profiles               | Profiles          | profiler        | result           |
| debug/<stage>                   | PointCloud        | sampler/profiler| debug stages     |
| targets/targets                 | InspectionTargets | targets         | result           |
| motion/ik                       | InspectionTargets -> MotionPlan | motion | query     |
| motion/plan                     | MotionPlan        | motion          | result           |
| motion/command                  | MotionCommand     | session         | command          |
| motion/result                   | MotionResult      | motion          | result           |
| session/command                 | SessionCommand    | CLI             | command          |
| session/status                  | SessionStatus     | session         | result           |
| session/shot                    | Shot              | session         | result per target|
| session/coverage                | CoverageMap       | session         | result           |
| error                           | ErrorReport       | any service     | report           |
| alive/<service>/<instance>      | liveliness token  | every service   | liveliness       |
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from common import messages as m

# Key suffix pattern -> message type, for recorder, replay and viewer. `*` is one chunk.
KEY_TYPES: tuple[tuple[str, type[m.Message]], ...] = (
    ("camera/*/frame", m.RgbdFrame),
    ("camera/*/info", m.CameraInfo),
    ("robot/joint_state", m.JointState),
    ("sampler/capture", m.CaptureRequest),
    ("sampler/cloud", m.PointCloud),
    ("sampler/frame", m.RgbdFrame),
    ("profiler/request", m.ProfileRequest),
    ("profiler/clusters", m.Clusters),
    ("profiler/profiles", m.Profiles),
    ("debug/*", m.PointCloud),
    ("targets/targets", m.InspectionTargets),
    ("motion/plan", m.MotionPlan),
    ("motion/command", m.MotionCommand),
    ("motion/result", m.MotionResult),
    ("session/command", m.SessionCommand),
    ("session/status", m.SessionStatus),
    ("session/shot", m.Shot),
    ("session/coverage", m.CoverageMap),
    ("error", m.ErrorReport),
)


# per message on every key the recorder and the payload limit see: the matching was a
# tenth of the recorder's time under a flood of requests. Bounded: keys can be anything.
@functools.lru_cache(maxsize=4096)
def _suffix_type(suffix: str) -> type[m.Message] | None:
    for pattern, cls in KEY_TYPES:
        if _matches(pattern, suffix):
            return cls
    return None


def _matches(pattern: str, suffix: str) -> bool:
    want, got = pattern.split("/"), suffix.split("/")
    return len(want) == len(got) and all(w in ("*", g) for w, g in zip(want, got))


@dataclass(frozen=True)
class Keys:
    prefix: str = "surfpath"

    def _k(self, *parts: str) -> str:
        return "/".join((self.prefix, *parts))

    def camera_frame(self, camera_id: str = "*") -> str:
        return self._k("camera", camera_id, "frame")

    def camera_info(self, camera_id: str = "*") -> str:
        return self._k("camera", camera_id, "info")

    def camera_frames_query(self, camera_id: str) -> str:
        return self._k("camera", camera_id, "frames")

    @property
    def joint_state(self) -> str:
        return self._k("robot", "joint_state")

    @property
    def capture(self) -> str:
        return self._k("sampler", "capture")

    @property
    def cloud(self) -> str:
        return self._k("sampler", "cloud")

    @property
    def sampler_frame(self) -> str:
        """The frames a capture used, republished by the sampler so that a recording holds
        the exact inputs of every capture."""
        return self._k("sampler", "frame")

    @property
    def profile_request(self) -> str:
        return self._k("profiler", "request")

    @property
    def clusters(self) -> str:
        return self._k("profiler", "clusters")

    @property
    def profiles(self) -> str:
        return self._k("profiler", "profiles")

    def debug(self, stage: str = "*") -> str:
        return self._k("debug", stage)

    @property
    def targets(self) -> str:
        return self._k("targets", "targets")

    @property
    def ik_query(self) -> str:
        return self._k("motion", "ik")

    @property
    def motion_plan(self) -> str:
        return self._k("motion", "plan")

    @property
    def motion_command(self) -> str:
        return self._k("motion", "command")

    @property
    def motion_result(self) -> str:
        return self._k("motion", "result")

    @property
    def session_command(self) -> str:
        return self._k("session", "command")

    @property
    def session_status(self) -> str:
        return self._k("session", "status")

    @property
    def shot(self) -> str:
        return self._k("session", "shot")

    @property
    def coverage(self) -> str:
        return self._k("session", "coverage")

    @property
    def error(self) -> str:
        return self._k("error")

    def alive(self, service: str = "*", instance: str = "*") -> str:
        """A service process's token; `instance` tells a restarted process from the one
        before it, and from the same one re-announced after a router restart."""
        return self._k("alive", service, instance)

    @property
    def everything(self) -> str:
        return self._k("**")

    def message_type(self, key: str) -> type[m.Message] | None:
        """The message type carried on a concrete key, or None for a key not ours."""
        if not key.startswith(self.prefix + "/"):
            return None
        return _suffix_type(key[len(self.prefix) + 1:])
