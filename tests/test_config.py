"""Configuration: original defaults, the shipped file, and errors that name the key."""

from __future__ import annotations

import configparser
import dataclasses
import tomllib
from pathlib import Path

import pytest

from common.config import CameraConfig, Config, ConfigError, NoiseConfig, load_config, to_dict

ROOT = Path(__file__).resolve().parents[1]
ORIGINAL = ROOT / "tests" / "data" / "original-config.ini"
# Settings of the original that surfpath does not carry, and why.
NOT_CARRIED = {
    # the original read it and clamped it to >= 3, but the repeated target generation it
    # was for is switched off in its code, and the thesis' Algorithm 2 has no such step
    "tgt_coord_samples",
}


def test_defaults_are_the_originals():
    ini = configparser.ConfigParser()
    assert ini.read(ORIGINAL), f"{ORIGINAL} is missing"
    cfg = load_config(env={})
    assert set(ini["Settings"]) >= NOT_CARRIED
    for key, text in ini["Settings"].items():
        if key in NOT_CARRIED:
            assert not hasattr(cfg.pipeline, key), key
            continue
        name = "debug" if key == "dbug" else key
        value = getattr(cfg.pipeline, name)
        expected = type(value)(text == "True") if isinstance(value, bool) else type(value)(text)
        assert value == expected, key
    poses = {k[len("initial_coordinates_"):]: v for k, v in ini["Init_Pose"].items()}
    for name, pose in cfg.start_poses.items():
        assert pose.pose == eval(poses[name])
        assert pose.joints == eval(poses[f"{name}_joint"])
    assert len(cfg.start_poses) == 12


def test_shipped_file_equals_defaults():
    shipped = load_config(ROOT / "surfpath.toml", env={})
    assert to_dict(shipped) == to_dict(Config())
    # and it lists every parameter, not a subset
    data = tomllib.loads((ROOT / "surfpath.toml").read_text())
    for section, values in to_dict(Config()).items():
        if section != "start_poses":
            assert set(data[section]) >= {k for k, v in values.items() if not isinstance(v, dict)}


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, key", [
    ("[pipeline]\nspacng = 0.02\n", "pipeline.spacng"),
    ("[pipelin]\nspacing = 0.02\n", "pipelin"),
    ("[pipeline]\nspacing = 'wide'\n", "pipeline.spacing"),
    ("[pipeline]\nsamples = 0\n", "pipeline.samples"),
    ("[pipeline]\ntgt_reverse = 1\n", "pipeline.tgt_reverse"),
    ("[pipeline]\nstrategy = 'fewest'\n", "pipeline.strategy"),
    ("[pipeline]\ntgt_coord_samples = 3\n", "pipeline.tgt_coord_samples"),  # read nowhere
    ("[motion]\nunreachable_policy = 'ignore'\n", "motion.unreachable_policy"),
    ("[camera.noise]\nstrobe_duty = 1.5\n", "camera.noise.strobe_duty"),
    ("[session]\nstart_pose = 'upside_down'\n", "session.start_pose"),
    ("[shots]\nexecution = 'glide'\n", "shots.execution"),
    # a sweep is timed for the simulated arm only: never silently stops on a real one
    ("[motion]\nbackend = 'franky'\nrobot_ip = '10.0.0.2'\n[shots]\nexecution = 'sweep'\n",
     "shots.execution: sweep needs motion.backend sim, not 'franky'"),
    ("[start_poses.mine]\npose = [0, 0, 0]\njoints = [0, 0, 0, 0, 0, 0, 0]\n", "start_poses.mine"),
    ("[robot]\ncamera_mount = [0.05, 0, 0]\n", "robot.camera_mount"),
    ("[robot]\ncamera_mount = [0.05, 0, 0, 0, 0, 'pi']\n", "robot.camera_mount[5]"),
    ("[robot]\ncamera_mount = 0.05\n", "robot.camera_mount"),
    ("[robot]\ncamera_mount = [5.0, 0, 0, 0, 0, 0]\n", "robot.camera_mount"),
])
def test_bad_values_name_the_key(tmp_path: Path, text: str, key: str):
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, text), env={})
    assert key in str(info.value)


