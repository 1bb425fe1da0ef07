"""The one surfpath configuration: every parameter, its default, its type and its range.

Defaults are the original's (`original-config.ini`; its `tgt_coord_samples` is left out:
the original read it but its repeated target sampling was switched off, and the thesis'
Algorithm 2 has no such step); `surfpath.toml` at the top of the
repository lists them all and is what users copy and edit. A config file may set any
subset. Loading fails at start-up, naming the key, on an unknown key, a wrong type or
a value out of range. Overrides, strongest last: the file (`--config` or
`SURFPATH_CONFIG`), environment variables `SURFPATH__SECTION__KEY=value`, and command-
line `--set section.key=value`. Values in overrides are parsed as TOML literals
(`0.02`, `true`, `"text"`, `[1, 2]`); anything else is taken as a string.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from common.camera import CAMERA_MODELS, DISTORTION_MODELS

if typing.TYPE_CHECKING:
    from _typeshed import DataclassInstance

ENV_PREFIX = "SURFPATH__"
T = TypeVar("T", bound="DataclassInstance")
ENV_CONFIG_FILE = "SURFPATH_CONFIG"


class ConfigError(ValueError):
    """A configuration value that is unknown, of the wrong type, or out of range."""


def param(default: Any, *, lo: float | None = None, hi: float | None = None,
          choices: tuple[Any, ...] | None = None, doc: str = "") -> Any:
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class PipelineConfig:
    """The thesis' parameters (Settings section of the original), plus the fixed ones."""

    samples: int = param(1, lo=1, hi=100, doc="s: frames sampled per capture")
    spacing: float = param(0.01, lo=0.001, hi=0.2, doc="voxel size and profile slice width (m)")
    offset_y: float = param(0.13, lo=0.0, hi=2.0, doc="crop from the far y edge (robot shadow, m)")
    offset_z: float = param(0.0, lo=0.0, hi=2.0, doc="crop from the far z edge (m)")
    trim_base: float = param(0.05, lo=0.0, hi=1.0,
                             doc="drop points this close to the ground (m); with the plane "
                                 "fit, an object's foot joined to what stands higher stays")
    ground_removal: str = param("plane", choices=("plane", "height"),
                                doc="ground: the support plane fitted to the cloud, or the "
                                    "original's fixed height z = trim_base")
    manual_offset: float = param(0.0, lo=-1.0, hi=1.0, doc="extra depth truncation margin (m)")
    depth_trunc: float = param(1.0, lo=0.2, hi=10.0, doc="depth truncation before cropping (m)")
    cluster_centered: bool = param(True, doc="select the cluster nearest the view centre")
    cluster_idx: int = param(0, lo=0, doc="cluster to select when not centred")
    cluster_discard: int = param(20, lo=0, doc="drop clusters with at most this many points")
    eps: float = param(0.05, lo=0.001, hi=1.0, doc="DBSCAN neighbourhood radius (m)")
    min_points: int = param(10, lo=1, doc="DBSCAN core point count")
    normal_radius: float = param(0.06, lo=0.001, hi=1.0, doc="normal estimation radius (m)")
    normal_max_nn: int = param(100, lo=3, hi=500,
                               doc="normal estimation neighbours (the original: 30)")
    normal_fit: str = param("quadric", choices=("plane", "quadric"),
                            doc="local surface fit for normals: plane (the original's PCA) "
                                "or quadric (follows curvature)")
    cluster_trim: float = param(0.0, lo=0.0, hi=1.0, doc="shrink each profile at both ends (m)")
    profile_mode: str = param("centre-x", doc="default profile mode")
    tgt_final_trim: float = param(0.0, lo=-1.0, hi=2.0, doc="drop targets whose z is below (m)")
    tgt_reverse: bool = param(True, doc="reverse the target order")
    tgt_preview: bool = param(True, doc="show targets before moving")
    z_offset: float = param(0.25, lo=0.05, hi=2.0, doc="standoff from the surface (m)")
    coord_skip: int = param(2, lo=0, hi=100, doc="keep every (coord_skip+1)-th target")
    strategy: str = param("profiles", choices=("profiles", "views"),
                          doc="targets: profiles (Algorithm 2, along every profile) or views "
                              "(the fewest views that inspect the profiled surface under "
                              "[inspection], ordered for a short tour)")
    views_overlap: float = param(0.2, lo=0.0, hi=0.9,
                                 doc="views: share of a view's used image width and height "
                                     "shared with its neighbours")
    views_grid: float = param(0.04, lo=0.005, hi=1.0,
                              doc="views: candidates besides the profile targets, one per "
                                  "cube of this size on the surface (m)")
    tgt_motion_delay: float = param(0.0, lo=0.0, hi=60.0, doc="dwell at each target (s)")
    tgt_save: bool = param(True, doc="save the path after the run")
    debug: bool = param(False, doc="publish every stage's intermediate cloud")


