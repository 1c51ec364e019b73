"""A campaign's figures, its worst cases as run configs, ``report.json`` and ``report.png``."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..config import read_toml
from ..errors import LogError
from .campaign import ChunkResult, Job, draws_of, simulate
from .spec import Draw, steps_of


def summarize(job: Job, res: ChunkResult, runs: int) -> dict[str, Any]:
    """The figures of one controller's campaign (``res`` holds every run, in run order)."""
    exp, spec = job.exp, job.spec
    Ts = exp.period_s
    per_run = np.min(res.min_margin, axis=0)
    steps = steps_of(job.duration_s, Ts)
    hold = min(spec.converged_for_s, job.duration_s)
    settled = (res.settle_step >= 0) & ((steps - res.settle_step) * Ts >= hold - 1e-9)
    times = res.settle_step[settled] * Ts
    worst = int(np.argmin(per_run))
    joint = int(np.argmin(res.min_margin[:, worst]))
    theta_max = np.array(exp.robot.theta_bound)[:, None]
    pct = {f"p{p}": float(np.percentile(times, p)) for p in (50, 90, 99)} if times.size else {}
    negative = per_run < 0
    return {
        "runs": runs,
        "duration_s": job.duration_s,
        "seed": job.seed,
        "worst_margin_Nm": float(per_run[worst]),
        "worst_margin_run": worst,
        "worst_margin_joint": joint + 1,
        "worst_margin_time_s": float(res.min_margin_step[joint, worst] * Ts),
        "worst_margin_per_joint_Nm": [float(v) for v in np.min(res.min_margin, axis=1)],
        "runs_beyond_T": int(np.count_nonzero(negative)),
        "runs_beyond_T_per_joint": [int(v) for v in np.count_nonzero(res.min_margin < 0, axis=1)],
        "settle_band_deg": exp.settle_band_deg,
        "settle_by_s": spec.settle_by_s,
        "converged_for_s": hold,
        "share_settled_by": float(np.count_nonzero(times <= spec.settle_by_s) / runs),
        "settle_time_s": {
            **pct,
            "max": float(times.max()) if times.size else None,
            "mean": float(times.mean()) if times.size else None,
        },
        "non_converged": int(np.count_nonzero(~settled)),
        "non_converged_runs": [int(r) for r in np.flatnonzero(~settled)[:20]],
        "non_finite": int(np.count_nonzero(~res.finite)),
        "theta_outside_robot_bound": int(np.count_nonzero(np.any(res.theta > theta_max, axis=0))),
        "margin_histogram": _hist(per_run),
        "settle_histogram": _hist(times),
        **judged(job, res, settled),
    }


#: Peak to peak [deg] over a run's last window above which a run that did not converge
#: is reported as a limit cycle (the regulation campaign's criterion, docs/regulation.md).
SWING_DEG = 0.2


def judged(job: Job, res: ChunkResult, settled: np.ndarray) -> dict[str, Any]:
    """The verdict: every run converged, none beyond ``T``, none that would trip the rig's
    own safety (speed, soft limits, the host's ``tau_max`` clamp); the limit cycles among
    the runs that did not converge, with their amplitude and frequency per joint."""
    exp = job.exp
    failures = []
    out: dict[str, Any] = {}
    mo = res.motion
    assert mo is not None  # every engine keeps it (campaign.tail_steps)
    tail_s = mo.tail * exp.period_s
    swing = np.degrees(mo.tail_swing)
    cycling = ~settled & res.finite & np.any(swing > SWING_DEG, axis=0)
    runs = np.flatnonzero(cycling)
    out["limit_cycles"] = int(runs.size)
    out["limit_cycle_runs"] = [
        {
            "run": int(r),
            "amplitude_deg": [float(v) / 2 for v in swing[:, r]],
            "frequency_hz": [float(v) / (2 * tail_s) for v in mo.tail_reversals[:, r]],
        }
        for r in runs[:20]
    ]
    if runs.size:
        failures.append(f"{runs.size} runs end in a limit cycle")
    lim = exp.limits
    if lim is not None:
        speed = np.degrees(mo.peak_speed)
        lo = np.array([v[0] for v in lim.soft_limits_deg])[:, None]
        hi = np.array([v[1] for v in lim.soft_limits_deg])[:, None]
        tau_max = np.asarray(lim.tau_max)[:, None]
        trips = {
            "speed": np.any(speed > lim.max_speed_deg_s, axis=0),
            "soft_limits": np.any((np.degrees(mo.q_lo) < lo) | (np.degrees(mo.q_hi) > hi), axis=0),
            "tau_max": np.any(mo.u_peak > tau_max, axis=0),
        }
        out["safety_trips"] = {k: int(np.count_nonzero(v)) for k, v in trips.items()}
        out["peak_speed_deg_s"] = [float(v) for v in speed.max(axis=1)]
        out["q_range_deg"] = [
            [float(a), float(b)]
            for a, b in zip(np.degrees(mo.q_lo.min(axis=1)), np.degrees(mo.q_hi.max(axis=1)))
        ]
        out["max_speed_deg_s"] = lim.max_speed_deg_s
        u_peak = mo.u_peak.max(axis=1)
        out["worst_margin_tau_max_Nm"] = [float(v) for v in (tau_max[:, 0] - u_peak)]
        out["drive_limit_Nm"] = list(lim.drive_limit)
        out["worst_margin_drive_limit_Nm"] = [
            None if d is None else float(d - u) for d, u in zip(lim.drive_limit, u_peak)
        ]
        for k, v in out["safety_trips"].items():
            if v:
                failures.append(f"{v} runs would trip the rig's safety ({k})")
    non_converged = int(np.count_nonzero(~settled))
    if non_converged:
        failures.insert(0, f"{non_converged} runs did not converge")
    beyond = int(np.count_nonzero(np.min(res.min_margin, axis=0) < 0))
    if beyond:
        failures.append(f"{beyond} runs exceed T")
    out["verdict"] = "fail" if failures else "pass"
    out["failures"] = failures
    return out


