"""The recorder writes real MCAP files from a real bus; killed, it loses at most a second."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common import messages as m
from common.keys import Keys
from services.recorder.fixtures import rgbd_frame, session_messages
from services.recorder.replay import RecordingReader, decode_recorded
from services.recorder.writer import McapRecorder, RecorderError
from tests.conftest import ROOT, start_service, stop_service, wait_until

RERUN = ROOT / ".venv" / "bin" / "rerun"
KEYS = Keys()


def rerun_env() -> dict[str, str]:
    env = dict(os.environ)
    env["RERUN_ANALYTICS"] = "0"  # no first-run notice or network call in tests
    return env


def mcap_check(path: Path) -> str:
    out = subprocess.run([str(RERUN), "mcap", "check", "--full", str(path)], capture_output=True,
                         text=True, timeout=60, env=rerun_env())
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    rows = [line.split() for line in lines[next(i for i, line in enumerate(lines)
                                                 if line.startswith("─")) + 1:] if line.strip()]
    assert rows and all(row[0] == "ok" and row[-1] == "—" for row in rows), out.stdout
    return out.stdout


def assert_same(a: m.Message, b: m.Message) -> None:
    assert type(a) is type(b)
    assert a.to_json() == b.to_json()


def read_all(path: Path) -> list[tuple[str, m.Message]]:
    with open(path, "rb") as f:
        reader = make_reader(f)  # the seeking reader: needs the summary and index
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        out = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema.encoding == "jsonschema" and channel.message_encoding == "msgpack"
            assert json.loads(schema.data) == KEYS.message_type(channel.topic).json_schema()
            cls = m.REGISTRY[channel.metadata["message_type"]]
            out.append((channel.topic, cls.decode(message.data)))
        assert summary.statistics.message_count == len(out)
        return out


def test_writer_records_every_type_with_schemas_and_sequences(tmp_path: Path) -> None:
    sent = session_messages(KEYS)
    rec = McapRecorder(tmp_path, KEYS)
    for key, msg in sent:
        assert rec.write(key, msg.encode())
    assert not rec.write("surfpath/not/ours", b"\x80")
    assert not rec.write("other/prefix/error", b"\x80")
    rec.close()
    assert rec.stats.skipped_keys == {"surfpath/not/ours", "other/prefix/error"}
    (path,) = rec.stats.files
    assert path.parent == tmp_path and path.name.startswith("surfpath-20")
    mcap_check(path)
    got = read_all(path)
    assert [k for k, _ in got] == [k for k, _ in sent]
    for (_, a), (_, b) in zip(sent, got):
        assert_same(a, b)
    assert {type(msg).TYPE for _, msg in got} == set(m.REGISTRY)
    with open(path, "rb") as f:
        seqs: dict[str, list[int]] = {}
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            seqs.setdefault(channel.topic, []).append(message.sequence)
            assert message.publish_time > 0 and message.log_time > 0
    assert all(s == list(range(1, len(s) + 1)) for s in seqs.values())
    assert len(seqs[KEYS.joint_state]) == 5


def test_writer_rotates_by_size_and_duration(tmp_path: Path) -> None:
    rec = McapRecorder(tmp_path / "size", KEYS, rotate_mb=0.05, compression="lz4")
    frames = [rgbd_frame(i, 128, 96) for i in range(8)]  # ~61 kB each, one file each
    for frame in frames:
        rec.write(KEYS.camera_frame("d435"), frame.encode())
    rec.close()
    assert len(rec.stats.files) == len(frames)
    assert len(set(rec.stats.files)) == len(frames)
    for path, frame in zip(rec.stats.files, frames):
        [(_, got)] = read_all(path)
        assert_same(frame, got)
    rec = McapRecorder(tmp_path / "time", KEYS, rotate_s=0.2)
    for i in range(3):
        rec.write(KEYS.joint_state, session_messages(KEYS)[8][1].encode())
        time.sleep(0.25)
    rec.close()
    assert len(rec.stats.files) == 3


def test_writer_rejects_unknown_compression(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="recorder.compression"):
        McapRecorder(tmp_path, KEYS, compression="gzip")


def _recorder(port: int, directory: Path, *extra: str) -> subprocess.Popen:
    return start_service("recorder", port, "--set", f'recorder.directory="{directory}"', *extra)


def _wait_ready(bus, proc: subprocess.Popen) -> None:
    missing = bus.wait_for_services(["recorder"], timeout=20)
    assert not missing, stop_service(proc)
    time.sleep(0.5)  # let the recorder's subscriptions reach this session


def test_service_records_every_message_from_the_bus(make_bus, port: int, tmp_path: Path) -> None:
    bus = make_bus("test-publisher")
    errors: list[m.ErrorReport] = []
    bus.subscribe(bus.keys.error, m.ErrorReport, errors.append)
    proc = _recorder(port, tmp_path)
    try:
        _wait_ready(bus, proc)
        sent = session_messages(bus.keys)
        publishers = {}
        for key, msg in sent:
            if key not in publishers:
                publishers[key] = bus.publisher(key, type(msg))
            publishers[key].put(msg)
        unknown = bus.session.declare_publisher("surfpath/unknown/thing")
        unknown.put(b"hello")
        unknown.put(b"again")
        assert wait_until(lambda: any(e.key == "surfpath/unknown/thing" for e in errors), 10)
    finally:
        log = stop_service(proc)
    assert proc.returncode == 0, log
    assert sum(e.key == "surfpath/unknown/thing" for e in errors) == 1  # reported once
    (path,) = tmp_path.glob("surfpath-*.mcap")
    mcap_check(path)
    got = read_all(path)
    ours = [(k, msg) for k, msg in got if not (k == bus.keys.error and msg.service == "recorder")]
    assert len(ours) == len(sent), log
    # Order holds per key; frames come through their own queue, so not across keys.
    for key in {k for k, _ in sent}:
        want = [msg for k, msg in sent if k == key]
        have = [msg for k, msg in ours if k == key]
        assert len(want) == len(have), key
        for a, b in zip(want, have):
            assert_same(a, b)


def test_killed_recorder_keeps_everything_older_than_a_second(make_bus, port: int,
                                                              tmp_path: Path) -> None:
    bus = make_bus("test-publisher")
    proc = _recorder(port, tmp_path)
    try:
        _wait_ready(bus, proc)
        pub = bus.publisher(bus.keys.joint_state, m.JointState)
        frames = bus.publisher(bus.keys.camera_frame("d435"), m.RgbdFrame, stream=True)
        sent_at: dict[int, float] = {}
        for seq in range(150):  # 3 s at 50 Hz, a frame every 5th
            pub.put(m.JointState(seq=seq, names=["j"], position=np.array([seq * 0.01]),
                                 velocity=np.zeros(1)))
            if seq % 5 == 0:
                frames.put(rgbd_frame(seq))
            sent_at[seq] = time.monotonic()
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        killed_at = time.monotonic()
        proc.wait(5)
    finally:
        stop_service(proc)
    (path,) = tmp_path.glob("surfpath-*.mcap")
    reader = RecordingReader(path)
    got = [decode_recorded(r) for r in reader]
    assert reader.truncated  # no footer: the stream reader says so and keeps what it read
    seqs = {msg.seq for msg in got if isinstance(msg, m.JointState)}
    old = {seq for seq, t in sent_at.items() if killed_at - t > 1.0}
    assert len(old) > 90
    assert old <= seqs, f"lost {sorted(old - seqs)}"
    assert any(isinstance(msg, m.RgbdFrame) for msg in got)


def test_unwritable_directory_is_reported_and_recorder_stays_alive(make_bus, port: int,
                                                                   tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    bus = make_bus("test-publisher")
    errors: list[m.ErrorReport] = []
    bus.subscribe(bus.keys.error, m.ErrorReport, errors.append)
    proc = _recorder(port, blocker / "recordings")
    try:
        _wait_ready(bus, proc)
        pub = bus.publisher(bus.keys.session_status, m.SessionStatus)
        for _ in range(5):
            pub.put(m.SessionStatus(request_id="s", state="running", step="capture"))
        assert wait_until(lambda: any(e.service == "recorder" for e in errors), 10)
        time.sleep(0.5)
        assert proc.poll() is None
        assert not bus.wait_for_services(["recorder"], timeout=5)
    finally:
        log = stop_service(proc)
    first, *later = [e for e in errors if e.service == "recorder"]
    assert "cannot write recording" in first.reason and "a-file" in first.reason, log
    # One report for the episode; at the stop, one naming what was never recorded: the
    # five statuses and the recorder's own first report.
    assert [e.reason.rsplit("; ", 1)[-1] for e in later] in ([], ["6 messages not recorded"])
    assert "6 lost to write errors" in log


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 4 MB tmpfs of its own, so filling it up disturbs nothing else."""
    assert os.geteuid() == 0, "mounting a small tmpfs needs root: run the tests as root"
    disk = tmp_path / "disk"
    disk.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)],
                          capture_output=True, text=True)
    assert done.returncode == 0, f"cannot mount a tmpfs here: {done.stderr.strip()}"
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=True)


