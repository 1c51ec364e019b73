"""`hil replay --plot`: title, events on the time axis, timing panel, zoom rule, ±T."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from hil.plots import figure_run, outcome
from hil.telemetry.mcap_io import read_log, to_trajectory
from tests.test_can_capture import demo_config, run_demo


@pytest.fixture(scope="module")
def fault_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """1.6 s of the demo, lockstep: the drive node dies at 1.5 s, FEEDBACK_LOST latches."""
    tmp = tmp_path_factory.mktemp("plot")
    out = tmp / "node-death.mcap"
    r = run_demo(demo_config(tmp, "off"), out, "--duration", "3", "--inject", "node_dies=1.5s")
    assert r.returncode == 4, r.stderr
    return out


def _figure(path: Path, zoom_s: float = 2.0):  # type: ignore[no-untyped-def]
    log = read_log(path)
    events = log.messages("/events")
    title = f"{path.name} — spsdc-ga — {outcome(events)}"
    return log, figure_run(to_trajectory(log), events, log.messages("/timing"), title, zoom_s)


def _vlines_at(ax, t: float) -> int:  # type: ignore[no-untyped-def]
    return sum(
        1 for ln in ax.get_lines()
        if len(ln.get_xdata()) == 2 and np.allclose(ln.get_xdata(), [t, t])
    )  # fmt: skip


def test_the_title_names_file_controller_and_the_fault(fault_log: Path) -> None:
    _, fig = _figure(fault_log)
    try:
        title = fig._suptitle.get_text()
        assert "node-death.mcap" in title and "spsdc-ga" in title
        assert "FAULT FEEDBACK_LOST" in title
    finally:
        plt.close(fig)


def test_an_injected_node_death_is_marked_on_every_panel(fault_log: Path) -> None:
    log, fig = _figure(fault_log)
    try:
        death = next(e for e in log.messages("/events") if e["code"] == "inject_node_dies")
        fault = next(e for e in log.messages("/events") if e["code"].startswith("fault_"))
        assert death["t"] == pytest.approx(1.5)
        for ax in fig.axes:
            assert _vlines_at(ax, death["t"]) == 1 and _vlines_at(ax, fault["t"]) == 1
        legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert f"{death['t']:.3f} s inject_node_dies" in legend
        assert any("fault_feedback_lost" in x for x in legend)
        assert any(x.endswith(" stop") for x in legend)
        assert not any(x.endswith(" start") for x in legend)  # info events stay unmarked
    finally:
        plt.close(fig)


def test_timing_panel_and_no_zoom_for_a_run_shorter_than_the_window(fault_log: Path) -> None:
    log, fig = _figure(fault_log)
    try:
        n, p = 2, 2
        assert len(fig.axes) == 2 * n + 2 * p + 1  # one column: 1.6 s < the 2 s window
        timing_ax = fig.axes[-1]
        assert "timing" in timing_ax.get_ylabel()
        lateness = next(ln for ln in timing_ax.get_lines() if ln.get_label() == "lateness")
        assert len(lateness.get_xdata()) == len(log.messages("/timing"))
        _, zoomed = _figure(fault_log, zoom_s=1.0)  # a window shorter than the run: a zoom
        assert len(zoomed.axes) == 2 * (2 * n + 2 * p + 1)
        assert zoomed.axes[1].get_xlim()[1] <= 1.1
        plt.close(zoomed)
    finally:
        plt.close(fig)


def test_u_keeps_its_own_range_and_the_bounds_are_named(fault_log: Path) -> None:
    """|u| stays far below T = (150, 15) N m here: the panel's range is u's, with ±T named
    off scale instead of drawn, so u is not flattened against the bound."""
    log, fig = _figure(fault_log)
    try:
        u = np.array([m["u"] for m in log.messages("/control")])
        for i, bound in enumerate((150.0, 15.0)):
            ax = fig.axes[2 + i]
            lo, hi = ax.get_ylim()
            assert lo <= u[:, i].min() and u[:, i].max() <= hi
            assert hi - lo < 1.5 * (u[:, i].max() - u[:, i].min())  # the data's range
            if np.abs(u[:, i]).max() < 0.9 * bound:
                texts = [t.get_text() for t in ax.texts]
                assert f"±T = ±{bound:g} N m (off scale)" in texts
                assert not any(
                    math.isclose(ln.get_ydata()[0], bound) for ln in ax.get_lines()
                    if len(ln.get_ydata()) == 2
                )  # fmt: skip
    finally:
        plt.close(fig)


def test_bounds_within_the_data_are_drawn_as_limits(fault_log: Path) -> None:
    tr = to_trajectory(read_log(fault_log))
    tr.u[:, 1] = np.linspace(-16.0, 16.0, len(tr.t))  # reaches past ±T_2 = ±15 N m
    fig = figure_run(tr)
    try:
        ax = fig.axes[3]
        flat = {ln.get_ydata()[0] for ln in ax.get_lines() if len(set(ln.get_ydata())) == 1}
        assert {15.0, -15.0} <= flat
        assert not ax.texts
    finally:
        plt.close(fig)
