"""`hil certify`: bad input, what a campaign shows, exact worst-case replay, Dask scale-out."""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from can_helpers import run_recorded
from conftest import CONFIG

from hil.certify import Options, certify
from hil.certify.campaign import ChunkResult, execute, jobs
from hil.certify.spec import load_certify
from hil.cli import EXIT_CERTIFY_FAILED, main
from hil.runconfig import load_run_config
from hil.tuning import check

HEAD = f"""[experiment]
robot = "{CONFIG / "robot_arm2dof.toml"}"
controllers = {{ "spsdc-ga" = "{CONFIG / "spsdc_ga.toml"}", l00 = "{CONFIG / "l00.toml"}" }}
q_d_deg = [45.0, 45.0]
q0_deg = [0.0, 0.0]
duration_s = 10.0
period_s = 0.0025
"""


def write(tmp_path, certify_table, name="c.toml"):
    p = tmp_path / name
    p.write_text(HEAD + "\n[certify]\n" + certify_table)
    return p


def one_line_error(capsys, argv, code, *needles):
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


@pytest.mark.parametrize(
    ("table", "needles"),
    [
        ("mass_scale = [1.1, 0.9]\n", ("certify.mass_scale", "inverted")),
        ("q_c0 = []\n", ("certify.q_c0", "empty range")),
        ("q0_deg = [[0.0, 10.0], [20.0, -20.0]]\n", ("q0_deg[1]", "inverted")),
        ("masses = [0.9, 1.1]\n", ("unknown key 'masses'",)),
        ("encoder_counts = []\n", ("encoder_counts is empty",)),
        ("jitter_s = 0.003\n", ("jitter_s", "below the period")),
        ("stiction_ratio = [0.5, 1.0]\n", ("stiction_ratio", "below 1")),
        ('controllers = ["sk97"]\n', ("certify.controllers", "'sk97'")),
    ],
)
def test_bad_tables_are_one_line_exit_2(tmp_path, capsys, table, needles):
    p = write(tmp_path, table)
    one_line_error(capsys, ["certify", str(p), "--runs", "5"], 2, str(p), *needles)


def test_bad_command_lines_are_one_line_exit_2(tmp_path, capsys):
    p = write(tmp_path, "")
    one_line_error(capsys, ["certify", str(p), "--runs", "0"], 2, "--runs", ">= 1")
    one_line_error(capsys, ["certify", str(p), "--runs", "5", "--scheduler", "x:1"], 2, "tls://")
    one_line_error(
        capsys, ["certify", str(CONFIG / "experiment_paper.toml"), "--runs", "5"], 2, "[certify]"
    )


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_one_line_in_bounded_time(tmp_path, capsys):
    pytest.importorskip("distributed")
    p = write(tmp_path, "")
    addr = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    one_line_error(
        capsys,
        [
            *("certify", str(p), "--runs", "5", "--duration", "0.1"),
            "--scheduler",
            addr,
            "--insecure-scheduler",
        ],
        5,
        addr,
        "cannot reach",
    )
    assert time.monotonic() - t0 < 30


def test_the_refused_a1000_config_needs_no_check_and_does_not_converge(tmp_path, capsys):
    """T_s A σ'_D = 2.5 > 2: Euler's q_c filter is unstable, ϑ never settles (issue 13)."""
    cfg = CONFIG / "uncertified" / "certify_a1000.toml"
    one_line_error(
        capsys, ["certify", str(cfg), "--runs", "5"], 2, "discrete-time unstable", "--no-check"
    )
    out = tmp_path / "a"
    argv = ["certify", str(cfg), "--runs", "40", "--duration", "3", "--out", str(out)]
    assert main([*argv, "--no-check", "--quiet"]) == EXIT_CERTIFY_FAILED
    assert "UNCERTIFIED" in capsys.readouterr().out
    rep = json.loads((out / "report.json").read_text())["controllers"]["spsdc-ga"]
    assert rep["certificate"].startswith("refused:")
    assert rep["non_converged"] >= 30 and rep["verdict"] == "fail"


