"""Message contracts: round trips, JSON Schemas, and rejection of corrupted payloads."""

from __future__ import annotations

import jsonschema
import msgpack
import numpy as np
import pytest

from common import messages as m

RNG = np.random.default_rng(7)


def _poses(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return np.hstack([RNG.normal(size=(n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)])


def samples() -> list[m.Message]:
    """One realistic instance of every message type."""
    n = 5
    return [
        m.RgbdFrame(camera_id="d435", seq=3, stamp=1.5, width=8, height=6, K=np.eye(3),
                    depth=RNG.integers(0, 4000, (6, 8), dtype=np.uint16), depth_scale=0.001,
                    color=RNG.integers(0, 255, (6, 8, 3), dtype=np.uint8),
                    T_world_camera=np.eye(4), distortion_model="inverse_brown_conrady",
                    distortion=RNG.normal(0.0, 0.05, 5)),
        m.CameraInfo(camera_id="d435", model="sim", width=640, height=480, K=np.eye(3),
                     depth_scale=0.001, fps=30.0, depth_min_m=0.2, depth_max_m=10.0,
                     T_hand_camera=np.eye(4)),
        m.JointState(seq=1, names=[f"j{i}" for i in range(7)], position=np.zeros(7),
                     velocity=np.ones(7), moving=True),
        m.CaptureRequest(request_id="r1", samples=5),
        m.PointCloud(request_id="r1", points=RNG.normal(size=(n, 3)).astype(np.float32),
                     normals=RNG.normal(size=(n, 3)).astype(np.float32),
                     viewpoint=np.zeros(3), sample_counts=[10, 11], kept_samples=[0],
                     timings_ms={"merge": 1.5}),
        m.ProfileRequest(request_id="r1", mode="specific-x:1,2", cluster_ids=[0, 2],
                         parameters={"spacing": 0.02, "flag": True, "ids": [1, 2]}),
        m.Clusters(request_id="r1", points=np.zeros((n, 3), np.float32),
                   normals=np.zeros((n, 3), np.float32), labels=np.array([0, 0, 1, -1, 1]),
                   ids=np.array([0, 1]), sizes=np.array([2, 2]), centroids=np.zeros((2, 3)),
                   extents=np.ones((2, 3)), selected=[0], viewpoint=np.zeros(3)),
        m.Profiles(request_id="r1", mode="multi-x", axes=["x", "x"], slice_indices=[0, 1],
                   points=np.zeros((n, 3)), normals=np.zeros((n, 3)),
                   profile_ids=np.array([0, 0, 0, 1, 1]), viewpoint=np.zeros(3)),
        m.InspectionTargets(request_id="r1", camera_poses=_poses(n), tcp_poses=_poses(n),
                            surface_points=np.zeros((n, 3)), normals=np.zeros((n, 3)),
                            profile_ids=np.zeros(n, np.int32),
                            parameters={"z_offset": 0.25}, path_length_m=1.2),
        m.MotionPlan(request_id="r1", frame="camera", q=np.zeros((n, 7)),
                     reachable=np.array([True, True, False, True, True]),
                     reasons=["", "", "out of reach", "", ""], position_error_mm=np.zeros(n),
                     orientation_error_deg=np.zeros(n), iterations=np.ones(n, np.int32),
                     times=np.linspace(0, 1, 3), trajectory=np.zeros((3, 7)),
                     target_times=np.zeros(4), max_joint_jump_rad=0.1, cycle_time_s=1.0),
        m.MotionCommand(request_id="c1", command="move_to", start_pose="down_med"),
        m.MotionResult(request_id="c1", command="move_to", status="completed"),
        m.ErrorReport(service="profiler", key="surfpath/sampler/cloud", reason="empty"),
        m.SessionCommand(request_id="s1", command="inspect", args={"mode": "multi-x"}),
        m.SessionStatus(request_id="s1", state="running", step="capture", progress=0.5),
        m.Shot(request_id="s1-shot-4", session_id="s1", target=4, profile_id=1, attempt=2,
               camera_id="d435", seq=9, width=8, height=6, K=np.eye(3),
               depth=RNG.integers(0, 4000, (6, 8), dtype=np.uint16), depth_scale=0.001,
               color=RNG.integers(0, 255, (6, 8, 3), dtype=np.uint8),
               T_world_camera_planned=np.eye(4), T_world_camera=np.eye(4), q=np.zeros(7),
               surface_point=np.array([0.0, 0.0, 0.25]), normal=np.array([0.0, 0.0, -1.0]),
               standoff_m=0.25, incidence_deg=1.5, mm_per_px=0.41, exposure_us=8500.0,
               distortion_model="brown_conrady", distortion=RNG.normal(0.0, 0.05, 5)),
        m.CoverageMap(request_id="s1", spacing_m=0.01, points=RNG.normal(size=(n, 3)),
                      normals=np.tile([0.0, 0.0, 1.0], (n, 1)),
                      inspected_by=np.array([0, 2, 1, 0, 3], np.int32),
                      seen_through=np.array([2, 0, 0, 0, 0], np.int32), shots=3,
                      inspected_share=0.6, gap_centroids=np.zeros((2, 3)),
                      gap_extents=np.full((2, 3), 0.01), gap_areas_m2=np.full(2, 1e-4),
                      gap_patches=np.ones(2, np.int32)),
    ]


def test_every_message_type_has_a_sample():
    assert {type(s).TYPE for s in samples()} == set(m.REGISTRY)


@pytest.mark.parametrize("msg", samples(), ids=lambda s: s.TYPE)
def test_round_trip_and_schema(msg: m.Message):
    payload = msg.encode()
    back = type(msg).decode(payload)
    assert type(back) is type(msg)
    for name, value in vars(msg).items():
        other = getattr(back, name)
        if isinstance(value, np.ndarray):
            assert other.dtype == value.dtype and np.array_equal(other, value)
        else:
            assert other == value
    assert type(m.decode_any(payload)) is type(msg)
    # The JSON form validates against the exported schema, and round-trips too.
    schema = type(msg).json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(msg.to_json(), schema)
    assert type(msg).from_json(msg.to_json()).encode() == payload


def _frame_wire() -> dict:
    return msgpack.unpackb(samples()[0].encode())


def _decode_error(raw: dict | bytes) -> m.MessageError:
    payload = raw if isinstance(raw, bytes) else msgpack.packb(raw, use_bin_type=True)
    with pytest.raises(m.MessageError) as info:
        m.RgbdFrame.decode(payload)
    return info.value


def test_truncated_payload_is_rejected():
    err = _decode_error(samples()[0].encode()[:-10])
    assert err.field == "<payload>" and "msgpack" in err.reason


def test_wrong_schema_version_is_rejected():
    raw = _frame_wire()
    raw["_v"] = 99
    assert _decode_error(raw).field == "_v"


def test_wrong_type_name_is_rejected():
    raw = _frame_wire()
    raw["_type"] = "PointCloud"
    assert _decode_error(raw).field == "_type"


def test_wrong_field_type_is_named():
    raw = _frame_wire()
    raw["seq"] = "three"
    err = _decode_error(raw)
    assert err.field == "seq" and "integer" in err.reason


def test_wrong_shape_is_named():
    raw = _frame_wire()
    raw["T_world_camera"] = {"dtype": "float64", "shape": [3, 3],
                             "data": np.eye(3).tobytes()}
    err = _decode_error(raw)
    assert err.field == "T_world_camera" and "shape" in err.reason


def test_data_length_mismatch_is_named():
    raw = _frame_wire()
    raw["depth"]["data"] = raw["depth"]["data"][:-2]
    assert _decode_error(raw).field == "depth"


def test_nan_in_pose_is_rejected():
    raw = _frame_wire()
    T = np.eye(4)
    T[0, 3] = np.nan
    raw["T_world_camera"] = {"dtype": "float64", "shape": [4, 4], "data": T.tobytes()}
    err = _decode_error(raw)
    assert err.field == "T_world_camera" and "NaN" in err.reason


def test_missing_and_unknown_fields_are_named():
    raw = _frame_wire()
    del raw["K"]
    assert _decode_error(raw).field == "K"
    raw = _frame_wire()
    raw["extra"] = 1
    assert _decode_error(raw).field == "extra"


def test_cross_field_rules_hold_on_construction():
    with pytest.raises(m.MessageError, match="depth"):
        m.RgbdFrame(camera_id="d", seq=0, width=4, height=4, K=np.eye(3),
                    depth=np.zeros((3, 4), np.uint16), depth_scale=0.001,
                    color=np.zeros((4, 4, 3), np.uint8), T_world_camera=np.eye(4))
    with pytest.raises(m.MessageError, match="command"):
        m.MotionCommand(request_id="x", command="fly")
    with pytest.raises(m.MessageError, match="quaternions"):
        m.InspectionTargets(request_id="r", camera_poses=np.zeros((1, 7)),
                            tcp_poses=np.zeros((1, 7)), surface_points=np.zeros((1, 3)),
                            normals=np.zeros((1, 3)), profile_ids=np.zeros(1, np.int32))


def test_arrays_never_pickled():
    payload = samples()[0].encode()
    assert b"numpy" not in payload and b"\x80\x04" not in payload[:2]