def _fill(path: Path) -> int:
    written = 0
    with open(path, "wb", buffering=0) as ballast:
        try:
            while True:
                written += ballast.write(b"\0" * 65536)
        except OSError:
            pass
    return written


def test_a_full_disk_at_any_point_loses_or_doubles_no_message(small_disk: Path):
    """Whatever write the disk fills up at (the last chunk, the summary, the footer), each
    message is either readable on disk or handed back as unwritten: never both, never
    neither; written again once there is room, each keeps its own time. Message sizes
    move the point of failure through the file's last page."""
    failed = 0
    for size in range(20, 1300, 40):
        directory = small_disk / f"rec{size}"
        rec = McapRecorder(directory, KEYS, compression="none", chunk_size=1 << 20)
        arrived = {str(i): (i + 1) * 1_000_000_000 for i in range(8)}
        for i, t in arrived.items():
            rec.write(KEYS.session_status, m.SessionStatus(
                request_id=i, state="running", step="x" * size).encode(), received_ns=t)
            if i == "4":
                rec.flush_if_due(force=True)  # messages 0-4 in a chunk on disk
        _fill(small_disk / "ballast")  # the rest has only the last page's slack
        unwritten = []
        try:
            rec.close()
        except RecorderError as exc:
            unwritten = exc.unwritten
            failed += 1
        on_disk = [decode_recorded(r).request_id for path in directory.glob("*.mcap")
                   for r in RecordingReader(path)]
        handed_back = [m.SessionStatus.decode(p).request_id for _, p, _, _ in unwritten]
        assert sorted(on_disk + handed_back) == sorted(arrived), (size, on_disk, handed_back)
        (small_disk / "ballast").unlink()
        for message in unwritten:
            rec.write(*message)
        rec.close()
        times = {decode_recorded(r).request_id: r.log_time_ns
                 for path in directory.glob("*.mcap") for r in RecordingReader(path)}
        assert times == arrived, size
        for path in directory.glob("*"):
            path.unlink()
    assert failed > 10  # the disk did fill up, at many points


