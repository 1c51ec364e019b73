"""The ``hil`` command: one sub-command per job, errors as one line and an exit code."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from . import __version__
from .config import ConfigError, load_experiment
from .errors import HilError, LogError

DEFAULT_EXPERIMENT = Path("config/experiment_paper.toml")


def _out_dir(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{path}: cannot create the output folder: {exc.strerror or exc}") from None
    return path


def cmd_check(args: argparse.Namespace) -> int:
    from .tuning import check

    exp = load_experiment(args.config)
    for gains in exp.controllers.values():
        report = check(exp.robot, gains)
        print("\n".join(report.lines()))
    return 0


def cmd_paper(args: argparse.Namespace) -> int:
    from .experiment import run_experiment
    from .plots import plot_paper
    from .trajectory import format_table, summarize
    from .tuning import check

    exp = load_experiment(args.config)
    for gains in exp.controllers.values():
        check(exp.robot, gains)
    duration = args.duration if args.duration is not None else exp.duration_s
    if duration <= 0:
        raise ConfigError(f"--duration must be positive, got {duration:g}")
    out = _out_dir(args.out)
    trajs = {}
    summaries = {}
    for name in exp.controllers:
        t0 = time.perf_counter()
        trajs[name] = run_experiment(exp, name, duration_s=duration)
        wall = time.perf_counter() - t0
        summaries[name] = summarize(trajs[name], exp.settle_band_deg)
        print(f"ran {name}: {duration:g} s simulated in {wall:.2f} s", file=sys.stderr)
    try:
        (out / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    except OSError as exc:
        raise LogError(f"{out / 'summary.json'}: cannot write: {exc.strerror or exc}") from None
    plot_paper(trajs, out / "paper.png")
    print(format_table(summaries))
    print(f"wrote {out / 'summary.json'} and {out / 'paper.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="hil", description="HIL stack for bounded-input robot control over CAN"
    )
    ap.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("check", help="check a config against the paper's tuning conditions")
    p.add_argument("config", type=Path, help="experiment config (TOML)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("paper", help="run the paper's experiment (no CAN) and plot it")
    p.add_argument("--config", type=Path, default=DEFAULT_EXPERIMENT)
    p.add_argument("--duration", type=float, default=None, help="seconds (default: config)")
    p.add_argument("--out", type=Path, default=Path("out/paper"))
    p.set_defaults(func=cmd_paper)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except HilError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