@dataclass
class NoiseConfig:
    enabled: bool = param(True)
    seed: int = param(0, lo=0)
    depth_noise: bool = param(True, doc="Gaussian depth noise of depth_model's sigma")
    depth_model: str = param("ahn", choices=("ahn", "intel"), doc="per-pixel sigma: ahn "
                             "(Ahn et al. 2019, measured on a D435: sigma_c0_m + sigma_c1 z "
                             "+ sigma_c2_per_m z^2 + sigma_incidence z^1.5 theta / "
                             "(pi/2 - theta)^2, z in m, theta the incidence) or intel "
                             "(z^2 * subpixel / (f * baseline), head-on)")
    sigma_c0_m: float = param(0.001063, lo=0.0, hi=0.1, doc="ahn: constant term (m)")
    sigma_c1: float = param(0.0007278, lo=0.0, hi=0.1, doc="ahn: term in z (m per m)")
    sigma_c2_per_m: float = param(0.003949, lo=0.0, hi=1.0, doc="ahn: term in z^2 (1/m)")
    sigma_incidence: float = param(0.022, lo=0.0, hi=1.0,
                                   doc="ahn: incidence term in z^1.5 theta / (pi/2 - theta)^2 "
                                   "(m^-0.5)")
    sigma_max_incidence_deg: float = param(70.0, lo=0.0, hi=89.0,
                                           doc="ahn: incidence beyond which the incidence term "
                                           "is held (it diverges at 90 deg)")
    subpixel: float = param(0.08, lo=0.0, hi=2.0, doc="intel: stereo subpixel error (px)")
    baseline_m: float = param(0.050, lo=0.001, hi=1.0, doc="intel: stereo baseline (m)")
    correlation_px: float = param(2.0, lo=0.0, hi=50.0,
                                  doc="spatial correlation of the noise: sigma of the Gaussian "
                                  "that low-passes white noise, as stereo matching windows do "
                                  "(px); 0: white")
    edge_dropout: bool = param(True, doc="no return at depth discontinuities")
    edge_jump_m: float = param(0.03, lo=0.001, hi=1.0,
                               doc="neighbour depth jump that makes a discontinuity")
    flying_fraction: float = param(0.5, lo=0.0, hi=1.0,
                                   doc="share of the pixels at a discontinuity that return a "
                                   "depth between its near and far side (flying pixels)")
    grazing_dropout: bool = param(True, doc="no return at grazing incidence")
    grazing_angle_deg: float = param(80.0, lo=0.0, hi=90.0)
    speckle_fraction: float = param(0.005, lo=0.0, hi=1.0, doc="random dropouts")
    quantise_mm: float = param(1.0, lo=0.0, hi=100.0)
    strobe: bool = param(False, doc="ambient strobe light (the thesis' experiment)")
    strobe_hz: float = param(3.0, lo=0.01, hi=100.0)
    strobe_duty: float = param(0.5, lo=0.0, hi=1.0)
    strobe_drop_fraction: float = param(0.3, lo=0.0, hi=1.0, doc="lit pixels that drop")
    strobe_noise_gain: float = param(3.0, lo=1.0, hi=100.0, doc="noise factor on lit pixels")
    strobe_lit_fraction: float = param(0.5, lo=0.0, hi=1.0, doc="share of the image it lights")