def test_spsdc_ga_keeps_its_certified_bound_and_l00_overshoots_t2(tmp_path, capsys):
    """Over friction, quantization, jitter, missed samples and delay SP-SDc-ga's |u_i| stays
    within `hil check`'s bound M_P + M_D + B^Ma_g (so below T_i); L00's u_2 at the paper's
    start already exceeds T_2 = 15 N m (by hand: k_P + k_D + β(G_dᵀ q̄)_2 > 19 N m)."""
    p = write(
        tmp_path,
        "mass_scale = [0.9, 1.1]\ncoulomb_scale = [0.0, 1.2]\nstiction_ratio = [1.0, 1.5]\n"
        "q0_deg = [[-180.0, 180.0], [-180.0, 180.0]]\ndq0_max_deg_s = 60.0\n"
        "q_c0 = [-1.0, 1.0]\nphi_c0 = [-10.0, 10.0]\nencoder_counts = [4096, 1048576]\n"
        "torque_lsb_Nm = [0.0001, 0.01]\njitter_s = 0.00025\nmissed_sample_p = 0.02\n"
        'delay = "both"\nworst_cases = 1\n',
    )
    rep = certify(p, Options(runs=60, duration_s=0.5, out=tmp_path / "o", chunk=60, workers=0))
    exp, _ = load_certify(p)
    T = np.array(exp.robot.torque_bounds)
    tuning = check(exp.robot, exp.controllers["spsdc-ga"], exp.period_s, exp.q_d)
    bound = np.array(tuning.input_bound)
    s = rep["controllers"]["spsdc-ga"]
    assert np.all(np.array(s["worst_margin_per_joint_Nm"]) >= T - bound - 1e-9)
    assert s["worst_margin_Nm"] > 0 and s["runs_beyond_T"] == 0
    qbar = -math.pi / 4
    u2_hand = 9.2 * math.tanh(20 * -qbar) + 2.7 * math.tanh(10 * 20 * -qbar) + 5 * 2 * -qbar
    l00 = rep["controllers"]["l00"]
    assert u2_hand > 19 and l00["runs_beyond_T_per_joint"][1] > 0
    assert (tmp_path / "o" / "report.png").stat().st_size > 10_000
    assert "worst margin so far" not in capsys.readouterr().err  # the line says it shorter
    assert s["worst_cases"][0]["draw"]["replayable"] is True  # delay, jitter, missed: all


def test_progress_line_on_stderr(tmp_path, capsys):
    p = write(tmp_path, 'controllers = ["spsdc-ga"]\nworst_cases = 0\n')
    argv = ["certify", str(p), "--runs", "20", "--chunk", "10", "--duration", "0.2"]
    # 0.2 s runs do not converge: the verdict fails, the progress lines are what is tested
    assert main([*argv, "--workers", "0", "--out", str(tmp_path / "o")]) == EXIT_CERTIFY_FAILED
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "10/20 runs" in err[0] and "20/20 runs" in err[1]
    assert all("worst margin" in ln and "ETA" in ln for ln in err)


REPLAYABLE = (
    'controllers = ["spsdc-ga"]\nmass_scale = [0.8, 1.2]\ncoulomb_scale = [0.5, 1.2]\n'
    "stiction_ratio = [1.0, 1.5]\nq0_deg = [[-60.0, 60.0], [-60.0, 60.0]]\n"
    "encoder_counts = [1048576]\ntorque_lsb_Nm = [0.0001]\nworst_cases = 1\n"
)


#: Everything a draw can vary besides the plant: start velocity and auxiliary states,
#: late and missed samples, the one-period delay.
TIMING = (
    "dq0_max_deg_s = 60.0\nq_c0 = [-1.0, 1.0]\nphi_c0 = [-10.0, 10.0]\njitter_s = 0.0005\n"
    'missed_sample_p = 0.05\ndelay = "on"\n'
)


