"""The ``hil`` command: one sub-command per job, errors as one line and an exit code."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from . import __version__
from .cliargs import Parser, UsageError, log_path, seconds
from .config import MAX_DURATION_S, MAX_EXPERIMENT_S, ConfigError
from .errors import CalibrationError, HilError, LogError
from .loaders import load_experiment
from .signals import interrupts, on_stop_signals
from .templates import resolve, shipped

if TYPE_CHECKING:
    from .rig import RunReport
    from .runconfig import RunConfig

DEFAULT_EXPERIMENT = "experiment_paper.toml"  # a shipped config (hil/templates.py)


def _out_dir(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{path}: cannot create the output folder: {exc.strerror or exc}") from None
    return path


def cmd_check(args: argparse.Namespace) -> int:
    """Any shipped kind of config, validated whole: experiment, run, robot or controller."""
    from .config import check_dimensions, read_toml
    from .loaders import load_controller, load_robot
    from .runconfig import load_run_config
    from .tuning import check, clamp_warnings

    args.config = resolve(args.config)
    tau_max: Sequence[float] | None = None  # a run config's safety.tau_max
    start: tuple[Any, ...] = ()  # a run's or experiment's start, duration, band and limits
    data = read_toml(args.config)
    kind = next((k for k in ("robot", "controller") if set(data) == {k}), "")
    for flag, wants in (("robot", "controller"), ("controller", "robot")):
        if getattr(args, flag) is not None and kind != wants:  # once silently ignored
            raise ConfigError(
                f"--{flag} goes with a {wants} file; {args.config} is "
                + (f"a {kind} file" if kind else "a run or experiment config, which names its own")
            )
    if "experiment" in data:
        if "certify" in data:  # an experiment with the ranges of a `hil certify` campaign
            from .certify import load_certify

            exp, _ = load_certify(args.config)
        else:
            exp = load_experiment(args.config)
        runs: list[tuple[Any, Any, float | None, Any, Any]] = [
            (exp.robot, gains, exp.period_s, exp.q_d, None) for gains in exp.controllers.values()
        ]
        start = (exp.q0, exp.duration_s, exp.settle_band_deg, None)
    elif set(data) == {"robot"}:
        robot = load_robot(args.config)
        plant = "validated" if robot.plant is not None else "none (real rig only)"
        print(
            f"robot {robot.model!r}: {robot.n} joints ({', '.join(robot.joints)}), "
            f"{robot.p} parameters, T = ({', '.join(f'{t:g}' for t in robot.torque_bounds)}) N m;"
            f" simulated plant: {plant}"
        )
        for note in robot.notes:
            print(f"  {note}")
        runs = []
        if args.controller is not None:
            gains = load_controller(resolve(args.controller))
            check_dimensions(robot, gains, args.controller)
            runs = [(robot, gains, None, None, None)]
    elif set(data) == {"controller"}:
        gains = load_controller(args.config)
        print(f"controller {gains.kind!r}: gains valid")
        runs = []
        if args.robot is not None:
            robot = load_robot(resolve(args.robot))
            check_dimensions(robot, gains, args.config)
            runs = [(robot, gains, None, None, None)]
        else:
            print("tuning conditions not checked: give the robot with --robot FILE")
    else:
        from .budget import bus_loads
        from .settling import SETTLE_BAND_DEG
        from .trial import RigLimits

        cfg = load_run_config(args.config)
        if "certify" in data:  # the ranges of a `hil certify` campaign on this rig
            from .certify import load_certify

            load_certify(args.config)
        runs = [(cfg.robot, cfg.gains, cfg.run.period_s, cfg.q_d, cfg.loop_timing())]
        tau_max = cfg.safety.tau_max
        sf = cfg.safety
        limits = RigLimits(sf.max_speed_deg_s, sf.soft_limits_deg, tuple(sf.tau_max))
        start = (cfg.q0, cfg.run.duration_s, SETTLE_BAND_DEG, limits)
        loads, notes = bus_loads(cfg)
        for line in [ld.line() for ld in loads] + [f"bus budget: {n}" for n in notes]:
            print(line)
    for robot, gains, period_s, q_d, timing in runs:
        move = _move(robot, gains, period_s, q_d, timing, start) if start else None
        report = check(robot, gains, period_s, q_d, timing, move)
        print("\n".join(report.lines()))
        for w in clamp_warnings(report, tau_max) if tau_max is not None else ():
            print(f"  warning: {w}")
    print(f"{args.config}: ok")
    return 0


def _move(
    robot: Any, gains: Any, period_s: float | None, q_d: Any, timing: Any, start: tuple[Any, ...]
) -> Any:
    """The run's move tried on the simulated arm (:mod:`hil.trial`), where there is one."""
    from .plugins import controllers
    from .regulation import Timing
    from .trial import move

    if period_s is None or controllers.get(gains.kind).linear is None:
        return None
    timing = timing or Timing.uniform(robot.n, 0, 0, "no drive profile: the CAN-free loop")
    q0, duration_s, band_deg, limits = start
    at = f"T_s = {period_s * 1e3:g} ms, {timing.text()}"
    delay = max(timing.total)
    return move(robot, gains, period_s, q0, q_d, delay, duration_s, band_deg, at, limits)