def test_unknown_camera_model_names_the_valid_ones(tmp_path: Path):
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, "[camera]\nmodel = 'd415'\n"), env={})
    assert "camera.model" in str(info.value) and "d435, thesis" in str(info.value)
    # the field of view follows from the model: there is no separate hfov_deg to disagree
    with pytest.raises(ConfigError, match="camera.hfov_deg"):
        load_config(None, ["camera.hfov_deg=69.4"], env={})
    assert load_config(None, ["camera.model=thesis"], env={}).camera.model == "thesis"


def _comment(f: dataclasses.Field) -> str:
    """The shipped file's comment for a parameter: its doc, then its choices or range."""
    meta = f.metadata
    bounds = [f"{op} {meta[key]}" for key, op in (("lo", ">="), ("hi", "<="))
              if meta.get(key) is not None]
    parts = [meta["doc"]] if meta.get("doc") else []
    if meta.get("choices"):
        parts.append("one of " + ", ".join(map(str, meta["choices"])))
    if bounds:
        parts.append(", ".join(bounds))
    return "; ".join(parts)


def test_shipped_camera_lines_carry_the_docs():
    lines = (ROOT / "surfpath.toml").read_text().splitlines()
    for section, cls in (("[camera]", CameraConfig), ("[camera.noise]", NoiseConfig)):
        start = lines.index(section) + 1
        body = {}
        for line in lines[start:]:
            if line.startswith("["):
                break
            if "=" in line:
                key, _, rest = line.partition(" = ")
                body[key] = rest.split("  # ", 1)[1] if "  # " in rest else ""
        for f in dataclasses.fields(cls):
            if f.name != "noise":
                assert body[f.name] == _comment(f), f"{section} {f.name}"


def test_overrides_env_then_command_line(tmp_path: Path):
    path = _write(tmp_path, "[pipeline]\nspacing = 0.02\nsamples = 3\n")
    cfg = load_config(path, env={"SURFPATH__PIPELINE__SPACING": "0.03"})
    assert cfg.pipeline.spacing == 0.03 and cfg.pipeline.samples == 3
    cfg = load_config(path, ["pipeline.spacing=0.04", 'bus.connect=["tcp/10.0.0.2:7447"]'],
                      env={"SURFPATH__PIPELINE__SPACING": "0.03"})
    assert cfg.pipeline.spacing == 0.04 and cfg.bus.connect == ["tcp/10.0.0.2:7447"]
    with pytest.raises(ConfigError, match="pipeline.spacing"):
        load_config(None, ["pipeline.spacing=-1"], env={})
    with pytest.raises(ConfigError, match="pipeline.epss"):
        load_config(None, env={"SURFPATH__PIPELINE__EPSS": "1"})


def test_missing_file_and_bad_toml(tmp_path: Path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml", env={})
    with pytest.raises(ConfigError, match="c.toml"):
        load_config(_write(tmp_path, "[pipeline\n"), env={})


def test_user_start_pose_added(tmp_path: Path):
    text = ("[start_poses.mine]\npose = [0.3, 0, 0.5, 1, 0, 0, 0]\n"
            "joints = [0, -0.7, 0, -2.3, 0, 1.5, 0.7]\n")
    cfg = load_config(_write(tmp_path, text), env={})
    assert "mine" in cfg.start_poses and len(cfg.start_poses) == 13


def test_a_lens_distortion_needs_its_five_coefficients():
    with pytest.raises(ConfigError, match="camera.sim_distortion: expected 5"):
        load_config(overrides=["camera.sim_distortion_model=brown_conrady"], env={})
    with pytest.raises(ConfigError, match="camera.sim_distortion_model"):
        load_config(overrides=["camera.sim_distortion_model=fisheye"], env={})
    lens = load_config(overrides=["camera.sim_distortion_model=brown_conrady",
                                  "camera.sim_distortion=[0.1, 0, 0, 0, 0]"], env={})
    assert lens.camera.sim_distortion == [0.1, 0, 0, 0, 0]