def _hist(values: np.ndarray, bins: int = 30) -> dict[str, list[float]]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"counts": [], "edges": []}
    counts, edges = np.histogram(v, bins=bins)
    return {"counts": [int(c) for c in counts], "edges": [float(e) for e in edges]}


def worst_runs(res: ChunkResult, count: int) -> list[int]:
    """The ``count`` runs of least margin (lowest run index first among equals)."""
    per_run = np.min(res.min_margin, axis=0)
    return [int(r) for r in np.argsort(per_run, kind="stable")[:count]]


def toml_text(tables: dict[str, Any], prefix: str = "") -> str:
    """TOML for nested tables of numbers, strings, booleans and (nested) lists."""
    lines: list[str] = []
    subs = []
    for key, value in tables.items():
        if isinstance(value, dict):
            subs.append((key, value))
        elif value is not None:
            lines.append(f"{key} = {_toml_value(value)}")
    text = (f"[{prefix}]\n" if prefix and lines else "") + "".join(f"{ln}\n" for ln in lines)
    for key, value in subs:
        name = f"{prefix}.{key}" if prefix else key
        text += ("\n" if text else "") + toml_text(value, name)
    return text


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"TOML has no {v!r} here")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def _drawn_property1(exp: Any, d: Draw, stated: dict[str, Any]) -> dict[str, Any]:
    """Property 1 of the drawn arm (its ``H(q)`` and friction), where the model has them:
    a drawn arm heavier than the nominal one is beyond the stated ``μ_M``, which ``hil
    check`` refuses (the controller never reads Property 1; only the checks do)."""
    from ..model import make_model
    from ..regulation import property1_of

    model = make_model(dataclasses.replace(exp.robot, plant=d.plant))
    dyn = model.dynamics()
    if dyn is None:
        return stated
    got = property1_of(dyn, model.n, model.joint_ranges)
    return {**stated, **{k: float(v) for k, v in got.items()}}


def _default_run(job: Job, d: Draw, src: dict[str, Any]) -> dict[str, Any]:
    """An experiment's draw on the default protocol's simulated drives, its limits as wide
    as the certificate allows (an experiment has no rig)."""
    exp = job.exp
    return {
        "run": _run_table(job, d, src["experiment"]["q_d_deg"]),
        "bus": {"interface": "virtual", "channel": f"hil-certify-{d.run}"},
        "protocol": {
            "node_ids": list(range(1, exp.robot.n + 1)),
            "counts_per_rev": d.encoder_counts or 1 << 20,
            "torque_lsb": d.torque_lsb or 1e-4,
        },
        "safety": {
            "tau_max": list(exp.robot.torque_bounds),
            # As wide as the certificate allows: the reachable ranges (two turns without)
            "soft_limits_deg": [list(r) for r in exp.robot.joint_ranges_deg]
            if exp.robot.joint_ranges_deg is not None
            else [[-720.0, 720.0]] * exp.robot.n,
            "stale_limit": 5,
            "max_speed_deg_s": 3600.0,
        },
        "sim": _sim_table(d, {}, delay=True),
        **_quiet(job, d),
    }