def cmd_tune(args: argparse.Namespace) -> int:
    """Gains for a robot file, or for a run config's robot, period, target, drive
    profiles' timing, start and speed limit (the config loaded whole, its controller
    file aside: that is what tune writes)."""
    from .config import read_toml
    from .loaders import load_robot
    from .regulation import Timing
    from .runconfig import load_run_config
    from .tune import RigRun, propose

    data = read_toml(args.config)
    if "run" in data:
        cfg = load_run_config(args.config, gains_for=placeholder_gains)
        robot, robot_path, q_d = cfg.robot, cfg.files[1], cfg.q_d
        period_s = args.period or cfg.run.period_s
        timing = cfg.loop_timing()
        sf = cfg.safety
        rig = RigRun(tuple(cfg.q0), sf.max_speed_deg_s, sf.soft_limits_deg, tuple(sf.tau_max),
                     cfg.run.duration_s)  # fmt: skip
    elif set(data) == {"robot"}:
        robot, robot_path, q_d = load_robot(args.config), args.config, None
        period_s, timing, rig = args.period or 0.0025, None, None
    else:
        raise ConfigError(f"{args.config}: expected a robot file or a run config")
    if args.delay is not None:
        timing = Timing.uniform(robot.n, args.delay, 0, "--delay")
    prop = propose(robot, period_s, q_d, strict=args.strict, timing=timing, rig=rig)
    text = prop.toml(robot_path.name, tune_command(args))
    if args.out is None:
        print(text, end="")
    else:
        try:
            args.out.write_text(text)
        except OSError as exc:
            raise ConfigError(f"--out {args.out}: cannot write ({exc.strerror})") from None
        print(f"wrote {args.out}")
    print("\n".join(prop.report.lines()), file=sys.stderr if args.out is None else sys.stdout)
    return 0


def tune_command(args: argparse.Namespace) -> str:
    """The ``hil tune`` command line that produced a proposal, for its file's header."""
    out = ["hil tune", args.config.as_posix()]
    out += [f"--period {args.period:g}"] if args.period is not None else []
    out += [f"--delay {args.delay}"] if args.delay is not None else []
    out += ["--strict"] if args.strict else []
    return " ".join(out)


def placeholder_gains(robot: Any) -> Any:
    """SP-SDc-ga gains of the robot's shape, standing in for the file ``hil tune`` writes."""
    from .controllers.spsdc_ga import SpsdcGaGains

    one, n = (1.0,), robot.n
    return SpsdcGaGains(
        kind="spsdc-ga", K_P=one * n, K_D=one * n, A=one * n, B=one * n, Gamma=one * robot.p,
        epsilon=1.0, M_P=one * n, M_D=one * n, M_a=one * robot.p,
    )  # fmt: skip