@dataclass
class CameraConfig:
    camera_id: str = param("d435")
    backend: str = param("sim", choices=("sim", "realsense", "bag"))
    scene: str = param("default", doc="scene file, or the name of a shipped scene")
    model: str = param("d435", choices=tuple(CAMERA_MODELS),
                       doc="intrinsics (common/camera.py): d435, the real D435's colour-"
                       "aligned mode (fx 615 px at 480 rows, 55 deg HFOV at 640x480); thesis, "
                       "the thesis' simulated camera (69.4 deg HFOV)")
    fps: float = param(30.0, lo=0.1, hi=90.0)
    width: int = param(640, lo=16, hi=4096)
    height: int = param(480, lo=16, hi=4096)
    depth_min_m: float = param(0.2, lo=0.0, hi=100.0)
    depth_max_m: float = param(10.0, lo=0.1, hi=100.0)
    bag_file: str = param("", doc="RealSense recording to play back, .bag or .db3 "
                              "(backend bag; surfpath camera record writes one)")
    serial: str = param("", doc="RealSense serial number; empty: the first device")
    sim_mount: list[float] = param([], doc="the mount the simulated camera really has, as "
                                   "robot.camera_mount; frames are still posed with "
                                   "robot.camera_mount, as a real camera's are (a camera to "
                                   "calibrate); empty: robot.camera_mount")
    sim_distortion_model: str = param("none", choices=DISTORTION_MODELS,
                                      doc="the simulated lens' distortion, as librealsense "
                                      "names it; its frames carry it as a device's do")
    sim_distortion: list[float] = param([], doc="k1 k2 p1 p2 k3 of sim_distortion_model")
    noise: NoiseConfig = field(default_factory=NoiseConfig)

    def __post_init__(self) -> None:
        if len(self.sim_mount) not in (0, 6):
            raise ConfigError(f"camera.sim_mount: expected none or 6 numbers [x, y, z, roll, "
                              f"pitch, yaw], got {len(self.sim_mount)}")
        want = 0 if self.sim_distortion_model == "none" else 5
        if len(self.sim_distortion) != want:
            raise ConfigError(f"camera.sim_distortion: expected {want} coefficients for "
                              f"sim_distortion_model {self.sim_distortion_model}, got "
                              f"{len(self.sim_distortion)}")


@dataclass
class SamplerConfig:
    frame_query_timeout_s: float = param(2.0, lo=0.05, hi=60.0,
                                         doc="wait this long for the camera's answer with a "
                                             "capture's frames before taking them from the stream")
    stream_timeout_s: float = param(10.0, lo=0.1, hi=600.0,
                                    doc="wait this long for a capture's frames on the stream")


# The original's D435 mount (common/robot.py DEFAULT_CAMERA_MOUNT, which this must equal).
_CAMERA_MOUNT = [0.0575, -0.0325, -0.035, 0.0, 0.0, 1.5707963267948966]


@dataclass
class RobotConfig:
    model: str = param("panda", choices=("panda", "fr3"),
                       doc="the arm, for IK, collision checks and the camera's kinematics")
    camera_mount: list[float] = param(_CAMERA_MOUNT, doc="the camera's colour optical frame "
                                      "(z out of the lens, x right, y down the image) in the "
                                      "hand frame panda_hand: x y z (m), roll pitch yaw (URDF "
                                      "fixed-axis rpy, rad); default the original's D435 mount; "
                                      "surfpath calibrate hand-eye measures it")

    def __post_init__(self) -> None:
        mount = self.camera_mount
        if len(mount) != 6:
            raise ConfigError(f"robot.camera_mount: expected 6 numbers [x, y, z, roll, pitch, "
                              f"yaw], got {len(mount)}")
        if any(abs(v) > 1.0 for v in mount[:3]):
            raise ConfigError(f"robot.camera_mount: the camera is more than 1 m from the hand "
                              f"({mount[:3]})")
        if any(not abs(v) <= 2 * math.pi for v in mount[3:]):
            raise ConfigError(f"robot.camera_mount: angles must be within +-2 pi rad, got "
                              f"{mount[3:]}")


