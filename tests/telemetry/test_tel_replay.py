"""`hil replay` on a log recorded from a real controller run, and reading damaged logs."""

from __future__ import annotations

import argparse
import csv
import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from tel_helpers import RIG, endpoint, free_port, record_controller_run

from hil.errors import ConfigError, LogError
from hil.telemetry.config import TelemetryConfig
from hil.telemetry.mcap_io import read_log, recover, to_trajectory
from hil.telemetry.replay import (
    add_monitor_parser,
    add_replay_parser,
    plot,
    publish,
    rerun,
    summary,
    write_csv,
)
from hil.telemetry.zenoh_io import open_session

CYCLES = 800
PERIOD = 0.0025


@pytest.fixture(scope="module")
def recorded(root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A log of SP-SDc-ga driven by a made-up q sequence, as the loop would write it."""
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    record_controller_run(root, path, CYCLES, skip_at=600)
    return path


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil")
    sub = ap.add_subparsers(dest="command", required=True)
    add_replay_parser(sub)
    add_monitor_parser(sub)
    return ap


def test_trajectory_and_summary(recorded: Path) -> None:
    log = read_log(recorded)
    traj = to_trajectory(log)
    assert traj.controller == "spsdc-ga" and traj.period_s == PERIOD
    assert traj.q.shape == (CYCLES, 2) and traj.theta_hat.shape == (CYCLES, 2)
    assert traj.torque_bounds == (150.0, 15.0)
    table = summary(log)
    assert table.splitlines()[0].startswith("controller") and "spsdc-ga" in table


def test_rerun_reproduces_u_exactly(recorded: Path) -> None:
    """Across skipped slots too: the controller stepped once per cycle that ran."""
    r = rerun(read_log(recorded))
    assert r.cycles == r.logged == CYCLES
    assert r.max_abs_du == 0.0


def test_cli_plot_csv_rerun(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png, out = tmp_path / "run.png", tmp_path / "csv"
    args = _parser().parse_args(
        ["replay", str(recorded), "--plot", str(png), "--csv", str(out), "--rerun"]
    )
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "spsdc-ga" in text and "max |u - logged u| = 0 N m" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (out / "joint_state.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == [
        "t [s]", "cycle", "q_0 [rad]", "q_1 [rad]", "q_d_0 [rad]", "q_d_1 [rad]",
        "q_err_0 [rad]", "q_err_1 [rad]",
    ]  # fmt: skip
    assert len(rows) == CYCLES + 1 and rows[1][1] == "0"
    with (out / "control.csv").open() as fh:
        head, first = next(csv.reader(fh)), next(csv.reader(fh))
    assert "clamped_1" in head and first[head.index("clamped_1")] in ("0", "1")
    events = (out / "events.csv").read_text().splitlines()
    assert events[0] == "t [s],level,code,text" and events[1] == "1.0,info,MARK,half way"
    assert {p.name for p in out.iterdir()} == {
        "joint_state.csv",
        "control.csv",
        "estimator.csv",
        "timing.csv",
        "events.csv",
    }


def test_csv_folder_unwritable_is_a_log_error(recorded: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(LogError, match="cannot create the CSV folder"):
        write_csv(read_log(recorded), blocker / "csv")


def test_plot_unwritable_is_a_log_error(recorded: Path, tmp_path: Path) -> None:
    with pytest.raises(LogError):
        plot(read_log(recorded), tmp_path / "missing" / "run.png")


def test_publish_options_need_publish(recorded: Path) -> None:
    args = _parser().parse_args(["replay", str(recorded), "--rate", "2"])
    with pytest.raises(ConfigError, match="--publish"):
        args.func(args)


@pytest.mark.zenoh
def test_publish_window_on_replay_keys(recorded: Path) -> None:
    port = free_port()
    listener = TelemetryConfig(rig=RIG, listen=(endpoint(port),))
    got: list[tuple[str, dict[str, Any]]] = []
    lock = threading.Lock()

    def on_sample(s: Any) -> None:
        with lock:
            got.append((str(s.key_expr), json.loads(s.payload.to_bytes())))

    session = open_session(listener)
    try:
        with session.declare_subscriber(f"hil/{RIG}/replay/**", on_sample):
            replayer = TelemetryConfig(listen=(), connect=(endpoint(port),))
            count = publish(read_log(recorded), replayer, rate=20.0, start=0.5, end=1.0)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                with lock:
                    if len(got) >= count:
                        break
                time.sleep(0.05)
    finally:
        session.close()
    assert count == 4 * 201 + 1  # cycles 200..400 on each per-cycle topic, plus the event
    assert 0 < len(got) <= count
    assert {k for k, _ in got} <= {
        f"hil/{RIG}/replay/{t}" for t in ("joint_state", "control", "estimator", "timing", "events")
    }
    assert all(0.5 <= m["t"] <= 1.0 for _, m in got)


def test_truncated_log_reads_up_to_the_tear_and_recovers(recorded: Path, tmp_path: Path) -> None:
    data = recorded.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) * 2 // 3])
    log = read_log(torn)
    assert not log.complete and log.metadata and log.attachments
    n = len(log.messages("/joint_state"))
    assert 0 < n < CYCLES
    fixed = tmp_path / "fixed.mcap"
    recover(torn, fixed)
    again = read_log(fixed)
    assert again.complete and again.topics == log.topics
    r = rerun(again)
    assert r.max_abs_du == 0.0 and r.cycles >= n - 1


def test_cli_recover_writes_a_sibling(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(recorded.read_bytes()[:-100])
    args = _parser().parse_args(["replay", str(torn), "--recover"])
    assert args.func(args) == 0
    assert "recovered" in capsys.readouterr().out
    assert read_log(tmp_path / "torn.recovered.mcap").complete


@pytest.mark.parametrize("content", [None, b"", b"not an mcap file at all", b"\x89MCAP0\r\n"])
def test_bad_files_are_one_line_log_errors(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(LogError) as exc:
        read_log(path)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)
    with pytest.raises(LogError):
        recover(path, tmp_path / "y.mcap")
    assert not (tmp_path / "y.mcap").exists()


def test_foreign_mcap_without_run_metadata(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(LogError, match="no 'run' metadata"):
        to_trajectory(read_log(path))


@pytest.mark.parametrize(
    "config,controller", [("demo.toml", "sk97"), ("demo.toml", "l00"), ("sim_mit.toml", None)]
)
def test_csv_columns_are_the_runs_own(
    root: Path, tmp_path: Path, config: str, controller: str | None
) -> None:
    """The estimator's columns are the controller's declared state (SK97 has no phi_c: its
    CSV export once died on a KeyError), the joint state's include the feedback the drives
    measured (MIT: dq, tau_meas, temp_c); every cell is the logged message's value."""
    import subprocess
    import sys

    from hil.controllers import make_controller
    from hil.model import make_model
    from hil.runconfig import load_run_config

    log = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "hil.cli", "demo", "--config", str(root / "config" / config),
           "--duration", "0.25", "--lockstep", "--no-telemetry", "--out", str(log)]  # fmt: skip
    cfg = load_run_config(root / "config" / config)
    if controller is not None:
        cmd += ["--controller", controller]
        from dataclasses import replace

        from hil.loaders import load_controller

        cfg = replace(cfg, gains=load_controller(root / "config" / f"{controller}.toml"))
    subprocess.run(cmd, check=True, capture_output=True, cwd=tmp_path)
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    data = read_log(log)
    write_csv(data, tmp_path / "csv")
    for topic, fields in [
        ("/estimator", [(name, w) for name, w in ctrl.state_layout()]),
        ("/joint_state", [("q", 2), ("q_d", 2), ("q_err", 2)]
         + ([(f, 2) for f in ("dq", "tau_meas", "temp_c")] if config == "sim_mit.toml" else [])),
    ]:  # fmt: skip
        with (tmp_path / "csv" / f"{topic[1:]}.csv").open() as fh:
            rows = list(csv.reader(fh))
        names = [h.split(" [")[0] for h in rows[0]]
        assert names == ["t", "cycle"] + [f"{n}_{i}" for n, w in fields for i in range(w)]
        msgs = data.messages(topic)
        assert len(rows) == len(msgs) + 1 == 101
        for row, m in zip(rows[1:], msgs):
            want = [m["t"], m["cycle"]] + [x for n, _ in fields for x in m[n]]
            assert [float(c) for c in row] == [float(x) for x in want]