@pytest.mark.parametrize("extra", ["", TIMING], ids=["start-at-rest", "every-draw"])
def test_a_worst_case_replays_exactly_over_can_in_lockstep(tmp_path, extra):
    """`hil demo` of the written worst case (CAN frames, the simulated drives, the host's
    loop) gives the campaign's margin for that draw. The arithmetic is the same operations
    in the same order on the same doubles (the wire's steps are exact multiples), so the
    two agree to rounding: 1e-9 N m is ~1e6 ulps of a 10 N m margin."""
    p = write(tmp_path, REPLAYABLE + extra)
    rep = certify(p, Options(runs=30, duration_s=1.0, out=tmp_path / "o", workers=0, quiet=True))
    case = rep["controllers"]["spsdc-ga"]["worst_cases"][0]
    assert case["draw"]["replayable"]
    cfg = load_run_config(tmp_path / "o" / "worst" / f"spsdc-ga-run{case['run']}" / "run.toml")
    assert cfg.sim.q0_deg == tuple(case["draw"]["q0_deg"])
    if extra:
        d = case["draw"]
        assert cfg.sim.dq0_deg_s == tuple(d["dq0_deg_s"]) and any(d["dq0_deg_s"])
        assert cfg.run.phi_c0 == tuple(d["phi_c0"]) and cfg.sim.actuation_delay_periods == 1
        assert d["missed_samples"] > 0 and d["max_jitter_s"] > 0
        assert cfg.faults.missed_sample_p == 0.05 and cfg.faults.sample_stream == case["run"]
    report, rec = run_recorded(cfg)
    assert report.stats.cycles == 400 and report.stats.stale_cycles == 0
    margin = np.min(np.array(cfg.robot.torque_bounds) - np.abs(rec["u"]), axis=0)
    assert margin == pytest.approx(case["margin_per_joint_Nm"], abs=1e-9)
    worst = rep["controllers"]["spsdc-ga"]["worst_margin_Nm"]
    assert np.min(margin) == pytest.approx(worst, abs=1e-9)


@pytest.mark.slow
def test_results_do_not_depend_on_chunking_or_workers(tmp_path):
    """Each run draws from its own seed: 3 chunks in process, 1 chunk, and a Dask cluster
    of a scheduler and two worker processes on 127.0.0.1 give the same per-run results."""
    pytest.importorskip("distributed")
    exp, spec = load_certify(write(tmp_path, REPLAYABLE + "dq0_max_deg_s = 30.0\n"))

    def campaign(chunk, workers=0):
        todo = jobs(exp, spec, "spsdc-ga", 30, chunk, 7, 0.25)
        return ChunkResult.concat(execute(todo, None, workers, lambda r, n: None))

    a, b = campaign(10), campaign(30)
    c = campaign(10, workers=2)  # certify's own local cluster (TLS, tests/test_certify_security.py)
    for r in (b, c):
        for f in ("min_margin", "min_margin_step", "settle_step", "final_error", "theta"):
            assert np.array_equal(getattr(a, f), getattr(r, f)), f
    other = ChunkResult.concat(
        execute(jobs(exp, spec, "spsdc-ga", 30, 10, 8, 0.25), None, 0, lambda r, n: None)
    )
    assert not np.array_equal(a.min_margin, other.min_margin)


def run_config_with(tmp_path, name, table, gains=None):
    """A shipped run config, its files by absolute path, with a ``[certify]`` table;
    ``gains``: controller lines (``{"K_P": "[...]"}``) replaced in a copy of its file."""
    text = (CONFIG / name).read_text()
    for key in ("robot", "controller"):
        ref = next(ln for ln in text.splitlines() if ln.startswith(f"{key} = "))
        path = CONFIG / ref.split(chr(34))[1]
        if key == "controller" and gains:
            lines = path.read_text().splitlines()
            for k, v in gains.items():
                lines = [f"{k} = {v}" if ln.startswith(f"{k} = ") else ln for ln in lines]
            path = tmp_path / f"gains_{name}"
            path.write_text("\n".join(lines) + "\n")
        text = text.replace(ref, f'{key} = "{path}"')
    p = tmp_path / name
    p.write_text(text + "\n[certify]\n" + table)
    return p


