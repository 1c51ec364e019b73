"""The torque on the wire: toward zero, never beyond what was asked, and a scale that can carry
``tau_max`` (refused at load otherwise, so the wire never caps a torque silently)."""

from __future__ import annotations

import dataclasses
import math

import pytest
from can_helpers import ROOT, WireTap, demo_config, run_recorded
from hypothesis import given, settings
from hypothesis import strategies as st
from test_cia402 import rig  # noqa: F401 - the fixture
from test_cli_run import hil, write_config

from hil.loaders import load_controller
from hil.protocols.default import Codec, WireConfig

INT32_MAX = 2**31 - 1


@pytest.mark.parametrize(
    ("torque", "raw"),
    # With 2 N m per LSB: 15.9 N m is 7.95 LSB. Nearest would send 8 (16 N m, above T = 15).
    [(15.9, 7), (-15.9, -7), (15.0, 7), (-15.0, -7), (14.0, 7), (1.99, 0), (-1.99, 0)],
)
def test_a_coarse_lsb_sends_toward_zero(torque, raw):
    codec = Codec(WireConfig(torque_lsb=2.0))
    assert codec.torque_to_raw(torque) == raw
    node = codec.cfg.node_ids[0]
    msg = codec.decode(codec.torque_id(node), codec.encode_torque(node, torque, 5))
    assert msg.raw * 2.0 == 2.0 * raw  # type: ignore[union-attr]


@settings(max_examples=300, deadline=None)
@given(
    torque=st.floats(-200.0, 200.0, allow_nan=False),
    lsb=st.sampled_from([1e-4, 1e-3, 0.1, 0.3, 2.0, 0.005, 0.05]),
)
def test_the_wire_never_carries_more_than_asked(torque, lsb):
    codec = Codec(WireConfig(torque_lsb=lsb))
    wire = codec.raw_to_torque(codec.torque_to_raw(torque))
    assert abs(wire) <= abs(torque) and wire * torque >= 0
    assert abs(torque) - abs(wire) < lsb * (1 + 1e-9)  # and short of it by less than one LSB


def test_exact_multiples_of_the_lsb_survive():
    """0.3 / 0.1 is 2.9999999999999996 in floats: the request 3 × 0.1 still goes out as 3."""
    codec = Codec(WireConfig(torque_lsb=0.1))
    assert codec.torque_to_raw(3 * 0.1) == 3
    assert codec.torque_to_raw(-(3 * 0.1)) == -3


def test_l00_on_a_2_nm_lsb_never_puts_more_than_tau_max_on_the_wire():
    """L00 asks more than T₂ = 15 N m at start: clamped to tau_max = 15, then 7.5 LSB. Rounded
    to nearest, the wire carried 16 N m."""
    cfg = demo_config(run={"duration_s": 0.5}, protocol={"torque_lsb": 2.0})
    cfg = dataclasses.replace(cfg, gains=load_controller(ROOT / "config/l00.toml"))
    tap = WireTap(cfg)
    try:
        rep, rec = run_recorded(cfg)
    finally:
        tap.close()
    frames = tap.torques()
    assert rep.stats.clamp_events > 0  # the case this is about happened
    tau_max = dict(zip(cfg.protocol.node_ids, cfg.safety.tau_max))
    assert frames and all(abs(t) <= tau_max[node] for node, _, t in frames)
    assert max(abs(t) for node, _, t in frames if node == 2) == 14.0  # 15 toward zero
    # every frame of a cycle carries at most the torque the loop recorded for it
    asked = {int(c) & 0xFFFF: tau for c, tau in zip(rec["cycle"], rec["tau"])}
    for node, cycle, t in frames:
        if cycle in asked:
            a = asked[cycle][cfg.protocol.node_ids.index(node)]
            assert abs(t) <= abs(a) and abs(a) - abs(t) < 2.0, (node, cycle, t, a)


def test_cia402_target_torque_goes_toward_zero(rig):  # noqa: F811 - the fixture
    """0x6071 is per mille of the rated torque (50, 5 N m): 0.05 and 0.005 N m per unit.
    0.0999 N m is 1.998 units and -0.00999 N m -1.998: the drives apply 1 and -1 unit."""
    r = rig()
    r.io.startup(1.0, enable=True)
    r.cycle(0, (0.0999, -0.00999))
    r.io.begin_cycle(1)  # a synchronous RPDO acts at the next SYNC (CiA 301)
    assert r.plant.tau == pytest.approx([0.05, -0.005], rel=1e-12)
    r.io.disable(0.5)


@pytest.mark.parametrize(
    ("lsb", "expected"),
    [
        # (2^31 - 1) * 1e-9 N m = 2.147 N m, below tau_max[0] = 150 N m
        ("1e-9", "the torque field reaches only ±2.147 N m, below safety.tau_max[0] = 150 N m"),
        ("20.0", "one unit is more than safety.tau_max[1] = 15 N m"),
    ],
)
def test_check_refuses_a_torque_scale_that_cannot_carry_tau_max(tmp_path, lsb, expected):
    cfg = write_config(tmp_path, {"torque_lsb = 0.0001": f"torque_lsb = {lsb}"})
    r = hil("check", str(cfg))
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_check_accepts_the_coarsest_and_finest_scales_that_fit(tmp_path):
    finest = 150.0 / INT32_MAX * (1 + 1e-9)  # the field just reaches tau_max[0]
    for lsb in (repr(finest), "15.0"):
        cfg = write_config(tmp_path, {"torque_lsb = 0.0001": f"torque_lsb = {lsb}"})
        r = hil("check", str(cfg))
        assert r.returncode == 0, r.stdout + r.stderr
    assert math.isclose(INT32_MAX * finest, 150.0, rel_tol=1e-8)


def test_check_refuses_a_cia402_rated_torque_too_small_for_tau_max(tmp_path):
    """0x6071 reaches 32767 per mille: a 4 N m rated torque gives at most 131.068 N m."""
    cfg = write_config(
        tmp_path,
        {"rated_torque_nm = [50.0, 5.0]": "rated_torque_nm = [4.0, 5.0]"},
        base="sim_cia402.toml",
    )
    r = hil("check", str(cfg))
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cia402.rated_torque_nm[0] = 4 N m" in lines[0], r.stderr
    assert "±131.1 N m, below safety.tau_max[0] = 150 N m" in lines[0]
