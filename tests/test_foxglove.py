"""Foxglove: a recording exported to Foxglove's schemas reads back, every channel decoded
with the schema the file carries, as the scene that was recorded; the live bridge serves
the bus on a Foxglove WebSocket bound to loopback."""

from __future__ import annotations

import argparse
import base64
import functools
import json
import struct
import subprocess
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import psutil
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation
from websockets.sync.client import connect

from common import messages as m
from common.config import add_config_args, config_from_args
from common.geometry import pose7_to_matrix
from common.keys import Keys
from common.robot import CAMERA_FRAME, PandaModel, collision_meshes
from services.recorder import export
from services.recorder.fixtures import session_messages
from services.recorder.writer import McapRecorder
from services.viewer.foxglove_scene import ROBOT_TOPIC, FoxgloveScene, RobotTree, point_cloud
from services.viewer.service import _factory, add_view_arguments
from tests.conftest import ROOT, bus_env, free_port, stop_service, wait_until
from tests.test_recorder import RERUN, mcap_check, rerun_env

KEYS = Keys()
# foxglove-sdk's name for the Foxglove WebSocket protocol (`foxglove.websocket.v1` before
# the SDK; the same messages): the server refuses a client that offers only the old name.
SUBPROTOCOL = "foxglove.sdk.v1"
SCENE_TOPICS = {
    "/tf", ROBOT_TOPIC, "/camera/d435/color", "/camera/d435/depth", "/camera/d435/calibration",
    "/cloud", "/cloud/viewpoint", "/debug/cropped", "/debug/downsampled", "/clusters",
    "/clusters/boxes", "/profiles", "/targets", "/targets/surface", "/plan", "/log/errors",
    "/log/session", "/log/motion", "/log/commands", "/log/camera", "/timings/PointCloud",
    "/timings/MotionPlan", "/shot/color", "/shot/calibration", "/log/shots", "/coverage",
    "/coverage/gaps", "/log/coverage",
}


