"""The shipped Foxglove layout is the generator's output and plots fields a run records."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from hil.loaders import load_robot
from hil.telemetry.foxglove import FOXGLOVE_TOPICS
from hil.telemetry.layout import build
from hil.telemetry.messages import FIELDS

ROOT = Path(__file__).resolve().parents[2]
LAYOUT = ROOT / "config" / "foxglove_layout.json"


def _panels(node: Any) -> list[dict[str, Any]]:
    if isinstance(node, dict):
        if node.get("type") == "panel":
            return [node]
        return [p for v in node.values() for p in _panels(v)]
    if isinstance(node, list):
        return [p for v in node for p in _panels(v)]
    return []


def test_the_shipped_layout_is_generated_from_the_shipped_robot() -> None:
    robot = load_robot(ROOT / "config" / "robot_arm2dof.toml")
    assert LAYOUT.read_text() == build(robot.joints, robot.torque_bounds, robot.p), (
        "regenerate: python -m hil.telemetry.layout config/robot_arm2dof.toml "
        "config/foxglove_layout.json"
    )


def test_every_plotted_path_is_a_recorded_field_and_u_spans_plus_minus_t() -> None:
    robot = load_robot(ROOT / "config" / "robot_arm2dof.toml")
    panels = _panels(json.loads(LAYOUT.read_text()))
    plots = [p for p in panels if p["panelType"] == "Plot"]
    seen = set()
    for plot in plots:
        for series in plot["config"]["paths"]:
            m = re.fullmatch(r"(/\w+)\.(\w+)(?:\[(\d+)\])?", series["value"])
            assert m, series["value"]
            topic, name, index = m.groups()
            field = FIELDS[topic][name]
            assert (field["type"] == "array") == (index is not None), series["value"]
            seen.add(f"{topic}.{name}")
    assert {"/joint_state.q", "/joint_state.q_d", "/control.u", "/estimator.theta_hat",
            "/estimator.phi_c", "/control.margin", "/timing.lateness_us"} <= seen  # fmt: skip
    u_plots = [
        p for p in plots if any(s["value"].startswith("/control.u[") for s in p["config"]["paths"])
    ]
    bounds = sorted((p["config"]["minYValue"], p["config"]["maxYValue"]) for p in u_plots)
    assert bounds == sorted((-t, t) for t in robot.torque_bounds)
    (log,) = [p for p in panels if p["panelType"] == "Log"]
    assert log["config"]["topicToRender"] in FOXGLOVE_TOPICS
