"""One meaning per CAN id on a bus: each profile's declared ids, and the check at load.

Before, two drive groups whose frames shared an id passed ``hil check``: CiA 402 node 1
(TPDO1 0x181) beside MIT motors answering on master id 0x181 was "ok", and the run
latched a misleading "no CiA 402 state (statusword 0xfff7)". The expected clashes below
come from the vendors' id layouts (CiA 301's predefined connection set, ODrive's
``node << 5 | cmd``, MIT's motor and master ids, moteus' ``source << 8 | dest``,
Robstride's target byte), not from the code under test; and every frame a simulated rig
of each profile puts on the wire must be one its profile declares.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import can
import pytest
from can_helpers import ROOT, SIM_CONFIGS, tapped_run

from hil.canids import CanId, RoleMap
from hil.errors import ConfigError
from hil.runconfig import RunConfig, load_run_config

MIXED = (ROOT / "config" / "sim_mixed.toml").read_text()
#: Joint 2 of the mixed rig (CiA 402 node 1 drives joint 1) on another profile.
SECOND = {
    "mit": '[mit]\nnode_ids = [2]\nmodels = ["AK80-9"]\nmaster_id = {id}\n',
    "odrive": "[odrive]\nnode_ids = [{id}]\n",
    "hil": "[protocol]\nnode_ids = [{id}]\ncounts_per_rev = 1048576\ntorque_lsb = 0.0001\n",
}


def mixed(tmp_path: Path, profile: str, value: int) -> Path:
    """config/sim_mixed.toml with joint 2 on ``profile`` (its id ``value``)."""
    text = MIXED.replace(
        '{ profile = "hil", joints = [2] }', f'{{ profile = "{profile}", joints = [2] }}'
    )
    start = text.index("[protocol]")
    end = text.index("[safety]")
    text = text[:start] + SECOND[profile].format(id=value) + "\n" + text[end:]
    for name in ("robot_arm2dof.toml", "spsdc_ga.toml", "cia402_drive.eds"):
        (tmp_path / name).write_text((ROOT / "config" / name).read_text())
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def test_the_issue_s_clash_is_refused_by_hil_check_in_one_line(tmp_path: Path) -> None:
    """CiA 402 node 1's TPDO1 is 0x180 + 1 (CiA 301); MIT motors answer on the master id."""
    p = mixed(tmp_path, "mit", 0x181)
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "check", str(p)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "0x181" in lines[0] and "TPDO1" in lines[0] and "MIT" in lines[0], lines[0]


@pytest.mark.parametrize(
    ("profile", "value", "meaning"),
    [
        ("mit", 0x000, "NMT"),  # an MIT reply on 0x000 is an NMT command to every CANopen node
        ("mit", 0x701, "heartbeat"),  # node 1's NMT error control, 0x700 + 1
        ("mit", 0x601, "SDO"),  # node 1's SDO request channel, 0x600 + 1
        ("odrive", 12, "TPDO1"),  # ODrive axis 12 owns 12 << 5 = 0x180 ... 0x19F, 0x181 in it
        ("odrive", 40, "RPDO4"),  # 40 << 5 = 0x500 ... 0x51F: node 1's RPDO4 0x500 + 1
    ],
)
def test_a_clash_with_canopen_s_predefined_ids_is_refused(
    tmp_path: Path, profile: str, value: int, meaning: str
) -> None:
    with pytest.raises(ConfigError, match=meaning):
        load_run_config(mixed(tmp_path, profile, value))


def test_ids_apart_load(tmp_path: Path) -> None:
    """MIT master id 0x7F0 and ODrive axis 13 (0x1A0 ... 0x1BF) touch no CiA 402 node 1 id."""
    for i, (profile, value) in enumerate((("mit", 0x7F0), ("odrive", 13))):
        (tmp_path / str(i)).mkdir()
        load_run_config(mixed(tmp_path / str(i), profile, value))


def test_the_default_protocol_beside_canopen_keeps_to_its_own_node(tmp_path: Path) -> None:
    """The default layout puts node n's frames on CANopen's ids of node n: node 2 beside
    CiA 402 node 1 loads (the shipped mixed rig); its SYNC 0x010 is refused as an MIT
    motor's id elsewhere (below)."""
    load_run_config(mixed(tmp_path, "hil", 2))


