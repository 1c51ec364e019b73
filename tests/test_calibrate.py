"""``hil calibrate``: zero and direction from the encoders, torque off, into [transmission]."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import threading

import can
import pytest
from can_helpers import ROOT, rig_config

from hil.calibrate import measure, with_transmission
from hil.errors import CalibrationError
from hil.plugins import load_simulator
from hil.protocols.robstride import MODE_RESET
from hil.runconfig import load_run_config
from hil.transmission import TransmissionConfig

LSB_DEG = math.degrees(8 * math.pi / 65535)  # the Robstride angle field's step, motor side


def _copy(tmp_path, q0=(10.0, -20.0)):
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        shutil.copy(ROOT / "config" / f, tmp_path / f)
    text = (ROOT / "config/sim_robstride.toml").read_text()
    text = text.replace("q0_deg = [0.0, 0.0]", f"q0_deg = [{q0[0]}, {q0[1]}]")
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def test_zero_from_current_against_the_twin_writes_the_table(tmp_path):
    """The arm held at (10°, −20°): the offsets that make that pose read zero are −10°,
    +20° (q = d·m/r + o with m = q0·r·d), to one step of the 16-bit angle field; the
    written file loads, its other tables untouched."""
    path = _copy(tmp_path)
    before = path.read_text()
    out = tmp_path / "calibrated.toml"
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "calibrate", "--config", str(path), "--sim",
         "--zero-from-current", "--out", str(out)],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "wrote [transmission]" in r.stdout
    cfg = load_run_config(out)
    tc = cfg.transmission
    assert tc.direction == (1, 1) and tc.ratio == (2.0, 1.0)
    assert not tc.directions_verified  # the configured directions, kept: not measured
    assert tc.offset_deg[0] == pytest.approx(-10.0, abs=LSB_DEG / 2)
    assert tc.offset_deg[1] == pytest.approx(20.0, abs=LSB_DEG)
    assert cfg.safety == load_run_config(path).safety
    assert path.read_text() == before  # --out: the input untouched
    assert not (tmp_path / "rig.toml.bak").exists()


def test_in_place_keeps_a_backup_and_a_closed_stdin_is_one_line(tmp_path):
    path = _copy(tmp_path)
    before = path.read_text()
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "calibrate", "--config", str(path), "--sim"],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 5 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--zero-from-current" in r.stderr and path.read_text() == before
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "calibrate", "--config", str(path), "--sim",
         "--zero-from-current"],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rig.toml.bak").read_text() == before
    assert load_run_config(path).transmission.offset_deg[0] == pytest.approx(-10, abs=0.02)


@pytest.fixture
def twin():
    """The rig's true transmission (joint 2 reversed, joint 1 zero at 5°) in the simulated
    motors; calibrate is given a config with the directions and offsets wrong."""
    true = rig_config(
        "config/sim_robstride.toml",
        transmission={"direction": [1, -1], "offset_deg": [5.0, 0.0]},
    )
    given = true.with_overrides(transmission={"direction": [1, 1], "offset_deg": [0.0, 0.0]})
    sim_bus = can.Bus(interface="virtual", channel=true.bus.channel)
    host_bus = can.Bus(interface="virtual", channel=true.bus.channel)
    (node,) = load_simulator().make_nodes(true, [sim_bus], lockstep=True)
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    yield given, node, host_bus
    node.stop()
    t.join(2)
    sim_bus.shutdown()
    host_bus.shutdown()


def _operator(node, moves):
    """Stands in for the person at the arm: each prompt moves the joints as scripted."""
    arm = node.plant.plant
    script = iter(moves)
    asked = []

    def prompt(text):
        asked.append(text)
        arm.q[:] = next(script)

    return prompt, asked


def test_guided_calibration_recovers_the_rigs_transmission(twin):
    """Zero pose, then each joint a few degrees positive: the reversed joint is found, the
    zero offsets are the rig's; no torque frame goes out and no motor is enabled."""
    given, node, bus = twin
    d5 = math.radians(5.0)
    prompt, asked = _operator(node, [[0.0, 0.0], [d5, 0.0], [0.0, 0.0], [0.0, d5]])
    cal = measure(given, [bus], prompt)
    assert asked[0] == "move joint 1 to its zero pose, press Enter"
    assert asked[1].startswith("move joint 1 a few degrees in its positive direction")
    tc = cal.transmission
    assert tc.direction == (1, -1)
    assert tc.directions_verified  # the operator's moves are the reference
    assert "directions_verified = true\n" in with_transmission("", tc)
    assert tc.offset_deg[0] == pytest.approx(5.0, abs=LSB_DEG / 2)
    assert tc.offset_deg[1] == pytest.approx(0.0, abs=LSB_DEG)
    assert node.counters.commands == 0 and node.counters.ignored_commands == 0
    assert all(m.mode == MODE_RESET for m in node.motors)