def test_full_disk_is_reported_and_no_message_is_lost(make_bus, port: int, small_disk: Path):
    bus = make_bus("test-publisher")
    errors: list[m.ErrorReport] = []
    bus.subscribe(bus.keys.error, m.ErrorReport, errors.append)
    directory = small_disk / "recordings"
    proc = _recorder(port, directory, "--set", "recorder.flush_interval_s=0.1")
    status = bus.publisher(bus.keys.session_status, m.SessionStatus)
    frames = bus.publisher(bus.keys.camera_frame("d435"), m.RgbdFrame)

    def send(step: str, n: int) -> None:
        for i in range(n):
            status.put(m.SessionStatus(request_id="s", state="running", step=f"{step}-{i}"))

    try:
        _wait_ready(bus, proc)
        send("before", 10)
        time.sleep(0.5)
        filled = _fill(small_disk / "ballast")
        for seq in range(3):  # frames to a full disk: dropped, and counted
            frames.put(rgbd_frame(seq, width=640, height=480))
        for i in range(20):  # 1 s of statuses while the disk is full
            status.put(m.SessionStatus(request_id="s", state="running", step=f"during-{i}"))
            time.sleep(0.05)
        assert wait_until(lambda: any("No space left" in e.reason for e in errors), 10), \
            stop_service(proc)
        assert proc.poll() is None and not bus.wait_for_services(["recorder"], timeout=2)
        (small_disk / "ballast").unlink()
        time.sleep(2.5)  # the recorder retries every 2 s
        send("after", 5)
        time.sleep(1.0)
    finally:
        log = stop_service(proc)
    assert proc.returncode == 0, log
    print(f"filled {filled / 1e6:.1f} MB; recorder: {log.splitlines()[-1]}")
    steps, during_ns = set(), []
    for path in sorted(directory.glob("*.mcap")):
        assert path.stat().st_size > 0, path  # no empty files left behind by the retries
        for r in RecordingReader(path):
            if r.message_type == "SessionStatus":
                steps.add(decode_recorded(r).step)
                if decode_recorded(r).step.startswith("during"):
                    during_ns.append(r.log_time_ns)
    # held in memory, each kept the time it arrived, not the time the disk came back
    assert (max(during_ns) - min(during_ns)) / 1e9 > 0.8, during_ns
    expected = {f"{p}-{i}" for p, n in (("before", 10), ("during", 20), ("after", 5))
                for i in range(n)}
    assert expected <= steps, sorted(expected - steps)
    # one report for the episode, not one per message (and a reminder every REMIND_S)
    reports = [e for e in errors if e.service == "recorder"]
    assert 1 <= len(reports) <= 2, reports
    assert all("holding messages in memory" in e.reason for e in reports), reports
    assert "recording again" in log


