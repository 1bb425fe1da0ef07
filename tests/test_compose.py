"""compose.yaml: valid Compose Specification, and what `surfpath up` makes of it."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
import yaml

from services.session.up import (
    ComposeError,
    left_out,
    load_compose,
    plan,
    select,
    start_order,
    supervisord_conf,
    up_parser,
)

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "tests" / "data" / "compose-spec.json"  # origin and licence: tests/data/README.md
EXPECTED = {"router", "camera", "sampler", "profiler", "targets", "motion", "recorder",
            "viewer", "session"}


def test_compose_validates_against_the_specification():
    jsonschema.validate(yaml.safe_load((ROOT / "compose.yaml").read_text()),
                        json.loads(SPEC.read_text()))


def test_one_service_per_process_with_command_and_restart():
    services = load_compose(ROOT / "compose.yaml", env={})
    assert set(services) == EXPECTED
    for svc in services.values():
        assert svc.command[:2] == ["python", "-m"] and svc.command[2] == f"services.{svc.name}"
        assert svc.restart in ("on-failure", "always")
        assert (ROOT / "services" / svc.name / "__main__.py").exists()


def test_start_order_puts_dependencies_first():
    services = load_compose(ROOT / "compose.yaml", env={})
    order = start_order(services)
    assert order[0] == "router"
    for svc in services.values():
        for dep in svc.depends_on:
            assert order.index(dep) < order.index(svc.name)
    assert "viewer" not in select(services, [])
    assert "viewer" in select(services, ["viewer"])


def test_supervisord_programs_follow_the_compose_file(tmp_path: Path):
    services = select(load_compose(ROOT / "compose.yaml", env={}), [])
    conf = supervisord_conf(services, tmp_path)
    for name in services:
        assert f"[program:{name}]" in conf
    assert "autorestart=unexpected" in conf and "autorestart=true" in conf
    assert "PYTHONUNBUFFERED='1'" in conf


def test_bad_compose_files_are_named(tmp_path: Path):
    bad = tmp_path / "compose.yaml"
    bad.write_text("services:\n  a:\n    command: [x]\n    depends_on: [b]\n")
    with pytest.raises(ComposeError, match="unknown service 'b'"):
        load_compose(bad, env={})
    bad.write_text("services:\n  a:\n    command: [x]\n    depends_on: [b]\n"
                   "  b:\n    command: [y]\n    depends_on: [a]\n")
    with pytest.raises(ComposeError, match="cycle"):
        start_order(load_compose(bad, env={}))
    bad.write_text("services:\n  a:\n    command: [x]\n    restart: sometimes\n")
    with pytest.raises(ComposeError, match="restart policy"):
        load_compose(bad, env={})


def test_only_starts_exactly_the_named_services_in_dependency_order():
    """Every subset of the compose file: `--only` starts just those services, dependencies
    first among them, and names each dependency it leaves out with who needs it."""
    services = load_compose()
    names = sorted(services)
    for mask in range(1, 2 ** len(names)):
        only = [n for i, n in enumerate(names) if mask >> i & 1]
        chosen = select(services, [], only)
        order = start_order(chosen)
        assert sorted(order) == sorted(only)
        for name in order:
            for dep in services[name].depends_on:
                if dep in chosen:
                    assert order.index(dep) < order.index(name), (only, name, dep)
        missing = left_out(chosen)
        expected = {d for n in only for d in services[n].depends_on if d not in only}
        assert set(missing) == expected
        for dep, users in missing.items():
            assert all(dep in services[u].depends_on for u in users)


def test_only_the_processing_services_leave_out_the_camera(tmp_path: Path):
    chosen = select(load_compose(), [], ["router", "sampler", "profiler", "targets", "motion",
                                         "recorder"])
    conf = supervisord_conf(chosen, tmp_path)
    assert "[program:camera]" not in conf and "[program:sampler]" in conf
    assert "camera" in left_out(chosen)


def test_up_only_says_which_dependencies_it_leaves_out():
    """What `surfpath up --only sampler` logs before it starts anything: the sampler
    alone, and that the camera and the router it depends on are not started."""
    services, lines = plan(up_parser().parse_args(["--only", "sampler"]))
    assert set(services) == {"sampler"}
    assert lines[0].startswith("starting 1 services from ") and lines[0].endswith(": sampler")
    assert sorted(lines[1:]) == [
        "not starting camera, which sampler depends on (left out by --only)",
        "not starting router, which sampler depends on (left out by --only)"]
    _, lines = plan(up_parser().parse_args(["--only", "sampler", "profiler", "router"]))
    assert lines[1:] == ["not starting camera, which sampler depends on (left out by --only)"]
    _, lines = plan(up_parser().parse_args(["--only", "sampler", "session"]))
    assert "not starting camera, which sampler, session depend on (left out by --only)" in lines