def test_an_n_dof_run_config_runs_one_by_one_and_its_worst_case_replays(tmp_path):
    """The 3-DOF URDF arm has no batched form: its runs go through the scalar closed loop
    (Pinocchio's ABA), and the worst case, every timing fault on, replays over CAN with
    the campaign's margin (same arithmetic as the 2-DOF case: 1e-9 N m). The shipped
    gains, tuned for the default protocol's drives, do not settle behind a period of delay
    (hil check refuses them there); half their K_P and K_D do."""
    table = (
        "q0_deg = [[-30.0, 30.0], [-30.0, 30.0], [-30.0, 30.0]]\n" + TIMING + "worst_cases = 1\n"
    )
    half = {"K_P": "[128.9, 217.5, 161.4]", "K_D": "[61.5, 78.9, 20.5]"}
    p = run_config_with(tmp_path, "arm3dof.toml", table, half)
    rep = certify(p, Options(runs=3, duration_s=0.5, out=tmp_path / "o", quiet=True))
    s = rep["controllers"]["spsdc-ga"]
    assert (
        s["engine"] == "scalar" and s["workers"] == 0 and len(s["worst_margin_per_joint_Nm"]) == 3
    )
    case = s["worst_cases"][0]
    folder = tmp_path / "o" / "worst" / f"spsdc-ga-run{case['run']}"
    assert (folder / "arm3dof.urdf").is_file()
    cfg = load_run_config(folder / "run.toml")
    assert cfg.robot.model == "urdf" and cfg.sim.actuation_delay_periods == 1
    report, rec = run_recorded(cfg)
    assert report.stats.cycles == 200 and report.stats.stale_cycles == 0
    margin = np.min(np.array(cfg.robot.torque_bounds) - np.abs(rec["u"]), axis=0)
    assert margin == pytest.approx(case["margin_per_joint_Nm"], abs=1e-9)