def _rig_run(job: Job, d: Draw, src: dict[str, Any]) -> dict[str, Any]:
    """A run config's draw on that rig: its drive profiles (through their twins), buses
    (made virtual), transmission and ``[safety]`` as they are; the draw's start, plant
    (the robot file beside it) and timing faults. The delay is the profiles' own; only
    the default protocol's twin takes ``sim.actuation_delay_periods``."""
    out = {k: v for k, v in src.items() if k not in ("certify", "telemetry", "log", "faults")}
    base = job.exp.path.parent
    for name, table in list(out.items()):
        if isinstance(table, dict) and isinstance(table.get("eds"), str):  # CiA 402's file
            out[name] = {**table, "eds": str((base / table["eds"]).resolve())}
    out["run"] = {**src["run"], **_run_table(job, d, src["run"]["q_d_deg"])}
    out["bus"] = {"interface": "virtual", "channel": f"hil-certify-{d.run}"}
    if isinstance(src.get("buses"), dict):
        out["buses"] = {
            k: {"interface": "virtual", "channel": f"hil-certify-{d.run}-{k}"} for k in src["buses"]
        }
    profiles = {g.get("profile", "hil") for g in src["run"].get("drives", ()) or ()}
    profiles |= {src["run"].get("profile", "hil")} if "drives" not in src["run"] else set()
    out["sim"] = _sim_table(d, dict(src.get("sim", {})), delay=profiles == {"hil"})
    return {**out, **_quiet(job, d)}


def _run_table(job: Job, d: Draw, q_d_deg: Any) -> dict[str, Any]:
    return {
        "robot": "robot.toml",
        "controller": "controller.toml",
        "q_d_deg": q_d_deg,
        "period_s": job.exp.period_s,
        "duration_s": job.duration_s,
        "lockstep": True,
        "q_c0": list(d.q_c0),
        "phi_c0": list(d.phi_c0),
    }


def _sim_table(d: Draw, sim: dict[str, Any], delay: bool) -> dict[str, Any]:
    sim = {**sim, "time_mode": "lockstep", "q0_deg": list(d.q0_deg)}
    sim["dq0_deg_s"] = list(d.dq0_deg_s)
    if delay:
        sim["actuation_delay_periods"] = int(d.delay)
    return sim


def _quiet(job: Job, d: Draw) -> dict[str, Any]:
    """No telemetry, no log; the draw's late and missed samples as ``[faults]``."""
    faults = (
        {
            "seed": job.seed,
            "sample_stream": d.run,
            "sample_jitter_s": job.spec.jitter_s,
            "missed_sample_p": job.spec.missed_sample_p,
        }
        if d.jitter is not None or d.missed is not None
        else None
    )
    return {"telemetry": {"enabled": False}, "faults": faults, "log": {"enabled": False}}


def write_run_config(job: Job, d: Draw, folder: Path) -> Path:
    """The draw as a run config (robot, controller and sim files beside it) for `hil demo`:
    a run config's on its own rig (:func:`_rig_run`), an experiment's on the default
    protocol's simulated drives (:func:`_default_run`).

    It carries the plant's parameters and friction, the start state (``[sim] q0_deg``,
    ``dq0_deg_s``, ``[run] q_c0``, ``phi_c0``), the wire's quantization, the one-period
    delay (``sim.actuation_delay_periods``) and the late and missed samples (``[faults]``:
    the same :class:`hil.sample_faults.SampleFaults` stream as the campaign's). A draw
    with exact positions or torques (encoder or torque step 0) has no wire form and is
    marked not replayable.
    """
    exp = job.exp
    names = list(exp.controllers)
    src_robot, src_ctrl = exp.files[1], exp.files[2 + names.index(job.controller)]
    robot = dict(read_toml(src_robot)["robot"])
    plant = {k: v for k, v in dataclasses.asdict(d.plant).items() if v is not None}  # type: ignore[call-overload]
    robot["plant"] = plant
    if "property1" in robot:  # the drawn arm's own: the stated one bounds the nominal arm
        robot["property1"] = _drawn_property1(exp, d, dict(robot["property1"]))
    params = dict(robot.get("params", {}))
    urdf = src_robot.parent / params["urdf"] if isinstance(params.get("urdf"), str) else None
    if urdf is not None:  # copied beside the drawn robot.toml, as the controller file is
        robot["params"] = {**params, "urdf": urdf.name}
    src = read_toml(exp.path)
    run = _rig_run(job, d, src) if "run" in src else _default_run(job, d, src)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        head = "# drawn by hil certify: the campaign's arm for this run\n"
        (folder / "robot.toml").write_text(head + toml_text({"robot": robot}))
        (folder / "controller.toml").write_text(src_ctrl.read_text())
        if urdf is not None:
            shutil.copyfile(urdf, folder / urdf.name)
        header = (
            f"# hil certify worst case: {job.controller}, run {d.run} of seed {job.seed}"
            f"{'' if d.replayable else ' (NOT replayable exactly: ' + _unreplayable(d) + ')'}\n"
            f"# replay: hil demo --config {folder.name}/run.toml --lockstep\n"
        )
        (folder / "run.toml").write_text(header + toml_text(run))
    except OSError as exc:
        raise LogError(f"{folder}: cannot write the worst case: {exc.strerror or exc}") from None
    return folder / "run.toml"


