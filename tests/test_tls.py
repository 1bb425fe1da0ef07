"""TLS on the bus: the router listens on tls/, clients verify it against the configured CA.

Certificates are made for the test with openssl: a CA, and a router certificate for
localhost signed by it. A client that trusts another CA cannot join.
"""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import pytest

from common import messages as m
from common.bus import Bus, BusError, run_router
from common.config import load_config
from conftest import free_port, wait_until


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _ca(directory: Path, name: str) -> Path:
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key",
             "-out", f"{name}.pem", "-days", "1", "-subj", f"/CN={name}", cwd=directory)
    return directory / f"{name}.pem"


def _router_certificate(directory: Path, ca: str) -> tuple[Path, Path]:
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out",
             "router.csr", "-subj", "/CN=localhost", cwd=directory)
    (directory / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", "router.pem", "-days", "1", "-extfile", "ext.cnf",
             cwd=directory)
    return directory / "router.pem", directory / "router.key"


def _tls_overrides(port: int, ca: Path) -> list[str]:
    endpoint = f'["tls/localhost:{port}"]'
    return [f"bus.router_listen={endpoint}", f"bus.connect={endpoint}", "bus.listen=[]",
            'bus.mode="client"', "bus.tls.enabled=true",
            f'bus.tls.root_ca_certificate="{ca}"']


def test_services_meet_over_tls_and_a_client_trusting_another_ca_cannot(tmp_path: Path):
    ca = _ca(tmp_path, "surfpath-ca")
    certificate, key = _router_certificate(tmp_path, "surfpath-ca")
    port = free_port()
    router_config = load_config(overrides=_tls_overrides(port, ca) + [
        f'bus.tls.listen_certificate="{certificate}"', f'bus.tls.listen_private_key="{key}"'],
        env={})
    stop = threading.Event()
    thread = threading.Thread(target=run_router, args=(router_config, stop), daemon=True)
    thread.start()
    time.sleep(0.5)
    opened: list[Bus] = []
    try:
        config = load_config(overrides=_tls_overrides(port, ca), env={})
        sender, receiver = Bus(config, "session"), Bus(config, "sampler")
        opened += [sender, receiver]
        got: list[m.CaptureRequest] = []
        receiver.subscribe(receiver.keys.capture, m.CaptureRequest, got.append)
        pub = sender.publisher(sender.keys.capture, m.CaptureRequest)
        assert wait_until(lambda: pub.has_subscribers, 10)
        pub.put(m.CaptureRequest(request_id="over-tls", samples=1))
        assert wait_until(lambda: [g.request_id for g in got] == ["over-tls"], 10)

        stranger_ca = _ca(tmp_path, "other-ca")
        with pytest.raises(BusError, match="cannot open the bus.*Unable to connect"):
            opened.append(Bus(load_config(overrides=_tls_overrides(port, stranger_ca), env={}),
                              "stranger"))
        # and plain TCP on the TLS port gets nowhere either
        plain = [f'bus.router_listen=["tcp/127.0.0.1:{port}"]',
                 f'bus.connect=["tcp/127.0.0.1:{port}"]', "bus.listen=[]", 'bus.mode="client"']
        with pytest.raises(BusError, match="cannot open the bus.*Unable to connect"):
            opened.append(Bus(load_config(overrides=plain, env={}), "plain"))
    finally:
        for bus in opened:
            bus.close()
        stop.set()
        thread.join(5)
