"""A real run's foxglove.* channels validate against Foxglove's schemas and agree with hil's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
from mcap.reader import make_reader

from hil.loaders import load_robot
from hil.telemetry.foxglove import SCHEMA_DIR

ROOT = Path(__file__).resolve().parents[2]


def test_a_demo_logs_foxglove_log_and_joint_states_that_validate(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "demo", "--lockstep", "--duration", "2",
         "--no-telemetry", "--out", str(out), "--inject", "node_dies=1s"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 4, r.stderr  # the injected death latches a fault
    vendored = {
        name: json.loads((SCHEMA_DIR / f"{name}.json").read_text())
        for name in ("foxglove.Log", "foxglove.JointStates")
    }
    by_topic: dict[str, list[tuple[int, dict]]] = {}
    schemas: dict[str, tuple[str, str, dict]] = {}
    with out.open("rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((msg.log_time, json.loads(msg.data)))
            schemas[channel.topic] = (schema.name, schema.encoding, json.loads(schema.data))
    assert schemas["/foxglove/log"][:2] == ("foxglove.Log", "jsonschema")
    assert schemas["/foxglove/joint_states"][:2] == ("foxglove.JointStates", "jsonschema")
    for topic, (name, _, embedded) in schemas.items():
        if not name.startswith("foxglove."):
            continue
        assert embedded == vendored[name]
        validator = jsonschema.Draft202012Validator(vendored[name])
        for _, m in by_topic[topic]:
            validator.validate(m)

    joints = list(load_robot(ROOT / "config/robot_arm2dof.toml").joints)
    states = by_topic["/foxglove/joint_states"]
    q = by_topic["/joint_state"]
    tau = by_topic["/control"]
    assert len(states) == len(q) == len(tau) > 400  # the run ends on the fault, after 1 s
    for (lt, s), (lq, mq), (_, mc) in zip(states, q, tau):  # the same cycle, the same values
        assert lt == lq and s["timestamp"]["sec"] * 10**9 + s["timestamp"]["nsec"] == lt
        assert [j["name"] for j in s["joints"]] == joints
        assert [j["position"] for j in s["joints"]] == mq["q"]
        assert [j["effort"] for j in s["joints"]] == mc["tau"]

    logs, events = by_topic["/foxglove/log"], by_topic["/events"]
    assert len(logs) == len(events) >= 3
    levels = {"info": 2, "warning": 3, "error": 4, "fault": 5}
    for (lt, lg), (le, ev) in zip(logs, events):
        assert lt == le and lg["level"] == levels[ev["level"]]
        assert lg["message"] == f"{ev['code']}: {ev['text']}"
    assert any(lg["level"] >= 4 and "fault_" in lg["message"] for _, lg in logs)