def _unreplayable(d: Draw) -> str:
    parts = [("exact encoder", not d.encoder_counts), ("exact torque", not d.torque_lsb)]
    return ", ".join(name for name, on in parts if on)


def worst_cases(job: Job, res: ChunkResult, out: Path) -> tuple[list[dict[str, Any]], list[Any]]:
    """The worst runs again, recorded, and each written as a run config."""
    runs = worst_runs(res, job.spec.worst_cases)
    draws = draws_of(job, runs)
    if not draws:
        return [], []
    rec = simulate(job, draws, record=True)
    cases = []
    for b, d in enumerate(draws):
        path = write_run_config(job, d, out / "worst" / f"{job.controller}-run{d.run}")
        cases.append(
            {
                "run": d.run,
                "margin_Nm": float(np.min(rec.min_margin[:, b])),
                "margin_per_joint_Nm": [float(v) for v in rec.min_margin[:, b]],
                "config": str(path),
                "draw": d.summary(),
            }
        )
    return cases, [(d.run, rec.u[:, :, b]) for b, d in enumerate(draws)]  # type: ignore[index]


def plot(
    reports: dict[str, dict[str, Any]],
    traces: dict[str, list[Any]],
    torque_bounds: tuple[float, ...],
    period_s: float,
    path: Path,
) -> None:
    """Per controller: margin and settle-time histograms, the worst runs' u_i against ±T_i."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = len(reports)
    fig, axes = plt.subplots(rows, 4, figsize=(18, 3.6 * rows), squeeze=False)
    for ax, (name, rep) in zip(axes, reports.items()):
        for a, key, label in (
            (ax[0], "margin_histogram", "worst margin min(T_i - |u_i|) per run [N m]"),
            (ax[1], "settle_histogram", f"settle time (within {rep['settle_band_deg']:g}°) [s]"),
        ):
            h = rep[key]
            if h["counts"]:
                e = np.array(h["edges"])
                a.bar(e[:-1], h["counts"], width=np.diff(e), align="edge")
            a.set_xlabel(label)
            a.set_ylabel("runs")
        ax[0].axvline(0.0, color="r", lw=1)
        ax[0].set_title(
            f"{name}: {rep['runs']} runs, worst {rep['worst_margin_Nm']:.3f} N m, "
            f"{rep['non_converged']} not converged"
        )
        # the two joints of least margin (an n-DOF arm's others have room to spare)
        per_joint = rep["worst_margin_per_joint_Nm"]
        least = sorted(range(len(per_joint)), key=per_joint.__getitem__)[:2]
        for col, i in enumerate(sorted(least)):
            a = ax[2 + col]
            for run, u in traces.get(name, []):
                a.plot(np.arange(len(u)) * period_s, u[:, i], lw=0.8, label=f"run {run}")
            for s in (1, -1):
                a.axhline(s * torque_bounds[i], color="r", lw=1, ls="--")
            a.set_title(f"{name}: worst runs, u_{i + 1} against ±T_{i + 1}")
            a.set_xlabel("t [s]")
            a.set_ylabel(f"u_{i + 1} [N m]")
            if traces.get(name):
                a.legend(fontsize=7)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=90)
    except OSError as exc:
        raise LogError(f"{path}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def write_json(report: dict[str, Any], path: Path) -> None:
    try:
        path.write_text(json.dumps(report, indent=2) + "\n")
    except OSError as exc:
        raise LogError(f"{path}: cannot write: {exc.strerror or exc}") from None