def test_the_scalar_path_gives_the_batch_s_figures(tmp_path):
    """Run by run (the fallback for what has no batched form) and batched, the same 2-DOF
    draws give the same per-run figures: two implementations, one closed loop."""
    from hil.certify.campaign import draws_of, scalar_runs, simulate

    exp, spec = load_certify(write(tmp_path, REPLAYABLE + TIMING))
    job = jobs(exp, spec, "spsdc-ga", 6, 6, 3, 0.5)[0]
    draws = draws_of(job, range(6))
    a, b = simulate(job, draws), scalar_runs(job, draws)
    assert np.allclose(a.min_margin, b.min_margin, rtol=0, atol=1e-9)
    assert np.allclose(a.final_error, b.final_error, rtol=0, atol=1e-9)
    for f in ("min_margin_step", "last_outside", "finite"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_what_a_run_config_campaign_cannot_do_is_one_line(tmp_path, capsys):
    p = run_config_with(tmp_path, "arm3dof.toml", "mass_scale = [0.9, 1.1]\n")
    one_line_error(capsys, ["certify", str(p), "--runs", "2"], 2, "certify.mass_scale", "2-DOF")
    one_line_error(capsys, ["check", str(p)], 2, "certify.mass_scale")
    one_line_error(
        capsys, ["certify", str(CONFIG / "robots" / "ur5e.toml"), "--runs", "2"], 2, "[run]"
    )


def test_the_actuation_delay_of_other_drive_profiles_is_refused(tmp_path, capsys):
    """The one-period delay is the default protocol's simulated drives': a MIT rig's twin
    would ignore it, so the run is refused before anything moves."""
    p = run_config_with(tmp_path, "sim_mit.toml", "")
    p.write_text(p.read_text().replace("[sim]\n", "[sim]\nactuation_delay_periods = 1\n", 1))
    argv = ["demo", "--config", str(p), "--lockstep", "--duration", "0.1", "--no-telemetry"]
    one_line_error(capsys, argv, 2, "sim.actuation_delay_periods", "'hil'")


@pytest.mark.parametrize(
    ("sim", "faults", "needles"),
    [
        ("actuation_delay_periods = 2\n", "", ("actuation_delay_periods", "0 (on receipt)")),
        ("dq0_deg_s = [1.0]\n", "", ("sim.dq0_deg_s", "2 entries")),
        ("", "sample_jitter_s = 0.003\n", ("sample_jitter_s", "below the period")),
        ("", "missed_sample_p = 1.0\n", ("missed_sample_p", "[0, 1)")),
    ],
)
def test_bad_replay_keys_are_one_line_exit_2(tmp_path, capsys, sim, faults, needles):
    p = run_config_with(tmp_path, "demo.toml", "")
    text = p.read_text().replace("[sim]\n", "[sim]\n" + sim, 1)
    p.write_text(text + ("\n[faults]\n" + faults if faults else ""))
    argv = ["demo", "--config", str(p), "--lockstep", "--duration", "0.1", "--no-telemetry"]
    one_line_error(capsys, argv, 2, *needles)


def test_a_run_config_campaign_takes_the_rig_s_wire_and_delay():
    """Without a [certify] table a run config's campaign draws start poses over the joint
    ranges on the rig as configured: its wire's steps, and CiA 402 drives' next-SYNC
    actuation as the one-period delay."""
    from hil.config import read_toml

    exp, spec = load_certify(CONFIG / "demo.toml")
    wire = read_toml(CONFIG / "demo.toml")["protocol"]
    assert spec.encoder_counts == (wire["counts_per_rev"],)
    assert spec.torque_lsb_Nm == (wire["torque_lsb"],) and spec.delay == "off"
    assert list(exp.controllers) == [read_toml(CONFIG / "spsdc_ga.toml")["controller"]["kind"]]
    assert load_certify(CONFIG / "sim_cia402.toml")[1].delay == "on"


def test_run_by_run_results_do_not_depend_on_chunking(tmp_path):
    """The n-DOF path keeps the per-run seeds: tasks of one run or of all give the same."""
    p = run_config_with(tmp_path, "arm3dof.toml", "dq0_max_deg_s = 30.0\njitter_s = 0.0005\n")
    exp, spec = load_certify(p)

    def campaign(chunk):
        todo = jobs(exp, spec, "spsdc-ga", 4, chunk, 11, 0.25)
        return ChunkResult.concat(execute(todo, None, 0, lambda r, n: None))

    a, b = campaign(1), campaign(4)
    for f in ("min_margin", "min_margin_step", "settle_step", "final_error", "theta"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.min_margin.shape == (3, 4)


# --------------------------------------------------------------------------- the verdict


def _verdict(tmp_path, capsys, p, *argv):
    out = tmp_path / "v"
    code = main(["certify", str(p), "--out", str(out), "--quiet", "--workers", "0", *argv])
    err = capsys.readouterr().err
    assert code in (0, EXIT_CERTIFY_FAILED), err
    return code, json.loads((out / "report.json").read_text())["controllers"]


def test_the_paper_s_gains_pass_and_a_large_elbow_K_D_ends_in_a_limit_cycle(tmp_path, capsys):
    """Same draws (start anywhere within ±30°, at rest): the paper's gains converge in
    every run (exit 0); with K_D = [50, 1000] (refused by hil check) the elbow ends in a
    limit cycle, reported with its amplitude and frequency per joint (exit 7). The figures
    equal those of the recorded run (:meth:`hil.batch.Motion.of`)."""
    from hil.batch import Motion
    from hil.certify.campaign import Job, draws_of, simulate, tail_steps

    table = 'controllers = ["spsdc-ga"]\nq0_deg = [[15.0, 75.0], [15.0, 75.0]]\nworst_cases = 0\n'
    code, rep = _verdict(tmp_path, capsys, write(tmp_path, table), "--runs", "8")
    assert code == 0 and rep["spsdc-ga"]["verdict"] == "pass", rep["spsdc-ga"]["failures"]
    ctrl = (
        (CONFIG / "spsdc_ga.toml").read_text().replace("K_D = [50.0, 8.0]", "K_D = [50.0, 1000.0]")
    )
    (tmp_path / "kd.toml").write_text(ctrl)
    head = HEAD.replace(f'"{CONFIG / "spsdc_ga.toml"}"', f'"{tmp_path / "kd.toml"}"')
    p = tmp_path / "kd_exp.toml"
    p.write_text(head + "\n[certify]\n" + table)
    code, rep = _verdict(tmp_path, capsys, p, "--runs", "8", "--no-check")
    s = rep["spsdc-ga"]
    assert code == EXIT_CERTIFY_FAILED and s["verdict"] == "fail"
    assert s["limit_cycles"] >= 4 and any("limit cycle" in f for f in s["failures"])
    cyc = s["limit_cycle_runs"][0]
    exp, spec = load_certify(p)
    job = Job(exp, spec, "spsdc-ga", 0, cyc["run"], cyc["run"] + 1, exp.duration_s)
    res = simulate(job, draws_of(job, [cyc["run"]]), record=True)
    ref = Motion.of(res.q, res.u, exp.period_s, tail_steps(job))
    assert cyc["amplitude_deg"] == pytest.approx(np.degrees(ref.tail_swing[:, 0]) / 2, rel=1e-9)
    tail_s = tail_steps(job) * exp.period_s
    assert cyc["frequency_hz"] == pytest.approx(ref.tail_reversals[:, 0] / (2 * tail_s))
    assert cyc["amplitude_deg"][1] > 0.5 and cyc["frequency_hz"][1] > 1.0  # the elbow swings


def test_runs_beyond_T_fail_the_verdict(tmp_path, capsys):
    """L00's u_2 exceeds T_2 = 15 N m at the paper's start (test above, by hand)."""
    p = write(tmp_path, 'controllers = ["l00"]\nworst_cases = 0\n')
    code, rep = _verdict(tmp_path, capsys, p, "--runs", "2", "--duration", "1")
    assert code == EXIT_CERTIFY_FAILED
    assert rep["l00"]["runs_beyond_T"] == 2 and "2 runs exceed T" in rep["l00"]["failures"]


def _rig_from_rest(tmp_path, name):
    """A shipped run config (its files found from anywhere) with a [certify] table whose
    one draw starts at rest at (0, 0), no worst cases written."""
    text = (CONFIG / name).read_text()
    p = tmp_path / "rig.toml"
    for key in ("robot", "controller"):
        ref = next(ln for ln in text.splitlines() if ln.startswith(f"{key} = "))
        text = text.replace(ref, f'{key} = "{CONFIG / ref.split(chr(34))[1]}"')
    p.write_text(text + "\n[certify]\nworst_cases = 0\nq0_deg = [[0.0, 0.0], [0.0, 0.0]]\n")
    return p


def test_a_run_that_would_trip_the_rig_s_safety_fails_the_verdict(tmp_path, capsys):
    """A run config's own [safety]: the run from its start, its peak speed and overshoot
    measured with the shipped limits (none tripped); with the speed limit at half that
    peak, and with the elbow's soft limit between its target and its overshoot, the same
    run fails the verdict on that limit."""
    p = _rig_from_rest(tmp_path, "sim_vcan.toml")
    code, rep = _verdict(tmp_path, capsys, p, "--runs", "1", "--duration", "3")
    s = rep["spsdc-ga"]
    cfg = load_run_config(p)
    assert code == 0 and s["safety_trips"] == {"speed": 0, "soft_limits": 0, "tau_max": 0}, s[
        "failures"
    ]
    peak = s["peak_speed_deg_s"]
    assert 50 < max(peak) < cfg.safety.max_speed_deg_s
    slow = {"max_speed_deg_s": round(max(peak) / 2, 1)}
    lim = [list(v) for v in cfg.safety.soft_limits_deg]
    top = s["q_range_deg"][1][1]  # the elbow overshoots its target of 45 deg
    assert top > 46.0
    lim[1][1] = round((45.0 + top) / 2, 2)  # between the target and the overshoot
    for table, key in ((slow, "speed"), ({"soft_limits_deg": lim}, "soft_limits")):
        q = tmp_path / f"{key}.toml"
        body = p.read_text().replace("[safety]", "[safety]\n" + "\n".join(
            f"{k} = {v!r}".replace("'", '"') for k, v in table.items()))  # fmt: skip
        q.write_text(_without_dupes(body, table))
        code, rep = _verdict(tmp_path, capsys, q, "--runs", "1", "--duration", "3")
        assert code == EXIT_CERTIFY_FAILED and rep["spsdc-ga"]["safety_trips"][key] == 1, key


def _without_dupes(body, table):
    """The [safety] table with ``table``'s keys once (the first, inserted, wins)."""
    seen: set[str] = set()
    out = []
    section = ""
    for ln in body.splitlines():
        if ln.startswith("["):
            section = ln
        key = ln.split("=")[0].strip()
        if section == "[safety]" and key in table:
            if key in seen:
                continue
            seen.add(key)
        out.append(ln)
    return "\n".join(out) + "\n"


def test_a_rig_s_worst_case_replays_through_the_rig_s_own_profile(tmp_path):
    """certify of the MIT rig: the worst case keeps its [mit] drives (their twin gives the
    period of delay: no sim.actuation_delay_periods), [transmission] and [safety], on
    virtual buses; it replays in lockstep without a fault, its margin within the MIT
    wire's torque step of the campaign's (the campaign has no model of that wire)."""
    src = (CONFIG / "sim_mit.toml").read_text()
    text = src
    for key in ("robot", "controller"):
        ref = next(ln for ln in text.splitlines() if ln.startswith(f"{key} = "))
        text = text.replace(ref, f'{key} = "{CONFIG / ref.split(chr(34))[1]}"')
    p = tmp_path / "mit.toml"
    p.write_text(text + "\n[certify]\nworst_cases = 1\nq0_deg = [[-20.0, 20.0], [-20.0, 20.0]]\n")
    rep = certify(p, Options(runs=2, duration_s=1.0, out=tmp_path / "o", quiet=True))
    case = rep["controllers"]["spsdc-ga"]["worst_cases"][0]
    cfg = load_run_config(Path(case["config"]))
    rig = load_run_config(p)
    assert [g.profile for g in cfg.groups] == ["mit"] and cfg.bus.interface == "virtual"
    assert cfg.safety == rig.safety and cfg.transmission == rig.transmission
    assert getattr(cfg.sim, "actuation_delay_periods", 0) == 0
    assert cfg.loop_timing().actuation_delay == (1, 1)
    report, rec = run_recorded(cfg)
    assert not report.faulted and report.stats.cycles == 400
    margin = np.min(np.array(cfg.robot.torque_bounds) - np.abs(rec["u"]), axis=0)
    assert margin == pytest.approx(case["margin_per_joint_Nm"], abs=0.05)


#: The motors' own torque ranges (N m at the motor), from T-Motor's AK datasheets as the
#: MIT profile's models give them: what the firmware applies at most.
AK_T_MAX = {"AK70-10": 25.0, "AK80-9": 18.0}


@pytest.mark.parametrize("rig", ["sim_vcan.toml", "sim_mit.toml"])
def test_margins_to_the_drives_own_limits(tmp_path, capsys, rig):
    """The report's margin to each drive's own torque limit: on the default protocol the
    limit the host gives (DRIVE_LIMIT = tau_max), so the same as to tau_max; on MIT
    motors the motor's field range times the gear ratio, at the joint."""
    p = _rig_from_rest(tmp_path, rig)
    _, rep = _verdict(tmp_path, capsys, p, "--runs", "1", "--duration", "1")
    s = rep["spsdc-ga"]
    cfg = load_run_config(p)
    if rig == "sim_vcan.toml":
        want = list(cfg.safety.tau_max)
    else:
        models, ratio = cfg.sections["mit"].models, cfg.transmission.ratio
        want = [AK_T_MAX[m] * r for m, r in zip(models, ratio)]
    assert s["drive_limit_Nm"] == pytest.approx(want, rel=1e-9)
    u_peak = [t - m for t, m in zip(cfg.safety.tau_max, s["worst_margin_tau_max_Nm"])]
    got = s["worst_margin_drive_limit_Nm"]
    assert got == pytest.approx([w - u for w, u in zip(want, u_peak)], abs=1e-9)