@functools.cache
def proto_class(name: str, file_descriptor_set: bytes) -> Any:
    """The message class of a protobuf schema, built from the FileDescriptorSet it carries."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode(encoding: str, name: str, schema: bytes, data: bytes) -> dict[str, Any]:
    """A message as a dict, by its schema: protobuf (bytes fields stay bytes) or JSON."""
    if encoding == "protobuf":
        msg = proto_class(name, schema).FromString(data)
        out = json_format.MessageToDict(msg, preserving_proto_field_name=True)
        _restore_bytes(msg, out)
        return out
    assert encoding == "jsonschema", encoding
    raw = json.loads(data)
    jsonschema.validate(raw, json.loads(schema))
    return raw


def _restore_bytes(msg: Any, out: dict[str, Any]) -> None:
    """MessageToDict writes bytes as base64 text: give the arrays back as bytes."""
    for field, value in msg.ListFields():
        if field.type == field.TYPE_BYTES:
            out[field.name] = value
        elif field.type == field.TYPE_MESSAGE:
            if field.is_repeated:
                for sub, sub_out in zip(value, out[field.name]):
                    _restore_bytes(sub, sub_out)
            else:
                _restore_bytes(value, out[field.name])


def cloud_rows(cloud: dict[str, Any]) -> np.ndarray:
    """The points of a decoded foxglove.PointCloud as a numpy record array."""
    types = {"UINT8": "u1", "INT32": "<i4", "FLOAT32": "<f4"}
    dtype = np.dtype({"names": [f["name"] for f in cloud["fields"]],
                      "formats": [types[f["type"]] for f in cloud["fields"]],
                      "offsets": [f.get("offset", 0) for f in cloud["fields"]],
                      "itemsize": cloud["point_stride"]})
    return np.frombuffer(cloud.get("data", b""), dtype)


def vec(d: dict[str, Any], keys: str = "xyz") -> np.ndarray:
    return np.array([d.get(k, 0.0) for k in keys])


def T_of(transform: dict[str, Any]) -> np.ndarray:
    return pose7_to_matrix(np.r_[vec(transform.get("translation", {})),
                                 vec(transform["rotation"], "xyzw")])


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, list[tuple[str, m.Message]]]:
    sent = session_messages(KEYS)
    rec = McapRecorder(tmp_path / "rec", KEYS)
    for key, msg in sent:
        rec.write(key, msg.encode())
    rec.close()
    return rec.stats.files[0], sent


def read_export(path: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """topic -> [(log time, decoded message)], every message decoded with its schema."""
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None, channel.topic
            assert channel.message_encoding == {"protobuf": "protobuf",
                                                "jsonschema": "json"}[schema.encoding]
            decoded = decode(schema.encoding, schema.name, schema.data, msg.data)
            out.setdefault(channel.topic, []).append((msg.log_time, decoded))
    return out


def test_export_holds_the_recorded_scene(recording, tmp_path: Path, capsys) -> None:
    source, sent = recording
    out = tmp_path / "scene.mcap"
    assert export.main(["--foxglove", str(source), str(out)]) == 0
    assert f"exported {len(sent)} messages to {out}" in capsys.readouterr().out
    mcap_check(out)  # a second reader (Rerun's) finds every channel well formed
    topics = read_export(out)
    assert set(topics) >= SCENE_TOPICS, SCENE_TOPICS - set(topics)
    with open(source, "rb") as f:
        log_times = {msg.log_time for _, _, msg in make_reader(f).iter_messages()}
    assert {t for msgs in topics.values() for t, _ in msgs} <= log_times  # the recording's

    by_type: dict[str, list[m.Message]] = {}
    for _, msg in sent:
        by_type.setdefault(msg.TYPE, []).append(msg)

    # The frame tree: world -> ... -> camera optical frame is the model's forward kinematics.
    joint_states = by_type["JointState"]
    tf = [msg for _, msg in topics["/tf"]]
    robot_tf = [t for t in tf if any(x["child_frame_id"] == CAMERA_FRAME
                                     for x in t["transforms"])]
    assert len(robot_tf) == len(joint_states)
    last = {x["child_frame_id"]: x for x in robot_tf[-1]["transforms"]}
    tree = RobotTree.from_urdf()
    parent_of = {c: p for p, c in tree.edges}
    assert {"panda_link0", "panda_link7", "panda_hand", CAMERA_FRAME} <= set(last)
    assert last["panda_link0"]["parent_frame_id"] == "world"
    T, frame = np.eye(4), CAMERA_FRAME
    while frame != "world":
        assert last[frame]["parent_frame_id"] == parent_of.get(frame, "world")
        T = T_of(last[frame]) @ T
        frame = last[frame]["parent_frame_id"]
    want = PandaModel().fk(joint_states[-1].position, CAMERA_FRAME)
    np.testing.assert_allclose(T, want, atol=1e-6)
    frames = by_type["RgbdFrame"]
    camera_tf = [x for t in tf for x in t["transforms"] if x["child_frame_id"] == "d435"]
    assert len(camera_tf) == len(frames)
    np.testing.assert_allclose(T_of(camera_tf[0]), frames[0].T_world_camera, atol=1e-6)

    # The robot's meshes, locked to its links.
    (robot,) = [msg for _, msg in topics[ROBOT_TOPIC]]
    links = {e["frame_id"] for e in robot["entities"]}
    assert links == {mesh.link for mesh in collision_meshes()}
    assert all(e["models"][0]["media_type"] == "model/stl" and e["models"][0]["data"]
               for e in robot["entities"])

    # Images and calibration.
    color = [msg for _, msg in topics["/camera/d435/color"]]
    depth = [msg for _, msg in topics["/camera/d435/depth"]]
    assert len(color) == len(depth) == len(frames)
    assert (color[0]["encoding"], color[0]["width"], color[0]["height"]) == ("rgb8", 64, 48)
    assert color[0]["data"] == frames[0].color.tobytes()
    assert depth[0]["encoding"] == "16UC1"
    np.testing.assert_array_equal(np.frombuffer(depth[0]["data"], "<u2").reshape(48, 64),
                                  frames[0].depth)
    calib = topics["/camera/d435/calibration"][0][1]
    assert calib["frame_id"] == "d435"
    np.testing.assert_allclose(np.reshape(calib["K"], (3, 3)), frames[0].K)

    # The merged cloud: every point, with its colour.
    cloud = by_type["PointCloud"][0]
    rows = cloud_rows(topics["/cloud"][0][1])
    assert len(rows) == len(cloud.points) == 400
    np.testing.assert_allclose(np.column_stack([rows["x"], rows["y"], rows["z"]]),
                               cloud.points, atol=1e-6)
    np.testing.assert_array_equal(np.column_stack([rows["red"], rows["green"], rows["blue"]]),
                                  cloud.colors)
    assert len(cloud_rows(topics["/debug/cropped"][0][1])) == 200

    # Clusters: the label of every point, a box per cluster.
    clusters = by_type["Clusters"][0]
    rows = cloud_rows(topics["/clusters"][0][1])
    np.testing.assert_array_equal(rows["cluster"], clusters.labels)
    (boxes,) = topics["/clusters/boxes"][0][1]["entities"]
    assert len(boxes["cubes"]) == len(clusters.ids)
    assert boxes["texts"][0]["text"] == "0 (object): 400 pts"

    # Targets: an arrow per target along the camera's optical axis, and the path.
    targets = by_type["InspectionTargets"][0]
    n = len(targets.camera_poses)
    (entity,) = topics["/targets"][0][1]["entities"]
    assert len(entity["arrows"]) == n
    for arrow, camera in zip(entity["arrows"], pose7_to_matrix(targets.camera_poses)):
        np.testing.assert_allclose(vec(arrow["pose"]["position"]), camera[:3, 3], atol=1e-9)
        along = Rotation.from_quat(vec(arrow["pose"]["orientation"], "xyzw")).apply([1, 0, 0])
        np.testing.assert_allclose(along, camera[:3, 2], atol=1e-9)
    (path,) = entity["lines"]
    np.testing.assert_allclose([vec(p) for p in path["points"]], targets.camera_poses[:, :3])
    assert len(cloud_rows(topics["/targets/surface"][0][1])) == n

    # The plan: reachable green, unreachable red, on its markers and on the target arrows.
    plan = by_type["MotionPlan"][0]
    (entity,) = topics["/plan"][0][1]["entities"]
    green = [s["color"].get("g", 0) > s["color"].get("r", 0) for s in entity["spheres"]]
    np.testing.assert_array_equal(green, plan.reachable)
    assert not plan.reachable.all()
    assert len(topics["/targets"]) == 2
    (entity,) = topics["/targets"][1][1]["entities"]
    green = [a["color"].get("g", 0) > a["color"].get("r", 0) for a in entity["arrows"]]
    np.testing.assert_array_equal(green, plan.reachable)

    # A shot: its image in the frame `shot`, posed at its measured pose on /tf.
    (shot,) = by_type["Shot"]
    (image,) = [msg for _, msg in topics["/shot/color"]]
    assert image["frame_id"] == "shot" and (image["width"], image["height"]) == (64, 48)
    assert image["data"] == shot.color.tobytes()
    (posed,) = [x for t in tf for x in t["transforms"] if x["child_frame_id"] == "shot"]
    np.testing.assert_allclose(vec(posed["translation"]), shot.T_world_camera[:3, 3])
    # The coverage map: the patches with their inspection counts, a box per gap.
    (coverage,) = by_type["CoverageMap"]
    rows = cloud_rows(topics["/coverage"][0][1])
    np.testing.assert_array_equal(rows["inspected_by"], coverage.inspected_by)
    np.testing.assert_array_equal(rows["seen_through"], coverage.seen_through)
    red = (rows["red"] > 200) & (rows["green"] < 100)
    grey = (rows["red"] == rows["green"]) & (rows["green"] == rows["blue"])
    free = (coverage.inspected_by == 0) & (coverage.seen_through > 0)
    assert free.any()
    np.testing.assert_array_equal(red, (coverage.inspected_by == 0) & ~free)
    np.testing.assert_array_equal(grey, free)
    (gaps,) = topics["/coverage/gaps"][0][1]["entities"]
    assert len(gaps["cubes"]) == len(coverage.gap_patches) > 0

    # Logs and timings.
    (error,) = [msg for _, msg in topics["/log/errors"]]
    assert error["level"] == "ERROR" and "3 targets unreachable" in error["message"]
    assert [msg["message"].split("]")[0] for _, msg in topics["/log/session"]] == \
        ["[running", "[done"]
    assert topics["/timings/MotionPlan"][0][1] == plan.timings_ms


def test_export_reads_as_a_scene_in_another_foxglove_reader(recording, tmp_path: Path) -> None:
    """Rerun's own Foxglove decoder (independent of the SDK that wrote the file) reads the
    frame tree as transforms, the clouds as coloured points, the images, the pinhole and
    the logs."""
    source, _ = recording
    out = tmp_path / "scene.mcap"
    export.export_foxglove(source, out, KEYS)
    rrd = tmp_path / "scene.rrd"
    subprocess.run([str(RERUN), "mcap", "convert", str(out), "-o", str(rrd)], check=True,
                   capture_output=True, timeout=60, env=rerun_env())
    printed = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True,
                             text=True, timeout=60, env=rerun_env(), check=True).stdout
    columns: dict[str, str] = {}
    for line in printed.splitlines():
        if line.startswith("Chunk(") and " - " in line:
            _, entity, rest = line.split(" - ", 2)
            columns[entity] = columns.get(entity, "") + rest
    want = {"/tf": ["Transform3D:parent_frame", "Transform3D:quaternion"],
            "/cloud": ["Points3D:positions", "Points3D:colors"],
            "/clusters": ["Points3D:colors"], "/targets/surface": ["Points3D:positions"],
            "/camera/d435/color": ["Image:buffer"], "/camera/d435/depth": ["Image:buffer"],
            "/camera/d435/calibration": ["Pinhole:image_from_camera"],
            "/log/errors": ["TextLog:text"], "/log/session": ["TextLog:level"]}
    for entity, archetypes in want.items():
        for archetype in archetypes:
            assert archetype in columns.get(entity, ""), (entity, archetype)


@pytest.mark.parametrize("args, error", [
    (["--foxglove", "IN"], "--foxglove needs the output file"),
    (["IN", "--json", "OUT", "--foxglove"], "give one of --json"),
    (["IN"], "give one of --json"),
    (["--foxglove", "IN", "nowhere/out.mcap"], "folder nowhere does not exist"),
    (["--foxglove", "IN", "IN"], "would overwrite its source"),
])
def test_export_names_what_is_wrong(recording, args, error, capsys, monkeypatch,
                                    tmp_path: Path) -> None:
    source, _ = recording
    monkeypatch.chdir(tmp_path)
    argv = [str(source) if a == "IN" else a for a in args]
    assert export.main(argv) == 2
    assert error in capsys.readouterr().err


def test_conversion_needs_no_bus() -> None:
    """A plain function: a PointCloud message in, a Foxglove PointCloud out."""
    _, cloud = next((k, msg) for k, msg in session_messages(KEYS) if k == KEYS.cloud)
    out = point_cloud(cloud)
    assert out.encode()  # a well-formed message of the SDK's schema
    scene = FoxgloveScene(KEYS)
    assert [t for t, _ in scene.convert(KEYS.debug("cropped"), cloud, 0.0)] == []  # no debug
    assert [t for t, _ in scene.convert(KEYS.cloud, cloud, 0.0)][:1] == ["/cloud"]
    # The robot's meshes come with the first joint state: without one there is no robot.
    states = [msg for k, msg in session_messages(KEYS) if k == KEYS.joint_state]
    assert [t for t, _ in scene.convert(KEYS.joint_state, states[0], 0.0)] == [ROBOT_TOPIC,
                                                                               "/tf"]
    assert [t for t, _ in scene.convert(KEYS.joint_state, states[1], 0.0)] == ["/tf"]


def _listening_addresses(port: int) -> set[str]:
    return {c.laddr.ip for c in psutil.Process().net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN and c.laddr.port == port}


def _bridge(make_bus, *flags: str):
    parser = argparse.ArgumentParser()
    add_config_args(parser)
    add_view_arguments(parser)
    args = parser.parse_args(["--foxglove", *flags])
    bus = make_bus("viewer")
    return _factory(bus, config_from_args(args), args)


def test_live_bridge_serves_the_bus_on_loopback(make_bus) -> None:
    port = free_port()
    bridge = _bridge(make_bus, "--port", str(port), "--debug")
    bridge.start()
    try:
        assert bridge.port == port
        assert _listening_addresses(port) == {"127.0.0.1"}  # the default: loopback only
        publisher = make_bus("test-publisher")
        sent = session_messages(KEYS)
        pubs: dict[str, Any] = {}
        for key, msg in sent:
            pubs.setdefault(key, publisher.publisher(key, type(msg)))
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                     open_timeout=10) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            info = json.loads(ws.recv(timeout=5))
            assert info["op"] == "serverInfo" and info["name"] == "surfpath"
            channels: dict[str, dict[str, Any]] = {}

            def advertised() -> bool:
                for key, msg in sent:  # published until the bridge has seen every topic
                    if key != KEYS.cloud:
                        pubs[key].put(msg)
                pubs[KEYS.cloud].put(dict(sent)[KEYS.cloud])
                deadline = time.monotonic() + 0.5
                while time.monotonic() < deadline:
                    try:
                        raw = ws.recv(timeout=0.1)
                    except TimeoutError:
                        continue
                    if isinstance(raw, str) and json.loads(raw)["op"] == "advertise":
                        channels.update({c["topic"]: c for c in json.loads(raw)["channels"]})
                return set(channels) >= SCENE_TOPICS

            assert wait_until(advertised, 20, interval=0), SCENE_TOPICS - set(channels)
            cloud_channel, robot_channel = channels["/cloud"], channels[ROBOT_TOPIC]
            assert cloud_channel["schemaName"] == "foxglove.PointCloud"
            assert cloud_channel["encoding"] == "protobuf"
            # The meshes were sent before this client came: subscribing sends them again.
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 7, "channelId": cloud_channel["id"]},
                {"id": 8, "channelId": robot_channel["id"]}]}))
            cloud = dict(sent)[KEYS.cloud]
            classes = {7: proto_class("foxglove.PointCloud",
                                      base64.b64decode(cloud_channel["schema"])),
                       8: proto_class("foxglove.SceneUpdate",
                                      base64.b64decode(robot_channel["schema"]))}
            received: dict[int, Any] = {}

            def both_received() -> bool:
                pubs[KEYS.cloud].put(cloud)
                deadline = time.monotonic() + 0.5
                while time.monotonic() < deadline:
                    try:
                        raw = ws.recv(timeout=0.1)
                    except TimeoutError:
                        continue
                    if isinstance(raw, bytes) and raw[0] == 0x01:  # message data
                        sub_id, _log_time = struct.unpack_from("<IQ", raw, 1)
                        received[sub_id] = classes[sub_id].FromString(raw[13:])
                return set(received) == {7, 8}

            assert wait_until(both_received, 20, interval=0), set(received)
            assert len(received[7].data) // received[7].point_stride == len(cloud.points)
            assert len(received[8].entities) == len(collision_meshes())
    finally:
        bridge.stop()
    # the server's runtime closes its listening socket just after stop() returns
    assert wait_until(lambda: not _listening_addresses(port), 5), _listening_addresses(port)


def test_live_bridge_binds_where_told(make_bus) -> None:
    port = free_port()
    bridge = _bridge(make_bus, "--bind", "0.0.0.0", "--port", str(port))
    try:
        assert _listening_addresses(port) == {"0.0.0.0"}
    finally:
        bridge.stop()
    taken = _bridge(make_bus, "--port", "0")
    try:
        with pytest.raises(ValueError, match=f"cannot serve Foxglove on 127.0.0.1:{taken.port}"):
            _bridge(make_bus, "--port", str(taken.port))
    finally:
        taken.stop()


def test_view_foxglove_command_serves_on_loopback(router, recording) -> None:
    """`surfpath view --foxglove`, run as users run it, listens on 127.0.0.1 only and stops
    cleanly on SIGTERM; a recording is pointed to the export instead."""
    bus_port = int(router.bus.connect[0].rsplit(":", 1)[1])
    ws_port = free_port()
    view = subprocess.Popen([str(ROOT / ".venv" / "bin" / "surfpath"), "view", "--foxglove",
                             "--port", str(ws_port)], env=bus_env(bus_port),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def listening() -> set[str]:
            return {c.laddr.ip for c in psutil.Process(view.pid).net_connections(kind="inet")
                    if c.status == psutil.CONN_LISTEN and c.laddr.port == ws_port}

        assert wait_until(lambda: bool(listening()) or view.poll() is not None, 30.0)
        assert listening() == {"127.0.0.1"}, stop_service(view)
    finally:
        output = stop_service(view, timeout=15.0)
    assert view.returncode == 0, output
    source, _ = recording
    out = subprocess.run([str(ROOT / ".venv" / "bin" / "surfpath"), "view", str(source),
                          "--foxglove"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert f"surfpath export --foxglove {source} OUT.mcap" in out.stderr