def cmd_paper(args: argparse.Namespace) -> int:
    from .paper import friction_block, paper_runs, remark1, remark1_line, run_all, with_friction
    from .plots import plot_paper
    from .trajectory import format_table

    exp = load_experiment(resolve(args.config) if args.config else shipped(DEFAULT_EXPERIMENT))
    runs, eps_m = paper_runs(exp)
    duration = args.duration if args.duration is not None else exp.duration_s
    out = _out_dir(args.out)
    trajs, summaries = run_all(exp, runs, duration)
    result: dict[str, Any] = {r.label: summaries[r.label] for r in runs if r.label == r.controller}
    figures = [out / "paper.png"]
    plot_paper(trajs, figures[0])
    tables = [format_table(summaries)]
    if eps_m is not None:
        result["remark1"] = remark1(runs, summaries, eps_m)
        tables.append(remark1_line(result["remark1"]))
    if args.friction:
        fexp = with_friction(exp)
        ftrajs, fsum = run_all(fexp, runs, duration)
        result["friction"] = friction_block(fexp, fsum)
        figures.append(out / "paper_friction.png")
        plot_paper(ftrajs, figures[1], title="with Coulomb friction and stiction")
        c = fexp.robot.plant
        tables.append(
            f"with friction (Coulomb {list(c.coulomb)} N m, static {list(c.static_level)} N m,"
            f" stick band {c.coulomb_velocity_scale:g} rad/s):\n" + format_table(fsum)
        )
        if eps_m is not None:
            tables.append(remark1_line(remark1(runs, fsum, eps_m)) + " (with friction)")
    try:
        (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    except OSError as exc:
        raise LogError(f"{out / 'summary.json'}: cannot write: {exc.strerror or exc}") from None
    print("\n".join(tables))
    print(f"wrote {out / 'summary.json'} and " + ", ".join(str(f) for f in figures))
    return 0


def cmd_certify(args: argparse.Namespace) -> int:
    from .certify import Options, certify, lines

    if args.scheduler is not None and args.scheduler.startswith("tcp://"):
        if not args.insecure_scheduler:
            raise ConfigError(
                f"--scheduler {args.scheduler}: a Dask scheduler runs the pickled code it is "
                "sent, and over plain TCP anyone who reaches it can send some: use tls:// "
                "(credentials from Dask's distributed.comm.tls config) or pass "
                "--insecure-scheduler"
            )
    elif args.insecure_scheduler:
        raise ConfigError("--insecure-scheduler goes with a --scheduler tcp://HOST:PORT")
    opts = Options(
        runs=args.runs,
        duration_s=args.duration,
        seed=args.seed,
        out=args.out,
        scheduler=args.scheduler,
        chunk=args.chunk,
        workers=args.workers,
        no_check=args.no_check,
        quiet=args.quiet,
        controllers=tuple(args.controller or ()),
        dashboard=args.dashboard,
    )
    report = certify(args.config, opts)
    print("\n".join(lines(report)))
    print(f"wrote {args.out / 'report.json'} and {args.out / 'report.png'}")
    failed = [n for n, r in report["controllers"].items() if r["verdict"] != "pass"]
    return EXIT_CERTIFY_FAILED if failed else 0


def _count(lo: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {text}")
        return v

    return parse


def _scheduler(text: str) -> str:
    scheme, _, rest = text.partition("://")
    host, sep, port = rest.rpartition(":")
    if scheme not in ("tls", "tcp") or not sep or not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected tls://HOST:PORT, got {text!r}")
    return text


DEFAULT_DEMO = "demo.toml"  # a shipped config (hil/templates.py)


def _run_config(args: argparse.Namespace, default: str | None = None) -> RunConfig:
    from .runconfig import load_run_config

    if args.config is not None:
        path = resolve(args.config)
    elif default is not None:
        path = shipped(default)
    else:
        raise ConfigError("--config FILE is required")
    cfg = load_run_config(path)
    run: dict[str, object] = {}
    if getattr(args, "duration", None) is not None:
        run["duration_s"] = args.duration
    if getattr(args, "lockstep", False):
        run["lockstep"] = True
    if getattr(args, "dry_run", False):
        run["dry_run"] = True
    log: dict[str, object] = {}
    if getattr(args, "log_out", None) is not None:
        log["path"] = str(args.log_out)
        log["enabled"] = True
    if getattr(args, "no_log", False):
        log["enabled"] = False
    telemetry: dict[str, object] = {}
    if getattr(args, "no_telemetry", False):
        telemetry["enabled"] = False
    if getattr(args, "rt", False):
        from .realtime import rt_on

        cfg = dataclasses.replace(cfg, realtime=rt_on(cfg.realtime))
    if getattr(args, "controller", None) is not None:
        from .loaders import load_controller

        gains = load_controller(_controller_file(cfg.path, args.controller))
        cfg = dataclasses.replace(cfg, gains=gains)
    if getattr(args, "inject", None):
        from .faults import apply_injections

        cfg = apply_injections(cfg, args.inject)
    return cfg.with_overrides(run=run, log=log, telemetry=telemetry)


def _controller_file(config: Path, name: str) -> Path:
    """``--controller``: a TOML file, or an installed controller's file beside the config."""
    from .plugins import controllers

    if name.endswith(".toml"):
        return Path(name)
    controllers.get(name, "--controller")  # unknown: the error lists what is installed
    path = config.parent / f"{name.replace('-', '_')}.toml"
    if not path.is_file():
        raise ConfigError(f"--controller {name}: no {path} (give a controller TOML file)")
    return path


def _finish(args: argparse.Namespace, cfg: RunConfig, report: RunReport) -> int:
    from .rig import exit_status, summary_lines

    print("\n".join(summary_lines(cfg, report)), flush=True)
    code = exit_status(report)
    if report.interrupted:
        print(f"hil {args.command}: interrupted ({report.interrupted})", file=sys.stderr)
    return code


def cmd_demo(args: argparse.Namespace) -> int:
    cfg = _run_config(args, DEFAULT_DEMO)
    for g in cfg.groups:
        iface = cfg.bus_of(g).interface
        if iface not in ("virtual", "hil_inproc"):
            raise ConfigError(
                f"{cfg.path}: hil demo runs on an in-process bus ('virtual'); for "
                f"{iface!r} use hil sim and hil run in two processes"
            )
    return _finish(args, cfg, _started(cfg, with_sim=True, quiet=args.quiet))


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _run_config(args)
    return _finish(args, cfg, _started(cfg, with_sim=False, quiet=args.quiet))


def _started(cfg: RunConfig, with_sim: bool, quiet: bool) -> RunReport:
    """:func:`hil.rig.run`; a stop signal during its start-up is said in the summary's words
    (the run cleaned up before it raised: drives disabled, log closed)."""
    from .rig import run

    try:
        return run(cfg, with_sim=with_sim, quiet=quiet)
    except KeyboardInterrupt as exc:
        print(f"interrupted by {exc or 'a signal'} during start-up, before the first cycle: "
              "drives disabled, log closed", flush=True)  # fmt: skip
        raise


def cmd_sim(args: argparse.Namespace) -> int:
    """The simulated drives: one node per drive group, each its own device on the bus."""
    import threading

    from .api import serve_sim

    cfg = _run_config(args)
    lockstep = True if args.lockstep else None
    stop = threading.Event()
    mode = "lockstep" if (lockstep or cfg.sim.time_mode == "lockstep") else "realtime"
    with on_stop_signals(lambda signum: stop.set()), serve_sim(cfg, lockstep) as sim:
        for g, node in zip(cfg.groups, sim.nodes):
            print(
                f"hil sim: {len(node.drives)} {g.profile} drives (nodes "
                f"{', '.join(str(d.node) for d in node.drives)}) on "
                f"{cfg.bus_of(g).interface}:{cfg.bus_of(g).channel}, {mode}",
                flush=True,
            )
        while sim.running() and not stop.wait(0.2):
            pass
    print("hil sim: stopped", flush=True)
    for node in sim.nodes:
        print("hil sim: final " + _sim_report(node), flush=True)
    return 0


def _sim_report(node: Any) -> str:
    """JSON: each drive's state and torque, the plant's q/tau and the node's frame counters."""
    drives = [
        {"node": d.node, "state": getattr(d.state, "name", str(d.state)), "torque": d.torque}
        for d in node.drives
    ]
    if node.mode.value == "realtime":
        node.advance_realtime()  # the arm kept moving since the last frame: bring it to now
    plant = node.plant
    counters = dataclasses.asdict(node.counters) | {"bad_rx": node.bad_rx}
    return json.dumps(
        {"drives": drives, "q": plant.q, "tau": plant.tau, "t": plant.time, "counters": counters}
    )


def cmd_reset(args: argparse.Namespace) -> int:
    from .api import reset_drives

    states = reset_drives(_run_config(args))
    print("drives reset: " + ", ".join(f"joint {i + 1} {s}" for i, s in enumerate(states)))
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from .bus import open_bus
    from .calibrate import measure, refuse_existing_out, write
    from .runconfig import load_run_config

    cfg = _run_config(args)
    if args.out is not None and args.out.suffix != ".toml":
        raise ConfigError(f"--out {args.out}: give a .toml file")
    if args.out is not None and args.out.resolve().parent != cfg.path.resolve().parent:
        raise ConfigError(
            f"--out {args.out}: write it beside {cfg.path} (the config's own references, "
            "robot and controller files, resolve from its folder)"
        )
    refuse_existing_out(args.out, args.force)

    def ask(text: str) -> None:
        try:
            input(text + " ")
        except EOFError:
            raise CalibrationError(
                "stdin closed before the answer: run it at a terminal, or --zero-from-current"
            ) from None

    buses = [open_bus(cfg.bus_of(g)) for g in cfg.groups]
    nodes: list[Any] = []
    try:
        if args.sim:  # the config's simulated drives in this process, on their own handles
            from .plugins import load_simulator

            sim_buses = [open_bus(cfg.bus_of(g)) for g in cfg.groups]
            buses += sim_buses
            nodes = load_simulator().make_nodes(cfg, sim_buses, lockstep=True)
            for node in nodes:
                threading.Thread(target=node.run, name="firmware-sim", daemon=True).start()
        cal = measure(cfg, buses[: len(cfg.groups)], None if args.zero_from_current else ask)
    finally:
        for node in nodes:
            node.stop()
        for b in buses:
            b.shutdown()
    target, backup = write(cfg.path, args.out, cal.transmission, args.force)
    load_run_config(target)  # what was written loads as a run config
    tc = cal.transmission
    for j, (d, o, m) in enumerate(zip(tc.direction, tc.offset_deg, cal.zero_motor)):
        print(f"joint {j + 1}: direction {d:+d}, offset_deg {o:.4f} (motor reads {m:+.5f} rad)")
    print(f"wrote [transmission] to {target}" + (f" (backup {backup})" if backup else ""))
    return 0


_CONFIG_HELP = "a TOML file, or the name of a shipped config (demo.toml; see hil init)"


def cmd_init(args: argparse.Namespace) -> int:
    from .templates import init

    written = init(args.dir, force=args.force)
    print(f"wrote {len(written)} templates to {args.dir}: " + ", ".join(p.name for p in written))
    return 0


def _add_run_options(
    p: argparse.ArgumentParser, config_required: bool, default: str | None = None
) -> None:
    p.add_argument(
        "--config",
        type=Path,
        required=config_required,
        default=None,
        help=f"run config: {_CONFIG_HELP}" + (f" (default: shipped {default})" if default else ""),
    )
    p.add_argument(
        "--duration",
        type=seconds(MAX_DURATION_S, zero="until stopped"),
        default=None,
        help="seconds (0: until Ctrl-C or SIGTERM, which exit 130)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no real time: one period per SYNC, as fast as possible",
    )
    p.add_argument(
        "--out",
        dest="log_out",
        metavar="FILE.mcap",
        type=log_path,
        default=None,
        help="MCAP log path",
    )
    p.add_argument("--no-log", action="store_true", help="do not record an MCAP log")
    p.add_argument("--no-telemetry", action="store_true", help="do not publish on Zenoh")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument(
        "--rt",
        action="store_true",
        help="real-time options: SCHED_FIFO, CPU pinning, mlockall, no GC (warns if refused)",
    )


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="hil", description="HIL stack for bounded-input robot control over CAN")
    ap.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "check",
        help="validate a config; check its controllers against the paper's tuning conditions",
    )
    p.add_argument(
        "config", type=Path, help=f"an experiment, run, robot or controller config: {_CONFIG_HELP}"
    )
    p.add_argument(
        "--robot", type=Path, default=None, help="for a controller file: check it on this robot"
    )
    p.add_argument(
        "--controller",
        type=Path,
        default=None,
        help="for a robot file: check this controller file on it",
    )
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("tune", help="propose SP-SDc-ga gains for a robot (a controller TOML)")
    p.add_argument("config", type=Path, help="a robot file, or a run config (its period, q_d)")
    p.add_argument("--out", type=Path, default=None, help="write the controller TOML here")
    p.add_argument(
        "--period", type=seconds(0.1), default=None, help="sample period, s (default 0.0025)"
    )
    p.add_argument(
        "--strict", action="store_true", help="also satisfy (8): epsilon = 0.9 eps_M (slow)"
    )
    p.add_argument(
        "--delay",
        type=_count(0),
        default=None,
        help="periods of actuation delay (default: a run config's drive profiles', else 0)",
    )
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("paper", help="run the paper's experiment (no CAN) and plot it")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help=f"experiment config: {_CONFIG_HELP} (default: shipped {DEFAULT_EXPERIMENT})",
    )
    p.add_argument(
        "--duration",
        type=seconds(MAX_EXPERIMENT_S),
        default=None,
        help="seconds (default: config)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("out/paper"), help="output folder (default: out/paper)"
    )
    p.add_argument(
        "--friction",
        action="store_true",
        help="also run every controller on the arm with Coulomb friction and stiction",
    )
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser(
        "certify", help="a Monte Carlo campaign of the closed loop over stated uncertainty"
    )
    p.add_argument(
        "config",
        type=Path,
        help="an experiment config with a [certify] table, or a run config (with or without)",
    )
    p.add_argument("--runs", type=_count(1), required=True, help="runs per controller")
    p.add_argument(
        "--duration",
        type=seconds(MAX_EXPERIMENT_S),
        default=None,
        help="seconds per run (default: [certify] duration_s, else the config's)",
    )
    p.add_argument("--seed", type=_count(0), default=0, help="the campaign's seed")
    p.add_argument("--out", type=Path, default=Path("out/certify"))
    p.add_argument(
        "--scheduler",
        type=_scheduler,
        default=None,
        metavar="tls://HOST:PORT",
        help="an existing Dask scheduler, over TLS with the credentials of Dask's config "
        "(default: a local cluster, or in process for one chunk)",
    )
    p.add_argument(
        "--insecure-scheduler",
        action="store_true",
        help="allow --scheduler tcp://: whoever reaches that scheduler can run code on it",
    )
    p.add_argument(
        "--dashboard",
        action="store_true",
        help="serve the local cluster's Dask dashboard on 127.0.0.1:8787 (or the next free "
        "port, printed; readable by any local process)",
    )
    p.add_argument(
        "--chunk",
        type=_count(1),
        default=None,
        help="runs per task (default: 1000 batched, a few per core run by run)",
    )
    p.add_argument(
        "--workers", type=_count(0), default=None, help="local cluster processes (0: in process)"
    )
    p.add_argument(
        "--no-check",
        action="store_true",
        help="run controllers that hil check refuses (reported as UNCERTIFIED)",
    )
    p.add_argument(
        "--controller",
        action="append",
        metavar="NAME",
        help="only this controller of the experiment (repeatable; default: certify.controllers)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_certify)

    p = sub.add_parser("demo", help="the simulated rig in one process, on the virtual bus")
    _add_run_options(p, config_required=False, default=DEFAULT_DEMO)
    p.add_argument(
        "--controller",
        default=None,
        metavar="NAME|FILE",
        help="an installed controller (its NAME.toml beside the config) or a controller TOML"
        " (default: the config's)",
    )
    p.add_argument(
        "--inject",
        action="append",
        metavar="NAME[=VALUE]",
        help="inject a fault ([faults] key or trigger, e.g. node_dies=1.5s, drop_rate=0.01);"
        " repeatable, see docs/faults.md",
    )
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="the control loop against drives on a CAN bus")
    _add_run_options(p, config_required=True)
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="commissioning: drives stay disabled, no torque is sent; u is logged",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sim", help="the simulated drives and arm, on a CAN bus")
    p.add_argument("--config", type=Path, required=True, help=f"run config: {_CONFIG_HELP}")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the arm advances one period per SYNC (default: the config's [sim] time_mode)",
    )
    p.set_defaults(func=cmd_sim)

    from .bench import add_bench_parser
    from .dbc import add_dbc_parser
    from .telemetry.replay import add_monitor_parser, add_replay_parser

    add_bench_parser(sub)
    add_dbc_parser(sub)
    add_replay_parser(sub)
    add_monitor_parser(sub)

    p = sub.add_parser(
        "calibrate",
        help="measure each joint's zero and direction, torque off; write [transmission]",
    )
    p.add_argument("--config", type=Path, required=True, help=f"run config: {_CONFIG_HELP}")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write the config with the new [transmission] here (default: in place); a file "
        "written over is kept as FILE.bak, FILE-2.bak...",
    )
    p.add_argument("--force", action="store_true", help="--out may name a file that exists")
    p.add_argument(
        "--zero-from-current",
        action="store_true",
        help="no prompts: the present pose is every joint's zero, directions as configured",
    )
    p.add_argument(
        "--sim", action="store_true", help="against the config's simulated drives, in-process"
    )
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("reset", help="clear the drives' latched faults")
    p.add_argument("--config", type=Path, required=True, help=f"run config: {_CONFIG_HELP}")
    p.set_defaults(func=cmd_reset)

    p = sub.add_parser("init", help="write editable copies of the shipped configs into DIR")
    p.add_argument("dir", type=Path, metavar="DIR", help="folder to write (created if missing)")
    p.add_argument("--force", action="store_true", help="overwrite files already in DIR")
    p.set_defaults(func=cmd_init)
    return ap


#: A command whose standard output was closed under it (128 + SIGPIPE, as a shell says).
EXIT_BROKEN_PIPE = 141
#: ``hil certify``: some run did not converge, ended in a limit cycle, exceeded T or would
#: trip the rig's safety (the report's ``verdict`` and ``failures``).
EXIT_CERTIFY_FAILED = 7


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return exc.exit_code
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        # The program itself (no argv) leaves the stop signals ignored: its summary is out
        # and its exit code decided; a second Ctrl-C while it exited made it die of it.
        with interrupts(then_ignore=argv is None):
            return func(args)
    except HilError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        why = f" ({exc})" if str(exc) else ""
        print(f"hil {args.command}: interrupted{why}", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # Standard output closed (`| head`, a terminal gone): a run stopped as on Ctrl-C
        # (its shutdown is in hil.rig.run's finally). Python's own flush at exit must not
        # fail again on the closed pipe.
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        print(f"hil {args.command}: standard output closed; stopped", file=sys.stderr)
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