def test_the_default_protocol_s_sync_against_an_mit_motor() -> None:
    """SYNC 0x010 (the default layout) and MIT motor 0x10's command id: one id, two
    meanings; the unit check names both."""
    sync = CanId(0x010, "the default protocol's SYNC")
    mit = CanId(0x010, "the MIT command to motor 16")
    assert sync.overlaps(mit)


def test_blocks_and_widths() -> None:
    """Patterns: ODrive's block, Robstride's target byte, moteus' destination bits."""
    odrive_12 = CanId(12 << 5, "axis 12", mask=0x7E0)
    assert odrive_12.overlaps(CanId(0x181, "TPDO1 of node 1"))
    assert odrive_12.overlaps(CanId(0x19F, "last of the block"))
    assert not odrive_12.overlaps(CanId(0x1A0, "axis 13's first"))
    assert odrive_12.text() == "0x180-0x19f"
    # A Robstride motor 1 reads any 29-bit id with target byte 1: moteus' command to
    # servo 1 from host 0 (0x8000 | 0 << 8 | 1 = 0x8001) is, to it, a type-0 request.
    robstride_1 = CanId(0x01, "to motor 1", extended=True, mask=0xFF)
    assert robstride_1.overlaps(CanId(0x8001, "moteus command to servo 1", extended=True))
    assert not robstride_1.overlaps(CanId(0x01, "11-bit 0x001"))  # another width
    # moteus looks at the low 7 bits for its destination, prefix 0, either width.
    moteus_1 = CanId(1, "to servo 1", extended=True, mask=0x1FFF007F)
    assert not moteus_1.overlaps(CanId(3 << 24 | 0x01, "Robstride enable", extended=True))
    assert moteus_1.overlaps(CanId(0x0181, "an 29-bit 0x181", extended=True))
    # One service shared by two CANopen groups is not a clash; a different one is.
    nmt = CanId(0, "NMT", service="CiA 301 NMT")
    assert not nmt.overlaps(CanId(0, "NMT (another group)", service="CiA 301 NMT"))
    assert nmt.overlaps(CanId(0, "an MIT reply on master id 0"))


def _declared(cfg: RunConfig) -> list[CanId]:
    out: list[CanId] = []
    for prof, ctx in cfg.contexts():
        assert prof.can_ids is not None, f"profile {prof.name} declares no CAN ids"
        out += prof.can_ids(ctx)
    return out


def _covered(ids: list[CanId], m: can.Message) -> bool:
    probe = CanId(m.arbitration_id, "on the wire", extended=m.is_extended_id)
    return any(probe.overlaps(d) or (d.service and d.value == m.arbitration_id) for d in ids)


@pytest.mark.parametrize("name", sorted(SIM_CONFIGS))
def test_every_frame_on_the_wire_is_one_its_profile_declares(name: str) -> None:
    """A lockstep run from start-up to shutdown, the twins in the same process on a
    virtual bus, every frame either side sent tapped: each is among the declared ids,
    and has a role there (fault injection's ``frames``)."""
    cfg, rep, frames = tapped_run(SIM_CONFIGS[name])
    ids = _declared(cfg)
    assert not rep.faulted, rep.stats.fault
    assert len(frames) > 50
    stray = {(m.arbitration_id, m.is_extended_id) for m in frames if not _covered(ids, m)}
    assert not stray, [f"{a:#x}{' (29-bit)' if e else ''}" for a, e in sorted(stray)]
    roles = RoleMap(ids)
    unnamed = {(m.arbitration_id, m.is_remote_frame) for m in frames if roles.role(m) is None}
    assert not unnamed, [f"{a:#x}{' RTR' if r else ''}" for a, r in sorted(unnamed)]


def test_the_id_reference_is_generated_from_the_declarations() -> None:
    from hil.ids_doc import generated

    doc = ROOT / "docs" / "can_ids.md"
    assert doc.read_text() == generated(), (
        "docs/can_ids.md is stale: run `python -m hil.ids_doc docs/can_ids.md`"
    )
