"""Fault injection by frame role on every drive profile, from the ids each one declares.

Before, ``hil demo --config config/sim_<x>.toml --lockstep --inject drop_rate=0.001`` was
refused on CiA 402, MIT, ODrive, moteus and Robstride (the default ``frames = ["state",
"torque"]`` named the default protocol's kinds only). Now ``frames`` names the roles of
the profile's declared CAN ids (:data:`hil.canids.ROLES`): a drive's position reply is a
state, a set-point a torque, ODrive's RTR poll a request. Each test here checks that the
role named is the one dropped: a position lost is a stale cycle the loop counts, a side
that sends no frame of the role named loses none.
"""

from __future__ import annotations

import re

import pytest
from can_helpers import DROPPY, rig_config

from hil.errors import ConfigError
from hil.rig import run

PROFILES = ("mit", "odrive", "moteus", "robstride", "cia402")


def _run(profile: str, **faults):
    cfg = rig_config(
        f"config/sim_{profile}.toml",
        run={"duration_s": 0.5, **DROPPY},
        faults={"seed": 3, **faults},
    )
    return run(cfg, with_sim=True, quiet=True, record=False)


@pytest.mark.parametrize("profile", PROFILES)
def test_dropped_replies_are_the_drives_positions(profile: str) -> None:
    """The drives' side, ``frames = ["state"]``: each dropped frame is a position the
    host waited for, so the loop counts stale cycles (at most one a dropped frame)."""
    rep = _run(profile, drop_rate=0.05, frames=["state"])
    (bus,) = rep.faults.buses
    assert not rep.faulted, rep.stats.fault
    assert bus.counters.dropped > 0
    assert 0 < rep.stats.stale_cycles <= bus.counters.dropped


@pytest.mark.parametrize("profile", PROFILES)
def test_a_role_the_side_does_not_send_is_never_dropped(profile: str) -> None:
    """Set-points are the host's: on the drives' side ``frames = ["torque"]`` drops none,
    even at rate 1, and no cycle goes stale."""
    rep = _run(profile, drop_rate=1.0, frames=["torque"])
    (bus,) = rep.faults.buses
    assert not rep.faulted, rep.stats.fault
    assert bus.counters.dropped == 0 and rep.stats.stale_cycles == 0


def test_odrive_s_poll_is_a_request() -> None:
    """The host's RTR on Get_Encoder_Estimates (ODrive CANSimple): dropped, the axis does
    not answer, the host counts the reply lost."""
    rep = _run("odrive", side="host", drop_rate=0.05, frames=["request"])
    (bus,) = rep.faults.buses
    assert bus.counters.dropped > 0
    assert rep.io_counters.extra["lost_replies"] == bus.counters.dropped
    assert not rep.faulted, rep.stats.fault


@pytest.mark.parametrize(
    ("profile", "frames", "expected"),
    [
        (
            "mit",
            ["heartbeat"],
            "the mit profile has no heartbeat frames (its frames: state, torque",
        ),
        ("moteus", ["config"], "the moteus profile has no config frames"),
        ("robstride", ["sync"], "the robstride profile has no sync frames"),
    ],
)
def test_a_role_the_profile_has_not_is_refused_in_one_line(
    profile: str, frames: list[str], expected: str
) -> None:
    with pytest.raises(ConfigError, match=re.escape(expected)):
        _run(profile, drop_rate=0.1, frames=frames)


def _roles(profile: str):
    from hil.canids import RoleMap

    cfg = rig_config(f"config/sim_{profile}.toml")
    ((prof, ctx),) = cfg.contexts()
    return RoleMap(prof.can_ids(ctx)), ctx.section


@pytest.mark.parametrize(
    ("profile", "frame", "role"),
    [
        # CiA 301 predefined connection set of node 1: TPDO1 0x181, RPDO1 0x201, SDO 0x601
        ("cia402", (0x181, False, False), "state"),
        ("cia402", (0x201, False, False), "torque"),
        ("cia402", (0x601, False, False), "config"),
        ("cia402", (0x080, False, False), "sync"),
        ("cia402", (0x701, False, False), "heartbeat"),
        # ODrive CANSimple: node 1 << 5 | 0x09 Get_Encoder_Estimates, polled by RTR
        ("odrive", (1 << 5 | 0x09, False, True), "request"),
        ("odrive", (1 << 5 | 0x09, False, False), "state"),
        ("odrive", (1 << 5 | 0x0E, False, False), "torque"),
        ("odrive", (1 << 5 | 0x01, False, False), "heartbeat"),
        # Robstride: type << 24 | data area 2 << 8 | target; the feedback's area 2 carries
        # mode, faults and the motor's id; the host's default id 0xFD
        ("robstride", (2 << 24 | 0x80 << 16 | 1 << 8 | 0xFD, True, False), "state"),
        ("robstride", (21 << 24 | 1 << 8 | 0xFD, True, False), "emcy"),
        ("robstride", (1 << 24 | 0x7FFF << 8 | 1, True, False), "torque"),
        # moteus: 0x8000 | host << 8 | servo to the servo, servo << 8 | host back
        ("moteus", (0x8000 | 0 << 8 | 1, True, False), "torque"),
        ("moteus", (1 << 8 | 0, False, False), "state"),
        # MIT: the motor's id from the host, the master id back
        ("mit", (1, False, False), "torque"),
        ("mit", (0, False, False), "state"),
    ],
)
def test_roles_follow_the_vendors_id_layouts(profile: str, frame: tuple, role: str) -> None:
    import can

    roles, _ = _roles(profile)
    arb, ext, rtr = frame
    msg = can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=rtr, dlc=8)
    assert roles.role(msg) == role
