"""A recording read back as the steps of its inspections: each step's inputs and outputs.

A capture step is a `sampler/capture` request, the frames the sampler merged for it
(`sampler/frame`), its cloud, its clusters and the errors reported for it; a survey's
view (a capture of role "view": its cloud, no clusters) and fusion (role "fuse": the
profiler's fused cloud and its clusters, no frames) are capture steps too. Each
`profiler/request` for that capture is a profile step: the request, its profiles, the
targets made from them and the IK plan of those targets (`motion/plan`, the reply to
the session's `motion/ik` query), with the arm's joint state the IK started from (the
last `robot/joint_state` before the plan). Outputs are matched to requests by request
id (see `read_steps`).

A recording from a killed recorder ends at its last complete chunk: the steps it cuts
keep what was recorded (`recorded_outputs` tells whether anything is). A recording
made before the sampler recorded its frames lacks the inputs of every capture
(`missing_inputs`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import messages as m
from common.keys import Keys
from services.recorder.replay import RecordingReader, decode_recorded

# A capture's own cloud, by its role: merged (a capture), survey_view (a survey view's
# voxel means), fused (a survey's fusion, made by the profiler); not the debug stages'.
CAPTURE_CLOUDS = ("merged", "survey_view", "fused")


@dataclass
class ProfileStep:
    request: m.ProfileRequest
    profiles: m.Profiles | None = None
    targets: m.InspectionTargets | None = None
    plan: m.MotionPlan | None = None
    seed: np.ndarray | None = None  # joint positions the IK started from

    @property
    def ik_start(self) -> int:
        """Index of the first target the IK query held (auto mode checks only the targets
        an iteration adds to the stitched path)."""
        if self.targets is None or self.plan is None:
            return 0
        return len(self.targets.camera_poses) - len(self.plan.q)


@dataclass
class CaptureStep:
    request: m.CaptureRequest
    frames: list[bytes] = field(default_factory=list)  # sampler/frame payloads, in order
    cloud: m.PointCloud | None = None
    clusters: m.Clusters | None = None
    profiles: list[ProfileStep] = field(default_factory=list)
    errors: list[m.ErrorReport] = field(default_factory=list)
    # Profiles on file without their request: a file cut after the profiles and before
    # the request the recorder got later. They cannot be asked for again.
    unrequested: list[m.Profiles] = field(default_factory=list)

    @property
    def request_id(self) -> str:
        return self.request.request_id

    @property
    def recorded_outputs(self) -> bool:
        """Whether anything the capture led to is on file (a cut-off capture has none)."""
        return (self.cloud is not None or self.clusters is not None or bool(self.unrequested)
                or any(p.profiles is not None for p in self.profiles))

    def missing_inputs(self, keys: Keys) -> str:
        """What the recording lacks to run this capture again; "" when nothing (a fusion
        takes no frames: its inputs are the captures before it)."""
        if (self.request.role == "fuse" or len(self.frames) >= self.request.samples
                or not self.recorded_outputs):
            return ""
        return (f"the frames the sampler merged ({keys.sampler_frame}): {len(self.frames)} of "
                f"{self.request.samples} recorded (a recording made before surfpath recorded "
                "them, or the recorder stopped during the capture)")


@dataclass
class RecordedSession:
    path: Path
    captures: list[CaptureStep]
    messages: int
    truncated: bool
    truncation_reason: str
    scene: str | None  # from a recorded session command, when one names it


@dataclass
class _ByRequest:
    """Everything recorded for one request id, each kind in its recorded order."""
    request: m.CaptureRequest | None = None
    frames: list[bytes] = field(default_factory=list)
    clouds: list[m.PointCloud] = field(default_factory=list)
    clusters: list[m.Clusters] = field(default_factory=list)
    requests: list[m.ProfileRequest] = field(default_factory=list)
    profiles: list[m.Profiles] = field(default_factory=list)
    targets: list[m.InspectionTargets] = field(default_factory=list)
    plans: list[tuple[m.MotionPlan, np.ndarray | None]] = field(default_factory=list)
    errors: list[m.ErrorReport] = field(default_factory=list)


def read_steps(path: str | Path, keys: Keys = Keys()) -> RecordedSession:
    """Every capture of a recording with its profile steps, in recorded order.

    The recorder writes messages as they reach it: those of one service in the order it
    sent them, but not those of different services (a profile request may be on file
    after the profiles it led to). So each kind is collected per request id and matched
    by its index: the k-th profiles answer the k-th request of that id, the k-th targets
    are made from the k-th profiles, the k-th plan checks the k-th targets (profiles
    beyond the last request are kept as `unrequested`). A profile request belongs to the
    capture it names (`ProfileRequest.capture`: a survey's views are asked under an id of
    their own), its answers to its own id. Joint states and plans
    both come from the motion service, so the last joint state before a plan is the one
    its IK started from."""
    k = keys
    kinds = {k.capture: "request", k.cloud: "clouds", k.clusters: "clusters",
             k.profile_request: "requests", k.profiles: "profiles", k.targets: "targets",
             k.error: "errors"}
    reader = RecordingReader(path)
    found: dict[str, _ByRequest] = {}
    order: list[str] = []  # request ids of the captures, in recorded order
    joints: np.ndarray | None = None
    scene: str | None = None
    for msg in reader:
        if msg.key == k.joint_state:
            joints = decode_recorded(msg, k).position
            continue
        if msg.key == k.sampler_frame:
            rid = m.RgbdFrame.decode(msg.payload).request_id
            found.setdefault(rid, _ByRequest()).frames.append(msg.payload)
            continue
        if msg.key not in kinds and msg.key not in (k.motion_plan, k.session_command):
            continue
        item = decode_recorded(msg, k)
        if isinstance(item, m.SessionCommand):
            scene = str(item.args["scene"]) if item.args.get("scene") else scene
            continue
        if isinstance(item, m.ErrorReport):  # one report may answer several requests
            for rid in item.answers:
                found.setdefault(rid, _ByRequest()).errors.append(item)
            continue
        if isinstance(item, m.ProfileRequest):
            found.setdefault(item.capture, _ByRequest()).requests.append(item)
            continue
        entry = found.setdefault(item.request_id, _ByRequest())
        if isinstance(item, m.MotionPlan):
            entry.plans.append((item, joints))
        elif isinstance(item, m.CaptureRequest):
            if entry.request is None:  # a request sent again is the same capture
                entry.request = item
                order.append(item.request_id)
        elif not isinstance(item, m.PointCloud) or item.label in CAPTURE_CLOUDS:
            getattr(entry, kinds[msg.key]).append(item)
    captures = [_step(rid, found) for rid in order]
    return RecordedSession(Path(path), captures, reader.messages, reader.truncated,
                           reader.truncation_reason, scene)


def _step(rid: str, found: dict[str, _ByRequest]) -> CaptureStep:
    entry = found[rid]
    # Clusters after the first were made again for a profile request's overrides.
    step = CaptureStep(entry.request, entry.frames, _first(entry.clouds),
                       _first(entry.clusters), errors=entry.errors)
    asked: dict[str, int] = {}  # requests so far per answer id
    for request in entry.requests:
        i = asked.get(request.request_id, 0)
        asked[request.request_id] = i + 1
        answers = found.get(request.request_id, _ByRequest())
        ps = ProfileStep(request, _at(answers.profiles, i))
        if ps.profiles is not None:
            ps.targets = _at(answers.targets, i)
        if ps.targets is not None and i < len(answers.plans):
            ps.plan, ps.seed = answers.plans[i]
        step.profiles.append(ps)
    step.unrequested = entry.profiles[asked.get(rid, 0):]
    return step


def _first(items: list):
    return items[0] if items else None


def _at(items: list, i: int):
    return items[i] if i < len(items) else None