@dataclass
class MotionConfig:
    backend: str = param("sim", choices=("sim", "franky"),
                         doc="sim: the simulated arm; franky: a Franka arm through franky")
    robot_ip: str = param("", doc="the arm's FCI address (backend franky)")
    position_tolerance_mm: float = param(1.0, lo=0.001, hi=100.0)
    orientation_tolerance_deg: float = param(0.5, lo=0.001, hi=45.0)
    free_roll: bool = param(True, doc="roll about the optical axis left free (fixed roll reaches less)")
    roll_tolerance_deg: float = param(180.0, lo=0.0, hi=180.0)
    max_iterations: int = param(100, lo=1, hi=10000)
    unreachable_policy: str = param("skip", choices=("skip", "abort"))
    check_collisions: bool = param(True)
    joint_state_hz: float = param(100.0, lo=1.0, hi=1000.0)
    velocity_scale: float = param(0.5, lo=0.01, hi=1.0, doc="share of the joint velocity limits")
    acceleration_scale: float = param(0.5, lo=0.01, hi=1.0)
    sim_speed: float = param(1.0, lo=0.1, hi=100.0, doc="simulated execution speed-up")

    def __post_init__(self) -> None:
        if self.backend == "franky" and not self.robot_ip:
            raise ConfigError("motion.robot_ip: the franky backend needs the arm's address")


@dataclass
class RecorderConfig:
    directory: str = param("recordings")
    # lz4: a quarter of a core for the 30 fps frames where zstd took half, files 1.6x larger
    compression: str = param("lz4", choices=("zstd", "lz4", "none"))
    chunk_size: int = param(1 << 20, lo=1024)
    flush_interval_s: float = param(0.5, lo=0.05, hi=1.0)
    rotate_mb: float = param(2048.0, lo=1.0)
    rotate_s: float = param(0.0, lo=0.0, doc="0: never rotate by duration")
    keys: list[str] = param(["**"], doc="key expressions under the prefix to record")
    backlog_mb: float = param(256.0, lo=0.0, doc="memory for messages (not frames) held "
                              "while the disk cannot be written")


@dataclass
class TlsConfig:
    enabled: bool = param(False)
    root_ca_certificate: str = param("")
    listen_certificate: str = param("")
    listen_private_key: str = param("")


@dataclass
class AuthConfig:
    user: str = param("", doc="user name this service authenticates with (empty: none)")
    password: str = param("")
    dictionary_file: str = param("", doc="user:password lines accepted from others")


@dataclass
class AccessControlConfig:
    enabled: bool = param(False, doc="deny commands except from the subjects below")
    allowed_usernames: list[str] = param([], doc="authenticated users that may send commands")
    allowed_interfaces: list[str] = param([], doc="network interfaces whose peers may")
    allowed_cert_common_names: list[str] = param([], doc="TLS certificate names that may")


