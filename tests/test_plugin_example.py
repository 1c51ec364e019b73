"""The example plug-in package (tests/plugin_example), installed and used as a user would.

It adds a drive profile with its twin (``minidrive``), a controller (``satpd``) and a
robot model (``pendulum``) through entry points alone: no file of ``hil/`` or
``firmware_sim/`` knows of it. The package is pip-installed into a temporary folder and
the ``hil`` command runs with that folder on ``PYTHONPATH``; the in-process tests import
its modules from the source tree, where no entry point registers them.
"""

from __future__ import annotations

import importlib.util
import math
import os
import random
import shutil
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from conftest import ROOT

from hil.config import read_toml
from hil.errors import ConfigError, ProtocolError
from hil.protocols.state import DriveState

EXAMPLE = ROOT / "tests" / "plugin_example"
DEMO = EXAMPLE / "config" / "demo.toml"
ROBOT = ROOT / "config" / "robot_arm2dof.toml"
ROBOT_TABLE = read_toml(ROBOT)["robot"]
SATPD = EXAMPLE / "config" / "satpd.toml"


def _builds_without_isolation() -> bool:
    """setuptools can build a wheel here without fetching anything: it needs ``wheel``
    below 70.1 (its own ``bdist_wheel`` since)."""
    if importlib.util.find_spec("setuptools") is None:
        return False
    major, minor = (int(x) for x in version("setuptools").split(".")[:2])
    return (major, minor) >= (70, 1) or (
        major >= 61 and importlib.util.find_spec("wheel") is not None
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example installed by pip into a folder of its own (from a copy: a build leaves
    ``build/`` and ``*.egg-info`` beside its sources)."""
    tmp = tmp_path_factory.mktemp("plugin")
    src = tmp / "src"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    target = tmp / "site"
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target"]
    cmd += [str(target), str(src)]
    if _builds_without_isolation():
        cmd.append("--no-build-isolation")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return target


def hil(*args: str, site: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if site is not None:
        env["PYTHONPATH"] = str(site)
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=env,
    )


def _input_bound(gains: dict, robot: dict) -> list[float]:
    """``M_Pi + M_Di + Σ_j B_Gij |θ_j|``, from the files themselves."""
    # B_Gij = sup |G_ij(q)| over all angles: |sin q1|, |sin(q1 + q2)| reach 1 (eq. 14).
    rows = robot.get("regressor_bounds", [[1.0, 1.0], [0.0, 1.0]])
    bg = [sum(b * abs(t) for b, t in zip(row, robot["theta"])) for row in rows]
    return [mp + md + b for mp, md, b in zip(gains["M_P"], gains["M_D"], bg)]


# --------------------------------------------------------------------------- through `hil`
# Marked slow: the pip install they share takes 3 to 10 s on a busy machine.


@pytest.mark.slow
def test_demo_on_the_example_plugins_regulates(site, tmp_path):
    """The arm comes to rest where the physics puts it, through the example's protocol.

    At rest ``v = 0`` and the unsaturated P term balances what the fixed gravity
    compensation ``G(q)θ`` misses of the plant's gravity ``G(q)θ_p``:
    ``ē = −K_P⁻¹ G(q)(θ_p − θ)``, with ``θ_p`` from the plant's masses and lengths (the
    robot file's ``θ`` is rounded: ``ē`` is 0.002° and 0.004°). The band is two encoder
    counts plus the torque LSB's worth of error, over the last 0.25 s: the linearised
    closed loop at ``q_d`` (``M(q_d)`` from the plant, ``K_P``, ``K_D``, the 50 rad/s
    derivative, viscous friction) has its slowest mode at −4.8 ± 4.0j s⁻¹, so after the
    saturated approach (about 1 s) the transient is many time constants gone.
    """
    out = tmp_path / "x.mcap"
    r = hil(
        "demo", "--config", str(DEMO.relative_to(ROOT)), "--lockstep", "--duration", "3",
        "--no-telemetry", "--out", str(out), "--quiet", site=site,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "cycles 1200 " in r.stdout and "stale cycles 0" in r.stdout, r.stdout
    assert "foreign 0, bad 0, stale 0" in r.stdout, r.stdout

    from hil.telemetry.mcap_io import read_log

    log = read_log(out)
    assert log.config["run"]["profile"] == "minidrive"
    assert log.config["controller"]["kind"] == "satpd"
    joint_state, control = log.messages("/joint_state"), log.messages("/control")
    assert len(joint_state) == 1200

    wire = read_toml(DEMO)["minidrive"]
    lsb = (wire["torque_lsb"],) * 2
    _assert_at_rest([(m["q"], m["q_err"]) for m in joint_state[-100:]], lsb)
    bound = _input_bound(read_toml(SATPD)["controller"], ROBOT_TABLE)
    for msg in control:
        assert all(abs(u) <= b for u, b in zip(msg["u"], bound)), msg


MITVARIANT = EXAMPLE / "config" / "mitvariant.toml"


@pytest.mark.slow
def test_a_request_response_plugin_regulates_and_gets_faults_and_the_id_check(site, tmp_path):
    """mitvariant (hil_example/mitvariant.py), written against hil.extend and
    firmware_sim.extend alone: its lockstep demo settles; dropping its replies by role
    (``frames=state``, declared in its CAN ids) makes stale cycles and nothing else; a
    role it has not is refused; its reply id over CiA 402 node 1's TPDO1 is refused by
    hil check. None of that is code of its own: only its ids, declared."""
    cfg = str(MITVARIANT.relative_to(ROOT))
    r = hil("demo", "--config", cfg, "--lockstep", "--duration", "3", "--no-telemetry",
            "--no-log", site=site)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "settled within 1 deg" in r.stdout and "stale cycles 0" in r.stdout, r.stdout
    quiet = ("--lockstep", "--no-telemetry", "--no-log", "--inject", "drop_rate=0.05")
    r = hil("demo", "--config", cfg, *quiet, "--duration", "2", "--inject", "frames=state",
            site=site)  # fmt: skip
    assert "inject_drop: sim bus" in r.stdout, r.stdout + r.stderr
    stale = int(r.stdout.split("stale cycles ")[1].split(",")[0])
    assert stale > 0 and "bad 0" in r.stdout, r.stdout
    r = hil("demo", "--config", cfg, *quiet, "--inject", "frames=heartbeat", site=site)
    assert r.returncode != 0 and "mitvariant profile has no heartbeat frames" in r.stderr
    # Joint 2 on mitvariant motor 2 answering on 0x17F + 2 = 0x181: CiA 402 node 1's TPDO1
    # (CiA 301: 0x180 + node) on the same bus.
    text = (EXAMPLE / "config" / "mixed.toml").read_text()
    text = text.replace(
        '{ profile = "minidrive", joints = [2] }', '{ profile = "mitvariant", joints = [2] }'
    )
    start, end = text.index("[minidrive]"), text.index("[safety]")
    text = text[:start] + "[mitvariant]\nnode_ids = [2]\nreply_base = 0x17F\n\n" + text[end:]
    text = text.replace('controller = "satpd.toml"', 'controller = "../../../config/spsdc_ga.toml"')
    clash = EXAMPLE / "config" / "clash.tmp.toml"
    clash.write_text(text)
    try:
        r = hil("check", str(clash.relative_to(ROOT)), site=site)
    finally:
        clash.unlink()
    assert r.returncode == 2, r.stdout + r.stderr
    assert "0x181" in r.stderr and "TPDO1" in r.stderr and "mitvariant" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.slow
def test_a_request_response_plugin_gets_a_dbc_from_its_layouts(site, tmp_path, monkeypatch):
    """``hil dbc`` of the mitvariant rig: cantools decodes the plug-in's own frames (its
    encoder, not the DBC's) to what it put in, and encodes a torque to the plug-in's bytes."""
    import cantools

    monkeypatch.syspath_prepend(str(EXAMPLE))
    from hil_example import mitvariant as mv

    out = tmp_path / "mv.dbc"
    r = hil("dbc", "--config", str(MITVARIANT.relative_to(ROOT)), "--out", str(out), site=site)
    assert r.returncode == 0, r.stdout + r.stderr
    db = cantools.database.load_file(out)
    reply = db.get_message_by_frame_id(0x7C0 + 2)
    got = reply.decode(mv.encode_reply(0.5, -1.25, 1, mv.COMMAND))
    assert got["Position"] == pytest.approx(0.5) and got["Velocity"] == pytest.approx(-1.25)
    assert str(got["State"]) == "ENABLED" and str(got["Answered"]) == "COMMAND"
    command = db.get_message_by_frame_id(1)
    raw = mv.encode_command(-7.3, 0.01)
    assert command.decode(raw)["Torque"] == pytest.approx(mv.decode_command(raw, 0.01))
    assert command.encode({"Torque": -7.3}) == raw


@pytest.mark.slow
def test_hil_dbc_names_a_profile_that_declares_no_layouts(site, tmp_path):
    """minidrive declares its CAN ids but no frame layouts: ``hil dbc`` says so in one
    line naming it, and writes nothing."""
    out = tmp_path / "x.dbc"
    r = hil("dbc", "--config", str(DEMO.relative_to(ROOT)), "--out", str(out), site=site)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "'minidrive'" in lines[0] and "layouts" in lines[0], lines
    assert not out.exists()


def _assert_at_rest(samples: list, torque_lsb: tuple[float, ...]) -> None:
    """Each ``(q, q_err)`` at the satpd equilibrium ``ē = −K_P⁻¹ G(q)(θ_p − θ)`` on the
    paper's arm, within two encoder counts (2^20 a turn) and a torque LSB through ``K_P``."""
    p = ROBOT_TABLE["plant"]
    theta_p = ((p["m1"] * p["lc1"] + p["m2"] * p["l1"]) * p["g"], p["m2"] * p["lc2"] * p["g"])
    d_theta = [tp - t for tp, t in zip(theta_p, ROBOT_TABLE["theta"])]
    K_P = read_toml(SATPD)["controller"]["K_P"]
    count = 2 * math.pi / (1 << 20)
    for q, q_err in samples:
        s1, s12 = math.sin(q[0]), math.sin(q[0] + q[1])  # G(q) of eq. 14
        rest = (-(s1 * d_theta[0] + s12 * d_theta[1]) / K_P[0], -(s12 * d_theta[1]) / K_P[1])
        for i in range(2):
            band = 2 * count + torque_lsb[i] / K_P[i]
            assert abs(q_err[i] - rest[i]) <= band, (i, list(q_err), rest, band)


@pytest.mark.slow
def test_check_runs_the_plugins_tuning_check(site, tmp_path):
    r = hil("check", str(DEMO), site=site)
    assert r.returncode == 0, r.stderr
    bound = _input_bound(read_toml(SATPD)["controller"], ROBOT_TABLE)
    assert "satpd: torque bounds T = (150, 15) N m" in r.stdout, r.stdout
    for i, name in enumerate(("shoulder", "elbow")):  # the per-joint certificate line
        assert f"joint {i + 1} ({name}):" in r.stdout, r.stdout
        row = r.stdout.split(f"joint {i + 1} ({name}):")[1].split("\n")[0].split()
        assert float(row[1]) == pytest.approx(bound[i], rel=1e-3), row

    # The robot-model plug-in, with the same controller plug-in: 1.5 + 1 + 1 * 2.0.
    r = hil(
        "check", str(EXAMPLE / "config" / "robot_pendulum.toml"),
        "--controller", str(EXAMPLE / "config" / "satpd_pendulum.toml"), site=site,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "robot 'pendulum': 1 joints (link), 1 parameters" in r.stdout, r.stdout
    assert r.stdout.split("joint 1 (link):")[1].split()[1] == "4.5", r.stdout

    # Gains that could ask for more than T: refused, in one line, before anything runs.
    bad = tmp_path / "satpd.toml"
    text = SATPD.read_text()
    bad.write_text(text.replace("M_P = [30.0, 3.0]", "M_P = [100.0, 3.0]"))
    over = _input_bound(read_toml(bad)["controller"], ROBOT_TABLE)[0]
    rig = tmp_path / "demo.toml"
    rig.write_text(
        DEMO.read_text().replace('"../../../config/', f'"{(ROOT / "config").as_posix()}/')
    )
    for args in (("check", str(rig)), ("demo", "--config", str(rig), "--lockstep")):
        r = hil(*args, site=site)
        assert r.returncode == 2, r.stdout + r.stderr
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
        assert "satpd joint 1 (shoulder): M_P + M_D + B_g < T fails" in r.stderr, r.stderr
        assert f"100 + 50 + 40.29 = {over:g} >= T = 150 N m" in r.stderr, r.stderr

    # A filter the period makes oscillate: check refuses it as the run would (it passed).
    fast = text.replace("bandwidth = [50.0, 50.0]", "bandwidth = [500.0, 500.0]")
    assert fast != text
    bad.write_text(fast)
    r = hil("check", str(rig), site=site)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stdout + r.stderr
    assert "satpd: bandwidth 500 rad/s needs a period below 0.002 s" in r.stderr, r.stderr


@pytest.mark.slow
def test_an_unknown_profile_lists_the_installed_ones(site, tmp_path):
    from hil.plugins import drive_profiles

    built_in = drive_profiles.names()  # this process has no example installed
    assert "minidrive" not in built_in
    cfg = tmp_path / "rig.toml"
    text = DEMO.read_text().replace('"../../../config/', f'"{(ROOT / "config").as_posix()}/')
    text = text.replace('"satpd.toml"', f'"{SATPD.as_posix()}"')
    cfg.write_text(text.replace('profile = "minidrive"', 'profile = "minidirve"'))
    r = hil("check", str(cfg), site=site)
    names = ", ".join(repr(n) for n in sorted({*built_in, "minidrive", "mitvariant"}))
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert f"run.profile: unknown drive profile 'minidirve' (installed: {names})" in r.stderr

    # Not installed: the name is unknown, and the list is the built-ins'.
    cut = text.index("[minidrive]")
    text = text[:cut] + text[text.index("[safety]") :]
    ours = SATPD.as_posix()
    cfg.write_text(text.replace(ours, (ROOT / "config" / "sk97.toml").as_posix()))
    r = hil("check", str(cfg))
    names = ", ".join(repr(n) for n in built_in)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert f"unknown drive profile 'minidrive' (installed: {names})" in r.stderr, r.stderr


@pytest.mark.slow
def test_a_minidrive_and_a_cia402_drive_share_a_bus(site, monkeypatch):
    """29-bit minidrive frames beside CANopen's 11-bit ones: each simulated drive counts the
    other's frames as foreign (per cycle at least SYNC, a set-point and a position each),
    misreads none, and both joints come to rest where the physics puts them."""
    from can_helpers import run_recorded

    from hil.runconfig import load_run_config

    monkeypatch.syspath_prepend(str(site))  # the installed example's entry points
    cfg = load_run_config(EXAMPLE / "config" / "mixed.toml").with_overrides(
        run={"lockstep": True, "duration_s": 3.0},
        bus={"channel": f"mixed-{os.getpid()}"},
        log={"enabled": False},
        telemetry={"enabled": False},
    )
    nodes: list = []
    rep, rec = run_recorded(cfg, sim_hook=nodes.append)
    assert not rep.faulted and rep.stats.cycles == 1200 and rep.stats.stale_cycles == 0
    assert [type(n).__name__ for n in nodes] == ["Cia402SimNode", "MiniDriveNode"]
    for node in nodes:
        assert node.counters.bad_frames == 0, node.counters
        assert node.counters.foreign_frames >= 3 * 1200, (type(node).__name__, node.counters)
    assert nodes[1].counters.rejected_setpoints == 0
    tables = read_toml(EXAMPLE / "config" / "mixed.toml")
    lsb = (tables["cia402"]["rated_torque_nm"][0] / 1000, tables["minidrive"]["torque_lsb"])
    _assert_at_rest([(q, q - rec["q_d"][-1]) for q in rec["q"][-100:]], lsb)


# --------------------------------------------------------------------------- in process


@pytest.fixture
def ex(monkeypatch: pytest.MonkeyPatch):
    """The example's modules, imported from the source tree (no entry point registered)."""
    monkeypatch.syspath_prepend(str(EXAMPLE))
    import hil_example.minidrive
    import hil_example.pendulum
    import hil_example.satpd

    return hil_example


def test_minidrive_frames_stay_off_canopen_and_refuse_corruption(ex):
    import can

    md = ex.minidrive
    codec = md.Codec(md.MiniDriveConfig(node_ids=(1, 2, 127)))
    ids = [codec.frame_id(k, n) for k in md.Kind for n in (0, 1, 2, 127)]
    assert min(ids) > 0x7FF and max(ids) <= 0x1FFFFFFF  # no 11-bit id: none of CiA 301's
    assert len(set(ids)) == len(ids)

    data = codec.encode_setpoint(2, -1.23456, 70_001)
    torque, cycle = codec.decode_setpoint(2, data)
    assert torque == pytest.approx(-1.23456, abs=0.5e-4) and cycle == 70_001 & 0xFFFF
    with pytest.raises(ProtocolError, match="check byte"):
        codec.decode_setpoint(1, data)  # another node's set-point
    for bit in range(8 * len(data)):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError):
            codec.decode_setpoint(2, flipped)
    with pytest.raises(ProtocolError, match="expected 7 bytes"):
        codec.decode_setpoint(2, data[:-1])
    q, c16, state = codec.decode_feedback(1, codec.encode_feedback(1, 2.5, 9, DriveState.ENABLED))
    assert abs(q - 2.5) <= math.pi / (1 << 20) and c16 == 9 and state is DriveState.ENABLED

    nmt_start_all = can.Message(arbitration_id=0x000, data=[1, 0], is_extended_id=False)
    same_number = can.Message(arbitration_id=codec.frame_id(md.Kind.SYNC), is_extended_id=False)
    assert codec.route(nmt_start_all) is None and codec.route(same_number) is None
    assert codec.route(can.Message(arbitration_id=codec.frame_id(md.Kind.STATUS, 127))) == (
        md.Kind.STATUS,
        127,
    )
    for bad in ({"base_id": 0x700}, {"base_id": 0x1F000001}, {"node_ids": (0,)}):
        with pytest.raises(ConfigError):
            md.MiniDriveConfig(**bad)


def test_minidrive_twin_is_as_strict_as_a_drive(ex):
    """Host and twin on a real in-process bus: what the drive must refuse, it refuses."""
    import can

    from firmware_sim.bus_node import NodeTiming, TimeMode
    from firmware_sim.plugin import PLUGIN as SIM
    from hil.loaders import load_robot

    md = ex.minidrive
    robot = load_robot(ROBOT)
    plant = SIM.make_plant(robot)
    plant.reset([0.0, 0.0])
    codec = md.Codec(md.MiniDriveConfig())
    channel = f"minidrive-{id(plant)}"
    host_bus = can.Bus(interface="hil_inproc", channel=channel)
    sim_bus = can.Bus(interface="hil_inproc", channel=channel)
    period, watchdog = 0.0025, 0.02
    node = md.MiniDriveNode(
        sim_bus, codec, plant, NodeTiming(period, TimeMode.LOCKSTEP, 1.0, watchdog, 0.1)
    )
    node.attach_inline()
    io = md.MiniDriveIO(host_bus, codec)
    try:
        io.startup(1.0, enable=True)
        assert io.drive_state == [DriveState.ENABLED] * 2
        io.begin_cycle(1)
        assert io.collect(1, 0.1)
        io.send_torques([1.0, 1000.0], 1)  # joint 2 beyond its T = 15 N m
        assert plant.tau == pytest.approx([1.0, 15.0])
        io.send_torques([5.0, 5.0], 1)  # a second set-point for the same SYNC
        io.send_torques([5.0, 5.0], 0)  # one answering an older SYNC
        assert node.counters.rejected_setpoints == 4 and plant.tau == pytest.approx([1.0, 15.0])

        io.begin_cycle(2)
        frame = bytearray(codec.encode_setpoint(1, 7.0, 2))
        frame[0] ^= 0x10  # corrupted on the way: the check byte no longer agrees
        host_bus.send(can.Message(arbitration_id=codec.frame_id(md.Kind.SETPOINT, 1), data=frame))
        host_bus.send(can.Message(arbitration_id=0x000, data=[1, 0], is_extended_id=False))
        assert node.counters.bad_frames == 1 and node.counters.foreign_frames == 1
        assert plant.tau[0] == pytest.approx(1.0)

        # No set-point for longer than the watchdog: torque off, TIMEOUT latched and reported.
        for k in range(3, 3 + round(watchdog / period) + 2):
            io.begin_cycle(k)
            io.collect(k, 0.1)
        assert plant.tau == [0.0, 0.0]
        assert io.drive_fault is not None and io.drive_fault.state is DriveState.TIMEOUT
        assert io.drive_fault.code == 0x8130  # the CiA 301 code the shared Drive reports
        io.reset(1.0)
        assert io.drive_state == [DriveState.DISABLED] * 2 and io.drive_fault is None
    finally:
        host_bus.shutdown()
        sim_bus.shutdown()


def test_satpd_keeps_its_bound_and_its_state_in_place(ex):
    """``|u_i| ≤ M_P + M_D + B_g`` whatever the measurements; declared state not rebound."""
    from hil.loaders import load_robot
    from hil.model import make_model

    robot = load_robot(ROBOT)
    table = read_toml(SATPD)["controller"]
    gains = ex.satpd.SatPdGains(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in table.items()})  # fmt: skip
    ctrl = ex.satpd.SatPd(make_model(robot), gains, 0.0025, (0.7, 0.7))
    bound = _input_bound(table, ROBOT_TABLE)
    lists = {name: getattr(ctrl, name) for name, _ in ctrl.state_layout()}
    assert [(n, len(v)) for n, v in lists.items()] == list(ctrl.state_layout())
    rng = random.Random(12)
    for _ in range(2000):
        u = ctrl.step([rng.uniform(-3.2, 3.2), rng.uniform(-3.2, 3.2)])
        assert all(abs(ui) <= b for ui, b in zip(u, bound)), u
    assert all(getattr(ctrl, n) is v for n, v in lists.items())
    with pytest.raises(ConfigError, match="needs a period below"):
        ex.satpd.SatPd(make_model(robot), gains, 0.05, (0.7, 0.7))


