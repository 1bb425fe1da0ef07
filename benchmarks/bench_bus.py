"""Bus benchmark: a 640x480 RGB-D frame encoded, published, received and decoded between
two processes on loopback. Prints median / p95 latency and sustained frames per second.

The baseline in the same run is a raw payload of the same size with no encode/decode,
so the cost of the message layer is visible next to Zenoh's own.

    .venv/bin/python -m benchmarks.bench_bus [--quick]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import threading
import time

import numpy as np

from common import messages as m
from common.bus import Bus, run_router
from common.config import load_config


def _config(port: int):
    ep = f'["tcp/127.0.0.1:{port}"]'
    return load_config(overrides=[f"bus.router_listen={ep}", f"bus.connect={ep}"], env={})


def _frame(seq: int) -> m.RgbdFrame:
    rng = np.random.default_rng(0)
    return m.RgbdFrame(camera_id="bench", seq=seq, width=640, height=480, K=np.eye(3),
                       depth=rng.integers(300, 3000, (480, 640), dtype=np.uint16),
                       depth_scale=0.001,
                       color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                       T_world_camera=np.eye(4))


def _echo_server(port: int, ready: mp.Event, stop: mp.Event) -> None:
    """Second process: decode every frame and answer with its seq (a tiny ack)."""
    bus = Bus(_config(port), "bench-echo")
    ack = bus.publisher(bus.keys._k("bench", "ack"), m.ErrorReport)

    def on_frame(msg: m.RgbdFrame) -> None:
        ack.put(m.ErrorReport(service="echo", key="", reason=str(msg.seq)))

    def on_raw(item: tuple[str, bytes, object]) -> None:
        ack.put(m.ErrorReport(service="echo", key="raw", reason=str(len(item[1]))))

    bus.subscribe(bus.keys.camera_frame("bench"), m.RgbdFrame, on_frame)
    bus.subscribe_raw(bus.keys._k("bench", "raw"), on_raw)
    bus.announce()
    ready.set()
    stop.wait()
    bus.close()


def _measure(bus: Bus, send, count: int, window: int) -> dict:
    """Latency: one frame in flight. Throughput: up to `window` frames in flight."""
    acks: list[float] = []
    cond = threading.Condition()

    def on_ack(_msg: m.ErrorReport) -> None:
        with cond:
            acks.append(time.perf_counter())
            cond.notify_all()

    sub = bus.subscribe(bus.keys._k("bench", "ack"), m.ErrorReport, on_ack)
    time.sleep(0.3)
    latencies = []
    for i in range(count):
        t0 = time.perf_counter()
        send(i)
        with cond:
            cond.wait_for(lambda: len(acks) > i, timeout=5)
        latencies.append((acks[-1] - t0) * 1e3)
    base = len(acks)
    t0 = time.perf_counter()
    for i in range(count):
        with cond:
            cond.wait_for(lambda: len(acks) - base >= i - window, timeout=5)
        send(i)
    with cond:
        cond.wait_for(lambda: len(acks) - base >= count, timeout=10)
    elapsed = time.perf_counter() - t0
    sub.undeclare()
    lat = np.array(latencies)
    return {"latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))},
            "frames_per_s": (len(acks) - base) / elapsed}


def run(quick: bool = False) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = _config(port)
    stop_router = threading.Event()
    threading.Thread(target=run_router, args=(config, stop_router), daemon=True).start()
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    server = ctx.Process(target=_echo_server, args=(port, ready, stop))
    server.start()
    ready.wait(30)
    bus = Bus(config, "bench-client")
    count = 60 if quick else 300
    frame = _frame(0)
    pub = bus.publisher(bus.keys.camera_frame("bench"), m.RgbdFrame)
    raw_pub = bus.publisher(bus.keys._k("bench", "raw"), m.RgbdFrame)
    payload_size = len(frame.encode())
    raw_payload = bytes(payload_size)

    def send_frame(i: int) -> None:
        frame.seq = i
        pub.put(frame)

    try:
        framed = _measure(bus, send_frame, count, window=4)
        raw = _measure(bus, lambda i: raw_pub.put_encoded(raw_payload), count, window=4)
    finally:
        bus.close()
        stop.set()
        server.join(10)
        stop_router.set()
    return {
        "payload_bytes": payload_size,
        "bus_frame_latency_ms": framed["latency_ms"],
        "bus_frames_per_s": framed["frames_per_s"],
        "baseline_raw_latency_ms": raw["latency_ms"],
        "baseline_raw_frames_per_s": raw["frames_per_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    figures = run(args.quick)
    lat, raw = figures["bus_frame_latency_ms"], figures["baseline_raw_latency_ms"]
    print(f"640x480 RGB-D frame, {figures['payload_bytes'] / 1e6:.2f} MB, two processes on loopback")
    print(f"  encode+publish+receive+decode: median {lat['median']:.2f} ms, p95 {lat['p95']:.2f} ms, "
          f"{figures['bus_frames_per_s']:.0f} frames/s sustained")
    print(f"  baseline raw bytes:            median {raw['median']:.2f} ms, p95 {raw['p95']:.2f} ms, "
          f"{figures['baseline_raw_frames_per_s']:.0f} frames/s sustained")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