@dataclass
class BusConfig:
    prefix: str = param("surfpath")
    mode: str = param("peer", choices=("peer", "client", "router"))
    listen: list[str] = param(["tcp/127.0.0.1:0"], doc="endpoints this service listens on")
    connect: list[str] = param(["tcp/127.0.0.1:7447"], doc="endpoints to connect to")
    router_listen: list[str] = param(["tcp/127.0.0.1:7447"], doc="where the bus router listens")
    multicast_scouting: bool = param(False)
    tls: TlsConfig = field(default_factory=TlsConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    access_control: AccessControlConfig = field(default_factory=AccessControlConfig)


@dataclass
class SessionConfig:
    start_pose: str = param("down_med")
    step_timeout_s: float = param(30.0, lo=0.5, hi=3600.0)
    auto_iterations: int = param(3, lo=1, hi=100)
    auto_step_m: float = param(0.15, lo=0.0, hi=2.0, doc="move along the object per iteration")
    paths_directory: str = param("recordings/paths")


@dataclass
class AdmissionConfig:
    """How many requests a service takes on one command key before refusing (busy), and
    the largest capture it accepts, which bounds the size of every cloud-sized message."""

    queue: int = param(16, lo=1, hi=10000, doc="requests waiting per command key, over all senders")
    per_sender: int = param(8, lo=1, hi=10000, doc="requests one sender may have waiting per key")
    captures_per_sender: int = param(1, lo=1, hi=10000, doc="captures one sender may have "
                                     "waiting (each takes the camera for its frames)")
    max_samples: int = param(30, lo=1, hi=100, doc="frames one capture may ask for; bounds the "
                             "accepted size of clouds, profiles and targets")


@dataclass
class InspectionConfig:
    """What counts as inspected: a surface point seen in a shot under all three limits.
    The scorer (`surfpath eval`) and the coverage figures use these values."""

    max_incidence_deg: float = param(30.0, lo=0.0, hi=89.0,
                                     doc="largest angle between the view ray and the normal")
    range_window_m: float = param(0.05, lo=0.0, hi=1.0,
                                  doc="seen at a distance within z_offset +- this (m)")
    image_fraction: float = param(1.0, lo=0.05, hi=1.0,
                                  doc="central part of each image used, per side (1: all)")


@dataclass
class ShotsConfig:
    """The inspection images: at every executed target the arm settles and the camera
    takes a shot, written to an inspection folder per session."""

    enabled: bool = param(True, doc="a shot at every executed target (false: the plan runs "
                          "as one motion, without stopping to take pictures)")
    settle_velocity_rad_s: float = param(0.01, lo=0.0, hi=1.0,
                                         doc="the arm is settled when no joint moves faster")
    settle_timeout_s: float = param(1.0, lo=0.0, hi=60.0,
                                    doc="wait this long for the arm to settle at a target")
    frame_timeout_s: float = param(2.0, lo=0.05, hi=60.0,
                                   doc="wait this long for a frame of the settled arm")
    pose_tolerance_mm: float = param(0.2, lo=0.01, hi=100.0,
                                     doc="a frame posed further than this from the settled "
                                     "joints' forward kinematics was taken before they settled")
    directory: str = param("recordings/inspections",
                           doc="inspection folders, one per session: <name>/shots/")
    execution: str = param("stops", choices=("stops", "sweep"),
                           doc="stops: the arm stops and settles at every target for its "
                           "shot; sweep: each profile is one continuous motion through its "
                           "targets, the shot the camera frame nearest each target's passing "
                           "(motion.backend sim only)")
    max_blur_px: float = param(1.0, lo=0.05, hi=100.0,
                               doc="sweep: the camera moves slowly enough that the image "
                               "smears at most this much during one exposure (px)")
    exposure_ms: float = param(5.0, lo=0.01, hi=1000.0,
                               doc="sweep: the exposure the blur is judged at (ms)")


@dataclass
class SurveyConfig:
    """The survey: after the first capture the camera visits a few views close to and
    square to the object's surface, captures at each, and the profiles are cut from the
    fused cloud (services/sampler/survey.py): the first view's grazing depth noise does not
    tilt the targets."""

    enabled: bool = param(True, doc="survey the object before profiling it")
    standoff: float = param(0.3, lo=0.1, hi=2.0,
                            doc="distance of the survey views from the surface (m)")
    max_views: int = param(150, lo=1, hi=512,
                           doc="survey no more views than this (the first in tour order)")
    passes: int = param(2, lo=1, hi=4,
                        doc="survey rounds: each plans its views on the cloud the last one "
                            "fused, and takes those not already taken")


@dataclass
class StartPose:
    pose: list[float]  # x y z qx qy qz qw of the TCP in the base frame
    joints: list[float]  # panda_joint1..7 (rad)


def _start_poses() -> dict[str, StartPose]:
    # The original's Init_Pose section, verbatim.
    raw = {
        "front_low": (
            [0.397980905857042, 0.027217939895356813, 0.18229966557867178, 0.719466879923975, -0.024833366401559, 0.6938126371395357, 0.019358128812197253],
            [-0.03308832927721994, -0.03018116998842668, 0.2330358247909432, -3.067160927725503, -2.877206619976536, 1.7093383191263651, -2.3699487627687947]),
        "front_med": (
            [0.40482032529532164, 0.026194852526629283, 0.39109200963985485, 0.7260836395583325, -0.022024302679397548, 0.6869470017604175, 0.020525477572626547],
            [-2.85595247676397, 0.8446004103871667, 2.8969771730651814, -2.935194399235205, -2.7707237618641196, 2.598331237598268, -2.8520272715670796]),
        "down_med": (
            [0.3057885688125996, 1.3924967197681087e-05, 0.4832398935268236, 0.9999795762494257, 0.0001837540182692045, -0.0063807165029802415, 0.0003158724238107869],
            [0.00015612302097078867, -0.7820471788872219, 0.00021312723955091428, -2.3608742714695437, -0.00048321686683028275, 1.5660659497089506, 0.7853428543922201]),
        "down_high": (
            [0.4073103269798378, -1.4228208118709305e-05, 0.7305284183578298, 0.9999928346346129, -0.00048259177856538034, -0.003741879327895847, 0.00031003822734821697],
            [-0.0004353885679213576, -0.09060550395190248, 0.0006182921638773209, -1.0642032332881817, -0.0006107609171950301, 0.9526048542598877, 0.7866203388740391]),
        "right_extended_low": (
            [0.303905123995592, 0.432574462138798, 0.14745536781503069, 0.49793866097971806, -0.5190453811419719, 0.5022512997938495, 0.4799923062636517],
            [-1.3627551805652836, -1.665272628644563, 1.8213776531030774, -0.9998667790998539, 0.23454549403950065, 0.8435528353614163, 2.7865978631457864]),
        "right_extended_med": (
            [0.2946072656492903, 0.42412609694782166, 0.3812023180158996, 0.5004812310890651, -0.5145842693664336, 0.500097519321071, 0.48438005555255736],
            [-1.2149762059636426, -1.4147605703375774, 1.630446034507517, -1.220881668558492, -0.12494140705733248, 0.8627764897864765, 2.414921812055187]),
        "right_origin_low": (
            [0.304617061088216, 0.010824979104373134, 0.13103384627481848, 0.5000567302260833, -0.5176586342440617, 0.5011957042311564, 0.4803911645819538],
            [-0.8306507813405739, -1.6702893075232446, 2.0899260568853126, -2.583962115788799, 0.4729478447971518, 1.9204627252998598, 2.5709161872287396]),
        "right_origin_med": (
            [0.2950873959916672, 0.0022689810690858375, 0.35247625585972037, 0.5000080875838175, -0.517773630947132, 0.4994838572729616, 0.4820977657802621],
            [-0.7394367859002831, -1.7502600075394135, 1.545832156050504, -2.7715569703412393, 0.1468177821017873, 1.9215750098383229, 2.189953048092672]),
        "left_extended_low": (
            [0.31155232781852343, -0.4086689597065088, 0.13700900414256567, -0.5010520177929303, -0.50991813124275, -0.48424832821784847, 0.5044144441961924],
            [1.4792665598288135, -1.3786874126536794, -2.2556703813351007, -1.1207441668097236, 0.06761726972025528, 0.9208591206339669, -1.436089059953261]),
        "left_extended_med": (
            [0.31388297259319375, -0.4034255830492924, 0.3812481778815888, -0.5007903951112147, -0.5087092508711633, -0.48435410833506043, 0.5057914352590425],
            [1.3489994479032257, -1.0385404174043078, -2.0826207583573364, -1.2522584530530603, 0.4164006949380532, 0.807743989710545, -1.132394918608119]),
        "left_origin_low": (
            [0.30019161622355806, -0.008566905843574349, 0.13068973171451095, -0.5008108668868128, -0.5113460029542676, -0.4841846837677913, 0.5032682514081904],
            [1.1857468951962424, -1.0613242297651801, -2.0859292543370067, -2.593607189178292, 0.18790388228584032, 1.9826879664409294, -1.5356077559260912]),
        "left_origin_med": (
            [0.3022296225047282, -0.0016561879639682836, 0.3924491069637494, -0.5001942516935315, -0.511437879038984, -0.4833357967164821, 0.5046023326039006],
            [0.6729239245732437, -1.070449681957646, -1.2528592387187087, -2.6905143631133868, 0.5376461765737943, 1.757936868031745, -1.0937173345324362]),
    }  # fmt: skip
    return {name: StartPose(pose=list(p), joints=list(j)) for name, (p, j) in raw.items()}


@dataclass
class Config:
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    session: SessionConfig = field(default_factory=SessionConfig)
    admission: AdmissionConfig = field(default_factory=AdmissionConfig)
    inspection: InspectionConfig = field(default_factory=InspectionConfig)
    shots: ShotsConfig = field(default_factory=ShotsConfig)
    survey: SurveyConfig = field(default_factory=SurveyConfig)
    start_poses: dict[str, StartPose] = field(default_factory=_start_poses)

    def __post_init__(self) -> None:
        if self.session.start_pose not in self.start_poses:
            raise ConfigError(
                f"session.start_pose: {self.session.start_pose!r} is not one of "
                f"{', '.join(sorted(self.start_poses))}"
            )
        for name, pose in self.start_poses.items():
            if len(pose.pose) != 7 or len(pose.joints) != 7:
                raise ConfigError(f"start_poses.{name}: pose and joints need 7 values each")
        if self.pipeline.samples > self.admission.max_samples:
            raise ConfigError(f"pipeline.samples: {self.pipeline.samples} is above "
                              f"admission.max_samples ({self.admission.max_samples})")
        if self.shots.execution == "sweep" and self.motion.backend != "sim":
            # franky follows its own rest-to-rest moves; a sweep is timed by the motion
            # service and played by the simulated arm only
            raise ConfigError(f"shots.execution: sweep needs motion.backend sim, not "
                              f"{self.motion.backend!r}")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None,
                env: Mapping[str, str] | None = None) -> Config:
    """Read a config file (or none), then environment and command-line overrides."""
    env = os.environ if env is None else env
    data: dict[str, Any] = {}
    path = path or env.get(ENV_CONFIG_FILE) or None
    if path:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: {exc}") from None
    for name, value in sorted(env.items()):
        if name.startswith(ENV_PREFIX):
            dotted = name[len(ENV_PREFIX):].lower().replace("__", ".")
            _set_dotted(data, dotted, _parse_literal(value), f"environment {name}")
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        dotted, value = item.split("=", 1)
        _set_dotted(data, dotted.strip(), _parse_literal(value.strip()), f"--set {item}")
    return build(Config, data, "")


