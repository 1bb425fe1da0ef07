"""The viewer turns a recorded session (and the live bus) into Rerun data a browser draws."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from common import messages as m
from common.config import load_config
from common.keys import Keys
from common.robot import CAMERA_FRAME, PandaModel
from services.recorder.fixtures import session_messages
from services.recorder.service import RecorderService
from services.viewer.scene import Scene, palette, plan_positions
from services.viewer.service import ViewerService
from tests.conftest import ROOT, bus_overrides, free_port, wait_until
from tests.test_recorder import RERUN, rerun_env

SURFPATH = ROOT / ".venv" / "bin" / "surfpath"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                  "--use-angle=swiftshader", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]
WORLD_ENTITIES = {
    "/world/robot/panda", "/world/robot/joint_transforms", "/world/camera",
    "/world/camera/color", "/world/camera/depth", "/world/cloud", "/world/clusters",
    "/world/clusters/boxes", "/world/profiles", "/world/targets/poses", "/world/targets/path",
    "/world/plan/targets", "/logs/errors", "/logs/session",
    "/timings/PointCloud/capture", "/timings/MotionPlan/ik", "/timings/Clusters/dbscan",
    "/world/shot", "/world/shot/color", "/world/shots", "/logs/shots", "/world/coverage",
    "/world/coverage/gaps", "/logs/coverage",
}
DEBUG_ENTITIES = {"/world/debug/cropped", "/world/debug/downsampled"}
WORLD_ROWS, WORLD_COLS = (60, 760), (0, 760)  # the 3-D view of the default layout


def publish_session(bus) -> list[tuple[str, m.Message]]:
    sent = session_messages(bus.keys)
    publishers = {}
    for key, msg in sent:
        if key not in publishers:
            publishers[key] = bus.publisher(key, type(msg))
        publishers[key].put(msg)
    return sent


@pytest.fixture
def recorded_session(make_bus, router, tmp_path: Path) -> Path:
    """A session of every message type, sent over a real bus through the real recorder."""
    port = int(router.bus.connect[0].rsplit(":", 1)[1])
    config = load_config(overrides=bus_overrides(port)
                         + [f'recorder.directory="{tmp_path / "recordings"}"'], env={})
    recorder = RecorderService(make_bus("recorder", config), config)
    recorder.start()
    publisher = make_bus("test-publisher")
    time.sleep(0.3)  # the recorder's subscriptions reach the publisher's session
    sent = publish_session(publisher)
    assert wait_until(lambda: recorder.recorder.stats.messages >= len(sent), 10)
    recorder.stop()
    (path,) = recorder.recorder.stats.files
    return path


def rrd_entities(path: Path) -> set[str]:
    out = subprocess.run([str(RERUN), "rrd", "print", str(path)], capture_output=True,
                         text=True, timeout=60, env=rerun_env())
    assert out.returncode == 0, out.stderr
    return {line.split(" - ", 1)[1].split(" - ")[0] for line in out.stdout.splitlines()
            if line.startswith("Chunk(") and " - " in line}


def rrd_verify(path: Path) -> None:
    out = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True,
                         text=True, timeout=60, env=rerun_env())
    assert out.returncode == 0 and "without error" in out.stdout + out.stderr, out.stderr


def view_to_rrd(mcap: Path, rrd: Path, *extra: str) -> str:
    out = subprocess.run([str(SURFPATH), "view", str(mcap), "--save", str(rrd), *extra],
                         capture_output=True, text=True, timeout=120, env=rerun_env())
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stderr


def test_view_recording_to_rrd_holds_the_scene(recorded_session: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "session.rrd"
    log = view_to_rrd(recorded_session, rrd, "--debug")
    assert "0 rejected" in log
    rrd_verify(rrd)
    entities = rrd_entities(rrd)
    assert entities >= WORLD_ENTITIES | DEBUG_ENTITIES, WORLD_ENTITIES - entities
    plain = tmp_path / "plain.rrd"
    view_to_rrd(recorded_session, plain)
    assert not {e for e in rrd_entities(plain) if e.startswith("/world/debug")}


def test_view_rejects_a_missing_file(tmp_path: Path) -> None:
    out = subprocess.run([str(SURFPATH), "view", str(tmp_path / "none.mcap"), "--headless"],
                         capture_output=True, text=True, timeout=60, env=rerun_env())
    assert out.returncode == 2 and "does not exist" in out.stderr


def test_live_viewer_logs_the_bus(make_bus, tmp_path: Path) -> None:
    bus = make_bus("viewer")
    rrd = tmp_path / "live.rrd"
    rec = rr.RecordingStream("surfpath-test", recording_id="live")
    rec.save(rrd)
    scene = Scene(rec, bus.keys, debug=True, max_frame_hz=0)
    viewer = ViewerService(bus, scene, rec)
    viewer.start()
    time.sleep(0.3)
    publisher = make_bus("test-publisher")
    sent = publish_session(publisher)
    publisher.publisher(bus.keys.clusters, m.Clusters).put_encoded(b"not msgpack")
    want: dict[str, int] = {}
    for _, msg in sent:
        want[msg.TYPE] = want.get(msg.TYPE, 0) + 1
    frames = want.pop("RgbdFrame")
    want["ErrorReport"] += 1  # the viewer's own report of the bad payload

    def all_shown() -> bool:
        return all(scene.logged.get(t, 0) >= n for t, n in want.items())

    assert wait_until(all_shown, 15), scene.logged
    time.sleep(0.3)  # nothing more comes: no message is shown twice
    viewer.stop()
    rec.disconnect()
    assert scene.logged["ErrorReport"] == 2  # the sent one and the viewer's own report
    # Live frames go through a 2-deep dropping queue: the newest are shown.
    assert 1 <= scene.logged["RgbdFrame"] <= frames
    assert bus.errors_reported >= 1  # the bad payload was reported, the viewer went on
    rrd_verify(rrd)
    assert rrd_entities(rrd) >= WORLD_ENTITIES | DEBUG_ENTITIES


def test_plan_without_targets_is_placed_by_forward_kinematics() -> None:
    rec = rr.RecordingStream("surfpath-test")
    scene = Scene(rec, Keys(), robot=False)
    plan = next(msg for _, msg in session_messages(Keys()) if isinstance(msg, m.MotionPlan))
    positions = plan_positions(scene, plan)
    want = PandaModel().fk(plan.q[0], CAMERA_FRAME)[:3, 3]
    assert positions.shape == (len(plan.q), 3)
    assert np.allclose(positions[0], want)


def test_palette_separates_ids_and_greys_noise() -> None:
    colors = palette(np.array([-1, 0, 1, 2, 0]))
    assert (colors[0] == 120).all()
    assert len({tuple(c) for c in colors[1:4]}) == 3
    assert (colors[1] == colors[4]).all()


@pytest.mark.slow
def test_web_viewer_draws_the_recorded_session(recorded_session: Path, tmp_path: Path) -> None:
    assert CHROMIUM.exists(), f"no {CHROMIUM}: ./run test installs Debian's chromium"
    from PIL import Image

    rrd = tmp_path / "session.rrd"
    view_to_rrd(recorded_session, rrd)
    grpc_port, web_port = free_port(), free_port()
    server = subprocess.Popen(
        [str(RERUN), str(rrd), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
         "--web-viewer-port", str(web_port)], stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, env=rerun_env(), start_new_session=True)
    shot = tmp_path / "viewer.png"
    try:
        assert wait_until(lambda: _listening(web_port) and _listening(grpc_port), 20)
        url = (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A"
               f"{grpc_port}%2Fproxy")
        # the browser in a process of its own, bounded in time: a browser that hangs on a
        # loaded machine fails the test instead of stalling the suite
        script = (
            "import io, time\n"
            "import numpy as np\n"
            "from PIL import Image\n"
            "from playwright.sync_api import sync_playwright\n"
            "with sync_playwright() as p:\n"
            f"    b = p.chromium.launch(executable_path={str(CHROMIUM)!r}, headless=True,\n"
            f"                          args={list(CHROMIUM_FLAGS)!r})\n"
            "    page = b.new_page(viewport={'width': 1280, 'height': 800})\n"
            f"    page.goto({url!r})\n"
            "    deadline = time.monotonic() + 150\n"
            "    while True:  # until the wasm viewer has drawn the 3-D view, or the deadline\n"
            "        time.sleep(2)\n"
            "        png = page.screenshot(timeout=150000)\n"
            "        world = np.asarray(Image.open(io.BytesIO(png)).convert('L'), float)\n"
            f"        world = world[{WORLD_ROWS[0]}:{WORLD_ROWS[1]}, "
            f"{WORLD_COLS[0]}:{WORLD_COLS[1]}]\n"
            "        drawn = (np.abs(world - np.median(world)) > 40).mean() > 0.05\n"
            "        if (world.std() > 20 and drawn) or time.monotonic() > deadline:\n"
            "            break\n"
            f"    open({str(shot)!r}, 'wb').write(png)\n"
            "    b.close()\n")
        browser = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
        try:
            assert browser.wait(240) == 0, "the browser failed"
        except subprocess.TimeoutExpired:
            os.killpg(browser.pid, signal.SIGKILL)
            pytest.fail("the browser did not take its screenshot within 240 s")
    finally:
        # The `rerun` script runs the viewer binary as a child: stop the whole group.
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)
    image = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
    world = image[WORLD_ROWS[0]:WORLD_ROWS[1], WORLD_COLS[0]:WORLD_COLS[1]]
    assert world.std() > 20, f"the 3-D view looks blank (std {world.std():.1f})"
    # Drawn geometry: many pixels far from the background's grey level.
    background = np.median(world)
    assert (np.abs(world - background) > 40).mean() > 0.05


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0



def test_serve_listens_on_loopback_unless_told(recorded_session: Path) -> None:
    """`surfpath view FILE --serve` serves through the `rerun` command bound to 127.0.0.1
    (the Python API's servers would listen on every interface); `--bind` opens it."""
    import psutil

    for bind, expected in (("127.0.0.1", {"127.0.0.1"}), ("0.0.0.0", {"0.0.0.0"})):
        web_port = free_port()
        view = subprocess.Popen([str(ROOT / ".venv" / "bin" / "surfpath"), "view",
                                 str(recorded_session), "--serve", "--bind", bind,
                                 "--web-port", str(web_port)], env=rerun_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            def listening() -> set[tuple[str, int]]:
                found = set()
                for proc in psutil.Process(view.pid).children(recursive=True):
                    try:
                        connections = proc.net_connections(kind="inet")
                    except psutil.NoSuchProcess:  # a helper that ended since it was listed
                        continue
                    found.update((c.laddr.ip, c.laddr.port) for c in connections
                                 if c.status == psutil.CONN_LISTEN)
                return found

            assert wait_until(lambda: any(p == web_port for _, p in listening()), 30.0), \
                view.stdout.read1().decode() if view.poll() is not None else "no web server"
            sockets = listening()
            assert len(sockets) >= 2  # gRPC and web
            assert {ip for ip, _ in sockets} == expected, sockets
        finally:
            os.killpg(view.pid, signal.SIGTERM)
            view.wait(15)
        assert view.returncode == 0
        # the rerun server (a session of its own) went with it
        assert wait_until(lambda: not any(
            c.status == psutil.CONN_LISTEN and c.laddr.port == web_port
            for c in psutil.net_connections(kind="inet")), 10.0)
