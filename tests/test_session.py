"""The session service's "status" command: a client that lost statuses asks for the last."""

from __future__ import annotations

import time

from common import messages as m
from conftest import wait_until
from services.session.service import SessionService


def test_status_command_repeats_the_last_status_and_names_an_unknown_session(make_bus,
                                                                             router):
    session = SessionService(make_bus("session"), router)
    session.start()
    client = make_bus("client")
    statuses: list[m.SessionStatus] = []
    errors: list[m.ErrorReport] = []
    client.subscribe(client.keys.session_status, m.SessionStatus, statuses.append)
    client.subscribe(client.keys.error, m.ErrorReport, errors.append)
    commands = client.publisher(client.keys.session_command, m.SessionCommand)
    time.sleep(0.3)
    last = m.SessionStatus(request_id="r1", state="running", step="capture", message="m")
    session._status(m.SessionStatus(request_id="r1", state="running", step="start_pose"))
    session._status(last)
    assert wait_until(lambda: len(statuses) == 2, 5)
    commands.put(m.SessionCommand(request_id="r1", command="status"))
    assert wait_until(lambda: len(statuses) == 3, 5)
    assert statuses[-1] == last
    commands.put(m.SessionCommand(request_id="nope", command="status"))
    assert wait_until(lambda: any(e.request_id == "nope" for e in errors), 5)
    assert "no session 'nope' here" in next(e for e in errors if e.request_id == "nope").reason
    session.stop()
