"""The extension points: registries, unknown names, tables validated by their users."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
from can_helpers import ROOT

from hil.errors import ConfigError
from hil.loaders import load_controller, load_robot
from hil.plugins import controllers, drive_profiles, robot_models
from hil.runconfig import load_run_config


def write(tmp: Path, name: str, text: str) -> Path:
    p = tmp / name
    p.write_text(text)
    return p


def test_builtins_register_through_the_entry_points():
    assert {"hil", "cia402"} <= set(drive_profiles.names())
    assert {"spsdc-ga", "l00", "sk97"} <= set(controllers.names())
    assert "arm2dof" in robot_models.names()
    for name in drive_profiles.names():
        assert drive_profiles.get(name).name == name


@pytest.mark.parametrize(
    ("file", "old", "new", "what", "listed"),
    [
        ("spsdc_ga.toml", 'kind = "spsdc-ga"', 'kind = "pid"', "controller 'pid'", "'sk97'"),
        ("robot_arm2dof.toml", 'model = "arm2dof"', 'model = "u5"', "model 'u5'", "'arm2dof'"),
    ],
)
def test_unknown_name_lists_what_is_installed(tmp_path, file, old, new, what, listed):
    text = (ROOT / "config" / file).read_text()
    p = write(tmp_path, file, text.replace(old, new))
    load = load_controller if file.startswith("spsdc") else load_robot
    with pytest.raises(ConfigError, match=f"unknown .*{what} .*installed: .*{listed}"):
        load(p)


def test_unknown_profile_lists_the_installed_ones(tmp_path):
    text = (ROOT / "config/demo.toml").read_text().replace("[run]\n", '[run]\nprofile = "nope"\n')
    p = write(tmp_path, "demo.toml", text)
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        write(tmp_path, f, (ROOT / "config" / f).read_text())
    with pytest.raises(ConfigError, match=r"unknown drive profile 'nope' \(installed: .*'cia402'"):
        load_run_config(p)


def test_a_cia402_rig_needs_no_protocol_or_sim_table(tmp_path):
    text = (ROOT / "config/sim_cia402.toml").read_text()
    cut = text[: text.index("[sim]")] + text[text.index("[telemetry]") :]
    assert "[protocol]" not in cut
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml", "cia402_drive.eds"):
        write(tmp_path, f, (ROOT / "config" / f).read_text())
    cfg = load_run_config(write(tmp_path, "rig.toml", cut))
    assert set(cfg.sections) == {"cia402"}
    assert cfg.q0 == (0.0, 0.0)  # no [sim]: the simulated arm starts hanging down
    with pytest.raises(AttributeError):
        _ = cfg.protocol
    # A [protocol] table for a profile not in use is still checked, key by key.
    bad = cut.replace("[safety]", "[protocol]\nnode_idz = [3, 4]\n\n[safety]")
    with pytest.raises(ConfigError, match=r"protocol: unknown key 'node_idz'"):
        load_run_config(write(tmp_path, "rig2.toml", bad))


def test_two_groups_may_not_share_a_node_id(tmp_path):
    text = (ROOT / "config/sim_mixed.toml").read_text().replace("node_ids = [2]", "node_ids = [1]")
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml", "cia402_drive.eds"):
        write(tmp_path, f, (ROOT / "config" / f).read_text())
    with pytest.raises(ConfigError, match=r"node 1 is in both cia402\.node_ids and protocol\."):
        load_run_config(write(tmp_path, "m.toml", text))
    text = (ROOT / "config/sim_mixed.toml").read_text().replace("joints = [2]", "joints = [1]")
    with pytest.raises(ConfigError, match="joint 1 is in two groups"):
        load_run_config(write(tmp_path, "m2.toml", text))


def test_hil_check_takes_every_shipped_config():
    """Run configs, experiments, robot and controller fragments: each checked as what it is.

    Without Pinocchio the configs of URDF robots (``config/robots/``) are left out."""
    no_pin = importlib.util.find_spec("pinocchio") is None
    for path in sorted((ROOT / "config").glob("*.toml")):
        if no_pin and '"robots/' in path.read_text():
            continue
        r = subprocess.run(
            [sys.executable, "-m", "hil.cli", "check", str(path)],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=60,
        )
        assert r.returncode == 0, (path.name, r.stderr)
        assert r.stdout.strip().endswith(f"{path}: ok"), (path.name, r.stdout)


def test_hil_check_runs_a_controller_fragments_tuning_check_on_a_robot(tmp_path):
    text = (
        (ROOT / "config/spsdc_ga.toml")
        .read_text()
        .replace("M_D = [50.0, 6.0]", "M_D = [50.0, 9.5]")
    )
    bad = write(tmp_path, "c.toml", text)
    cmd = [sys.executable, "-m", "hil.cli", "check", str(bad), "--robot"]
    r = subprocess.run(
        [*cmd, str(ROOT / "config/robot_arm2dof.toml")], capture_output=True, text=True
    )
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "(5)" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(cmd[:-1], capture_output=True, text=True)
    assert r.returncode == 0 and "tuning conditions not checked" in r.stdout


def test_a_missing_profile_plugin_is_named_not_its_table(tmp_path):
    """A config for a profile whose package is not installed: the profile is what is missing."""
    text = (ROOT / "config/demo.toml").read_text().replace("[run]\n", '[run]\nprofile = "odrv"\n')
    text += "\n[odrv]\nnode_ids = [1, 2]\n"
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        write(tmp_path, f, (ROOT / "config" / f).read_text())
    with pytest.raises(ConfigError, match=r"unknown drive profile 'odrv' \(installed: "):
        load_run_config(write(tmp_path, "demo.toml", text))