def test_pendulum_model_is_the_gradient_of_its_potential(ex):
    """Property 3 of the paper: ``G(q) = ∂ϒ/∂q`` and ``ϒ(q*) = 0``, with the encoder offset."""
    from hil.config import Property1, RobotConfig

    pend = ex.pendulum
    cfg = RobotConfig(
        model="pendulum", joints=("link",), torque_bounds=(5.0,), q_star_deg=(30.0,),
        theta=(2.0,), regressor_bounds=((1.0,),), theta_uncertainty=0.25,
        property1=Property1(0.05, 0.05, 0, 0.01, 0.01),
        params=pend.PendulumParams(hanging_deg=-20.0),
    )  # fmt: skip
    model = pend.Pendulum(cfg)
    assert model.potential([math.radians(30.0)]) == [pytest.approx(0.0, abs=1e-15)]
    assert model.regressor([math.radians(-20.0)]) == [[pytest.approx(0.0, abs=1e-15)]]
    h = 1e-6
    for q in (-2.0, -0.3, 0.0, 0.9, 3.0):
        dU = (model.potential([q + h])[0] - model.potential([q - h])[0]) / (2 * h)
        assert model.regressor([q])[0][0] == pytest.approx(dU, abs=1e-8)
    with pytest.raises(ConfigError, match="hanging_deg"):
        pend.PendulumParams(hanging_deg=200.0)