def test_a_joint_that_does_not_move_is_refused_by_name(twin):
    given, node, bus = twin
    prompt, _ = _operator(node, [[0.0, 0.0], [0.0, 0.0]])
    with pytest.raises(CalibrationError, match=r"joint 1 moved 0.00 deg"):
        measure(given, [bus], prompt)


def test_the_table_replaces_the_old_one_and_keeps_the_rest():
    text = (
        '# rig\n[run]\nprofile = "mit"\n\n[transmission]  # old\nratio = [8.0, 1.0]\n'
        "direction = [1, 1]\n\n[safety]\ntau_max = [1.0, 1.0]  # keep\n"
    )
    tc = TransmissionConfig(ratio=(8.0, 1.0), direction=(1, -1), offset_deg=(1.5, -2.0))
    new = with_transmission(text, tc)
    assert new.startswith('# rig\n[run]\nprofile = "mit"\n\n[transmission]\n')
    assert "direction = [1, -1]\noffset_deg = [1.5, -2.0]\n" in new
    assert new.endswith("\n[safety]\ntau_max = [1.0, 1.0]  # keep\n")
    assert new.count("[transmission]") == 1
    added = with_transmission('[run]\nprofile = "mit"\n', tc)
    assert added.endswith("\n\n" + new[new.index("[transmission]") : new.index("\n[safety]")])


PROFILES = ["demo.toml", "sim_mit.toml", "sim_odrive.toml", "sim_cia402.toml"]


@pytest.mark.parametrize("config", PROFILES)
def test_every_profile_calibrates_against_its_twin(tmp_path, config):
    """The default protocol, MIT, ODrive and CiA 402 twins read in a dry run: the held
    pose (the twins' q0 = 0) gives offsets within one encoder step of 0."""
    from hil.cli import main

    for f in ROOT.joinpath("config").iterdir():
        if f.suffix in (".toml", ".eds", ".dbc", ".json5"):
            shutil.copy(f, tmp_path / f.name)
    out = tmp_path / "cal.toml"
    assert main(["calibrate", "--config", str(tmp_path / config), "--sim",
                 "--zero-from-current", "--out", str(out)]) == 0  # fmt: skip
    tc = load_run_config(out).transmission
    assert all(abs(o) < 0.05 for o in tc.offset_deg), tc.offset_deg


def test_out_elsewhere_is_refused_before_anything_starts(tmp_path, capsys):
    from hil.cli import main

    path = _copy(tmp_path)
    rc = main(["calibrate", "--config", str(path), "--sim", "--zero-from-current",
               "--out", str(tmp_path / "sub" / "x.toml")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "beside" in err and len(err.strip().splitlines()) == 1


def _calibrate(path, *extra):
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", "calibrate", "--config", str(path), "--sim",
         "--zero-from-current", *extra],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip


def test_out_onto_an_existing_file_is_refused_without_force_and_backed_up_with_it(tmp_path):
    path = _copy(tmp_path)
    out = tmp_path / "cal.toml"
    out.write_text("# the operator's own file\n")
    r = _calibrate(path, "--out", str(out))
    assert r.returncode == 2, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "exists; --force writes over it" in line
    assert out.read_text() == "# the operator's own file\n" and "wrote" not in r.stdout
    r = _calibrate(path, "--out", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "cal.toml.bak").read_text() == "# the operator's own file\n"
    assert load_run_config(out).transmission.offset_deg[0] == pytest.approx(-10, abs=0.02)
    assert f"(backup {tmp_path / 'cal.toml.bak'})" in r.stdout


def test_in_place_runs_keep_every_version_the_original_first(tmp_path):
    """Two in-place runs: FILE.bak still holds the original, FILE-2.bak the first result."""
    path = _copy(tmp_path)
    original = path.read_text()
    assert _calibrate(path).returncode == 0
    first = path.read_text()
    assert first != original
    assert _calibrate(path).returncode == 0
    assert (tmp_path / "rig.toml.bak").read_text() == original
    assert (tmp_path / "rig.toml-2.bak").read_text() == first
