"""`hil paper` end to end, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys


def test_hil_paper_writes_summary_and_plot(tmp_path, root):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "paper",
            "--duration",
            "3",
            "--out",
            str(tmp_path),
            "--config",
            str(root / "config/experiment_paper.toml"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"spsdc-ga", "l00", "sk97"}
    keys = {
        "settle_time_s",
        "final_error_deg",
        "max_abs_u",
        "torque_bounds",
        "clamp_events",
        "theta_hat_final",
        "duration_s",
    }
    for s in summary.values():
        assert set(s) == keys
        assert s["torque_bounds"] == [150.0, 15.0]
        assert s["duration_s"] == 3.0
    png = (tmp_path / "paper.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    for name in summary:
        assert name in r.stdout  # the table


def test_unwritable_output_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "paper",
            "--duration",
            "0.1",
            "--out",
            str(blocker / "sub"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
