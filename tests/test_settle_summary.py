"""A run's summary tells the truth about settling, and ``hil replay`` of its log agrees.

A run whose node died once printed "settled within 1 deg ... at t = 0.160 s" while its
last cycles were FAULT on stale feedback, and ``hil replay`` of the same log said "never"
with a final error of -43 deg: two definitions of settling. The expectations here come
from the log itself, read with the mcap library (not through the stack's reader): which
cycles were RUNNING, fresh and within 1 deg, and the last cycle's ``q - q_d``.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from can_helpers import init_demo

from hil.record import LoopState
from hil.settling import SettleTracker, settle_line

ROOT = Path(__file__).resolve().parent.parent


def _demo(tmp_path: Path, *extra: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    cfg = init_demo(tmp_path)
    out = tmp_path / "run.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "demo", "--config", str(cfg), "--lockstep",
         "--no-telemetry", "--out", str(out), *extra],
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )  # fmt: skip
    return r, out


def _replay(log: Path) -> str:
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "replay", str(log)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return r.stdout


def _cycles(log: Path) -> list[tuple[float, list[float], list[float], str, int]]:
    """Per logged cycle, from the raw MCAP: t, q, q_d, the loop's state, stale."""
    from mcap.reader import make_reader

    js: dict[int, dict] = {}
    tm: dict[int, dict] = {}
    with open(log, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(
            topics=["/joint_state", "/timing"]
        ):
            m = json.loads(message.data)
            (js if channel.topic == "/joint_state" else tm)[m["cycle"]] = m
    return [
        (js[c]["t"], js[c]["q"], js[c]["q_d"], tm[c]["state"], tm[c]["stale"])
        for c in sorted(js.keys() & tm.keys())
    ]


def _line(text: str, head: str) -> str:
    (line,) = [ln.strip() for ln in text.splitlines() if ln.strip().startswith(head)]
    return line


def test_a_run_whose_node_died_never_reports_settled_and_replay_says_the_same(tmp_path):
    r, log = _demo(tmp_path, "--duration", "2", "--inject", "node_dies=0.05s")
    assert r.returncode == 4, r.stderr  # the fault's exit status
    cycles = _cycles(log)
    assert cycles[-1][3] == "FAULT" and cycles[-1][4] == 1  # what the log says of the end
    said = _line(r.stdout, "settled within")
    assert "never" in said and "FEEDBACK_LOST" in said, said
    first_fault = next(t for t, *_, state, _s in cycles if state == "FAULT")
    assert f"latched at t = {first_fault:.3f} s" in said
    # the final error is the last logged cycle's q - q_d, and says the feedback is stale
    _t, q, q_d, *_ = cycles[-1]
    final = _line(r.stdout, "final error")
    got = [float(v) for v in re.findall(r"[+-]\d+\.\d+", final.split("at t")[0])]
    assert got == pytest.approx([math.degrees(a - b) for a, b in zip(q, q_d)], abs=1e-3)
    assert "feedback stale" in final
    replay = _replay(log)
    assert _line(replay, "settled within") == said
    assert _line(replay, "final error") == final


def test_a_clean_run_settles_when_its_log_says_and_replay_agrees(tmp_path):
    r, log = _demo(tmp_path, "--duration", "3")
    assert r.returncode == 0, r.stderr
    cycles = _cycles(log)
    band = math.radians(1.0)
    counts = [
        state == "RUNNING" and not stale and all(abs(a - b) <= band for a, b in zip(q, q_d))
        for _t, q, q_d, state, stale in cycles
    ]
    assert counts[-1]  # the demo settles within its 3 s
    first = max(k for k, c in enumerate(counts) if not c) + 1  # the trailing run's first
    said = _line(r.stdout, "settled within")
    assert said.endswith(f"at t = {cycles[first][0]:.3f} s"), said
    replay = _replay(log)
    assert _line(replay, "settled within") == said
    assert _line(replay, "final error") == _line(r.stdout, "final error")


def _fed(*cycles: tuple[float, float, LoopState | None, bool]) -> SettleTracker:
    tr = SettleTracker(math.radians(1.0))
    for t, err_deg, state, fresh in cycles:
        tr.update(t, [math.radians(err_deg)], [0.0], state, fresh)
    return tr


R, F = LoopState.RUNNING, LoopState.FAULT


def test_settling_counts_only_running_fresh_cycles_inside_the_band():
    assert _fed((0.0, 5, R, True), (0.1, 0.5, R, True), (0.2, 0.2, R, True)).settle_time_s == 0.1
    # inside the band on held (stale) positions, or while FAULT: not settled
    assert _fed((0.0, 0.5, R, True), (0.1, 0.5, R, False)).settle_time_s is None
    assert _fed((0.0, 0.5, R, True), (0.1, 0.5, F, False)).settle_time_s is None
    assert _fed((0.0, 0.5, R, True), (0.1, math.nan, R, True)).settle_time_s is None
    # back in after leaving: the time of the re-entry
    assert _fed((0.0, 0.5, R, True), (0.1, 2, R, True), (0.2, 0.5, R, True)).settle_time_s == 0.2


def test_the_settle_sentence_names_why_a_run_never_settled():
    faulted = _fed((0.0, 0.5, R, True), (0.1, 0.5, F, False), (0.2, 0.5, F, False))
    line = settle_line(faulted, fault_reason="FEEDBACK_LOST")
    assert "never" in line and "FEEDBACK_LOST" in line and "t = 0.100 s" in line
    assert "no fresh feedback" in settle_line(_fed((0.0, 0.5, R, False)))
    assert "still outside" in settle_line(_fed((0.0, 3, R, True)))
    assert "interrupted" in settle_line(_fed((0.0, 0.5, R, True)), stopped_early=True)