def _parse_literal(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _set_dotted(data: dict[str, Any], dotted: str, value: Any, origin: str) -> None:
    parts = dotted.split(".")
    if not all(parts):
        raise ConfigError(f"{origin}: {dotted!r} is not a dotted key")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{origin}: {dotted!r} goes through a value that is not a section")
    node[parts[-1]] = value


def build(cls: type[T], data: Any, where: str) -> T:
    """Build dataclass `cls` from a dict, checking every key, type and range."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"unknown key {key!r} (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in data.items():
        key = f"{where}.{name}" if where else name
        kwargs[name] = _check(key, value, hints[name], fields[name].metadata)
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where or 'config'}: {exc}") from None


def _check(key: str, value: Any, hint: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return build(hint, value, key)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table")
        item_type = typing.get_args(hint)[1]
        defaults = _start_poses() if key == "start_poses" else {}
        merged = {**defaults}
        for name, item in value.items():
            merged[name] = _check(f"{key}.{name}", item, item_type, {})
        return merged
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        item_type = typing.get_args(hint)[0]
        return [_check(f"{key}[{i}]", v, item_type, {}) for i, v in enumerate(value)]
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
    elif hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
    elif hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if lo is not None and value < lo:
        raise ConfigError(f"{key}: {value!r} is below the minimum {lo}")
    if hi is not None and value > hi:
        raise ConfigError(f"{key}: {value!r} is above the maximum {hi}")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, choices))}")
    return value


def to_dict(cfg: Any) -> Any:
    return dataclasses.asdict(cfg)


def add_config_args(parser: Any) -> None:
    """The --config / --set flags every surfpath command takes."""
    parser.add_argument("--config", metavar="FILE", help="surfpath TOML config file")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override one config value")


def config_from_args(args: Any) -> Config:
    return load_config(getattr(args, "config", None), getattr(args, "overrides", []))
