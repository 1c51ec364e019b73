"""The Foxglove layout shipped as ``config/foxglove_layout.json``: the paper's plots of a run.

Built with foxglove-sdk's layout types (``pip install foxglove-sdk``, in the test extra),
from the robot config: one plot per joint of q and q_d, one of u and tau whose y axis is
exactly ±T_i (a curve at the panel's edge is at the bound), θ̂, φ_c, the margins T_i − |u_i|,
the loop's timing, and the events. Regenerate after changing the shipped robot::

    python -m hil.telemetry.layout config/robot_arm2dof.toml config/foxglove_layout.json
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .foxglove import LOG


def _plot(title: str, series: Sequence[tuple[str, str]], **config: Any) -> Any:
    import foxglove.layouts as fl

    paths = [
        fl.PlotSeries(value=value, label=label, enabled=True, timestamp_method="receiveTime")
        for value, label in series
    ]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, **config))


def _row(panels: Sequence[Any]) -> Any:
    import foxglove.layouts as fl

    share = 1.0 / len(panels)
    return fl.SplitContainer(
        direction="row", items=[fl.SplitItem(proportion=share, content=p) for p in panels]
    )


def _column(items: Sequence[Any]) -> Any:
    import foxglove.layouts as fl

    share = 1.0 / len(items)
    return fl.SplitContainer(
        direction="column", items=[fl.SplitItem(proportion=share, content=c) for c in items]
    )


def build(joints: Sequence[str], torque_bounds: Sequence[float], p: int) -> str:
    """The layout's JSON for a robot with these joints, torque bounds and p parameters."""
    import foxglove.layouts as fl

    n = range(len(joints))
    q = [
        _plot(
            f"q, q_d {j} [rad]", [(f"/joint_state.q[{i}]", "q"), (f"/joint_state.q_d[{i}]", "q_d")]
        )
        for i, j in zip(n, joints)
    ]
    u = [
        _plot(
            f"u, tau {j} [N m] (axis = ±T = ±{t:g})",
            [(f"/control.u[{i}]", "u"), (f"/control.tau[{i}]", "tau")],
            min_y_value=-t,
            max_y_value=t,
        )
        for i, j, t in zip(n, joints, torque_bounds)
    ]
    adaptation = [
        _plot(
            "theta_hat", [(f"/estimator.theta_hat[{k}]", f"theta_hat {k + 1}") for k in range(p)]
        ),
        _plot("phi_c", [(f"/estimator.phi_c[{i}]", f"phi_c {j}") for i, j in zip(n, joints)]),
        _plot(
            "margin T - |u| [N m]",
            [(f"/control.margin[{i}]", f"margin {j}") for i, j in zip(n, joints)],
            min_y_value=0.0,
        ),
    ]
    timing = [
        _plot(
            "timing [us]",
            [
                ("/timing.lateness_us", "lateness"),
                ("/timing.compute_us", "compute"),
                ("/timing.rx_wait_us", "rx wait"),
            ],
        ),
        _plot("missed, stale", [("/timing.missed", "missed"), ("/timing.stale", "stale")]),
        fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=LOG)),
    ]
    content = fl.TabContainer(
        selected_tab_index=0,
        tabs=[
            fl.TabItem(title="paper", content=_column([_row(q), _row(u), _row(adaptation)])),
            fl.TabItem(title="timing and events", content=_row(timing)),
        ],
    )
    return json.dumps(json.loads(fl.Layout(content=content).to_json()), indent=1) + "\n"


def main(argv: Sequence[str]) -> int:
    from ..loaders import load_robot

    robot_path, out = (Path(a) for a in argv)
    robot = load_robot(robot_path)
    Path(out).write_text(build(robot.joints, robot.torque_bounds, robot.p))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
