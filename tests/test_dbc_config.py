"""`hil dbc --config`: the DBC of the user's own protocol settings, positions in radians."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cantools

from hil.protocols.default import Codec, DriveState, JointState, WireConfig

ROOT = Path(__file__).resolve().parent.parent


def _hil(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args],
        capture_output=True, text=True, timeout=60, cwd=cwd,
    )  # fmt: skip


def test_the_dbc_follows_the_configs_node_ids_and_resolution(tmp_path: Path) -> None:
    text = (ROOT / "config" / "demo.toml").read_text()
    text = text.replace("node_ids = [1, 2]", "node_ids = [5, 9]\nstate_base = 0x1A0")
    text = text.replace("counts_per_rev = 1048576", "counts_per_rev = 4096")
    for ref in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        text = text.replace(f'"{ref}"', f'"{(ROOT / "config" / ref).as_posix()}"')
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text)
    r = _hil("dbc", "--config", str(cfg), "--out", "mine.dbc", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    db = cantools.database.load_file(tmp_path / "mine.dbc", strict=True)
    names = {m.name for m in db.messages}
    assert {"JOINT_STATE_5", "JOINT_STATE_9", "TORQUE_CMD_9"} <= names
    assert not names & {"JOINT_STATE_1", "JOINT_STATE_2"}
    wire = WireConfig(node_ids=(5, 9), state_base=0x1A0, counts_per_rev=4096)
    # A quarter turn of joint 2 as its drive would send it, decoded by the DBC alone.
    arb, payload = Codec(wire).encode(
        JointState(node=9, counts=1024, cycle=7, state=DriveState.ENABLED, flags=0)
    )
    assert arb == 0x1A0 + 9
    frame = db.get_message_by_frame_id(arb)
    assert frame.name == "JOINT_STATE_9"
    assert frame.get_signal_by_name("position").unit == "rad"
    assert frame.decode(payload)["position"] == math.pi / 2
    comments = {n.name: n.comment for n in db.nodes}
    assert comments["DRIVE_5"] == "drive of joint 1" and comments["DRIVE_9"] == "drive of joint 2"


def test_a_bus_with_no_group_is_one_line(tmp_path: Path) -> None:
    r = _hil("dbc", "--config", str(ROOT / "config" / "sim_cia402.toml"), "--bus", "can9",
             cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert "can9" in r.stderr and not list(tmp_path.iterdir())


def test_each_bus_of_a_two_bus_rig_is_its_own_dbc(tmp_path: Path) -> None:
    """config/sim_two_buses.toml: the ODrive axis on [bus], the MIT motor on can1."""
    cfg = str(ROOT / "config" / "sim_two_buses.toml")
    names = {}
    for bus, out in (("", "can0.dbc"), ("can1", "can1.dbc"), (None, "both.dbc")):
        extra = () if bus is None else ("--bus", bus)
        r = _hil("dbc", "--config", cfg, *extra, "--out", out, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        db = cantools.database.load_file(tmp_path / out, strict=True)
        names[bus] = {m.name for m in db.messages}
    assert names[""] and all(n.startswith("Axis0_") for n in names[""])
    assert names["can1"] == {"MIT_CMD_2", "MIT_REPLY"}
    assert names[None] == names[""] | names["can1"]