def test_recorder_keeps_up_with_concurrent_writers(tmp_path: Path) -> None:
    """The writer is shared by the subscription threads: no message lost or torn."""
    rec = McapRecorder(tmp_path, KEYS, flush_interval_s=0.05)
    msg = m.SessionStatus(request_id="s", state="running", step="x")

    def work(key: str) -> None:
        for _ in range(200):
            rec.write(key, msg.encode())

    threads = [threading.Thread(target=work, args=(KEYS.session_status,)) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    got = list(RecordingReader(rec.stats.files[0]))
    assert len(got) == 600
    assert [g.log_time_ns for g in got] == sorted(g.log_time_ns for g in got)
    assert [g.sequence for g in got] == list(range(1, 601))
    assert all(m.SessionStatus.decode(g.payload) == msg for g in got)


_FREED_BUFFERS = """
import gc, os, sys
from services.recorder.service import give_back_freed_buffers
if sys.argv[1] == "fixed" and not give_back_freed_buffers():
    sys.exit(3)
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
first = bytearray(1_200_000)
del first  # the first free of a mapped buffer raises glibc's dynamic threshold
rest = rss_mb()
frames, others = [], []
for _ in range(200):  # a burst of frame-sized buffers, other allocations in between
    frames.append(bytearray(1_200_000))
    others.append(bytearray(4000))
del frames
gc.collect()
print(rss_mb() - rest)
"""


def test_the_recorder_gives_a_bursts_freed_frames_back() -> None:
    def held_mb(mode: str) -> float:
        out = subprocess.run([sys.executable, "-c", _FREED_BUFFERS, mode], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        if out.returncode == 3:
            pytest.skip("not glibc: no mmap threshold to fix")
        assert out.returncode == 0, out.stderr
        return float(out.stdout)

    if held_mb("default") < 100:  # the 240 MB burst stays held under glibc's default
        pytest.skip("this C library gives freed buffers back by itself")
    assert held_mb("fixed") < 20
