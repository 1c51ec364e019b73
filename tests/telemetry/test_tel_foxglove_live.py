"""`hil monitor --foxglove`: a Foxglove WebSocket client receives the rig's telemetry.

The rig (`hil demo`, real time, Zenoh on a loopback port, scouting off) and the bridge
are separate processes, as a user runs them; the client here speaks the Foxglove
WebSocket protocol itself (JSON control messages, binary message data).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from tel_helpers import endpoint, free_port

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets.sync.client")

ROOT = Path(__file__).resolve().parents[2]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's, then the older name


def _rig_config(tmp_path: Path, port: int, rig: str) -> Path:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "init", str(tmp_path / "cfg")],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    cfg = tmp_path / "cfg" / "demo.toml"
    text = cfg.read_text().replace('"tcp/127.0.0.1:7447"', f'"{endpoint(port)}"')
    cfg.write_text(text.replace('rig = "sim2dof"', f'rig = "{rig}"'))
    assert endpoint(port) in cfg.read_text() and f'rig = "{rig}"' in cfg.read_text()
    return cfg


def _collect(ws: Any, wanted: set[str], deadline: float) -> dict[str, list[dict[str, Any]]]:
    """Subscribe to every advertised channel; gather messages until each wanted topic has
    a few, or the deadline."""
    topics: dict[int, str] = {}
    got: dict[str, list[dict[str, Any]]] = {}
    subscribed: dict[int, str] = {}
    while time.monotonic() < deadline:
        try:
            m = ws.recv(timeout=0.5)
        except TimeoutError:
            continue
        if isinstance(m, str):
            msg = json.loads(m)
            if msg["op"] == "advertise":
                new = [c for c in msg["channels"] if c["id"] not in topics]
                for c in new:
                    topics[c["id"]] = c["topic"]
                    assert c["encoding"] == "json"
                base = len(subscribed)
                subs = [{"id": base + k, "channelId": c["id"]} for k, c in enumerate(new)]
                for s in subs:
                    subscribed[s["id"]] = topics[s["channelId"]]
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            continue
        assert m[0] == 0x01  # message data: subscription id u32, log time u64, payload
        sub, _ = struct.unpack_from("<IQ", m, 1)
        got.setdefault(subscribed[sub], []).append(json.loads(m[13:]))
        if all(len(got.get(t, [])) >= 5 for t in wanted):
            break
    return got


def _ws_port(bridge: subprocess.Popen[str]) -> int:
    """The port of the bridge's WebSocket, from the first line it prints."""
    assert bridge.stdout is not None
    line = bridge.stdout.readline()
    found = re.search(r"Foxglove WebSocket on ws://127\.0\.0\.1:(\d+)", line)
    assert found, (line, bridge.stderr.read() if bridge.poll() is not None else "")
    return int(found.group(1))


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_foxglove_client_receives_the_rigs_channels(tmp_path: Path) -> None:
    port, rig = free_port(), "foxlive"
    cfg = _rig_config(tmp_path, port, rig)
    bridge = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "monitor", "--foxglove", "--port", "0",
         "--connect", endpoint(port), "--rig", rig],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    demo = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "demo", "--config", str(cfg), "--duration", "15",
         "--out", str(tmp_path / "run.mcap")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    try:
        ws_port = _ws_port(bridge)
        wanted = {"/joint_state", "/control", "/timing", "/foxglove/joint_states"}
        with websockets.connect(f"ws://127.0.0.1:{ws_port}", subprotocols=SUBPROTOCOLS) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            got = _collect(ws, wanted, time.monotonic() + 40)
    finally:
        demo.send_signal(signal.SIGINT)
        bridge.send_signal(signal.SIGINT)
        demo_rc = demo.wait(30)
        bridge_rc = bridge.wait(30)
    assert wanted <= set(got), sorted(got)
    assert bridge_rc == 0 and demo_rc in (0, 130)
    # Plausible content: the configured joints (robot_arm2dof.toml), positions heading for
    # q_d = 45 deg, efforts within the torque bounds T = (150, 15) N m of that robot.
    for js in got["/foxglove/joint_states"]:
        assert [j["name"] for j in js["joints"]] == ["shoulder", "elbow"]
        assert set(js["timestamp"]) == {"sec", "nsec"}
        for j, bound in zip(js["joints"], (150.0, 15.0)):
            assert abs(j["effort"]) <= bound and -math.pi < j["position"] < math.pi
    for s in got["/joint_state"]:
        assert s["q_d"] == pytest.approx([math.radians(45.0)] * 2)
    cycles = [m["cycle"] for m in got["/control"]]
    assert cycles == sorted(cycles) and len(set(cycles)) == len(cycles)
    assert {m["state"] for m in got["/timing"]} <= {"RUNNING", "STARTING"}


def test_foxglove_options_are_checked() -> None:
    for args, text in (
        (["--foxglove", "--once"], "--once and --foxglove do not go together"),
        (["--port", "9000"], "--port and --allow-origin apply to --foxglove only"),
        (["--allow-origin", "https://a.example"], "apply to --foxglove only"),
        (["--foxglove", "--port", "70000"], "a port is 0..65535"),
    ):
        r = subprocess.run([sys.executable, "-m", "hil.cli", "monitor", *args],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 2 and text in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_without_foxglove_sdk_it_is_one_line(tmp_path: Path) -> None:
    """foxglove-sdk is an extra (`pip install '.[foxglove]'`): hidden here behind a
    package of that name that cannot be imported."""
    shadow = tmp_path / "shadow" / "foxglove"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('not installed')\n")
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "monitor", "--foxglove", "--port", "0"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(shadow.parent)},
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "hil monitor: error: --foxglove needs the foxglove-sdk package: pip install foxglove-sdk"
    ]


def _handshake(port: int, origin: str | None) -> str:
    """What a WebSocket handshake on 127.0.0.1:port with this Origin gets: the server's
    first op, ``refused <status>``, or ``failed``."""
    from websockets.exceptions import InvalidStatus

    try:
        with websockets.connect(
            f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, origin=origin, open_timeout=10
        ) as ws:
            return str(json.loads(ws.recv(timeout=10))["op"])
    except InvalidStatus as exc:
        return f"refused {exc.response.status_code}"
    except Exception:  # not a WebSocket server this client can speak to
        return "failed"


@pytest.mark.zenoh
def test_a_web_page_origin_is_refused_unless_allowed() -> None:
    """A page in the operator's browser sends its Origin: only those given with
    --allow-origin get the telemetry; a client that sends none (not a page) does."""
    psutil = pytest.importorskip("psutil")
    allowed = "https://app.foxglove.dev"
    bridge = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "monitor", "--foxglove", "--port", "0",
         "--connect", endpoint(free_port()), "--allow-origin", allowed],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        port = _ws_port(bridge)
        assert _handshake(port, "https://evil.example") == "refused 403"
        assert _handshake(port, "null") == "refused 403"  # a sandboxed page or a file
        assert _handshake(port, allowed) == "serverInfo"
        assert _handshake(port, None) == "serverInfo"
        # The SDK's own server (the bridge's other listening ports): a page that finds it
        # gets no handshake, it speaks TLS with a certificate only the gate trusts.
        others = {
            c.laddr.port
            for c in psutil.Process(bridge.pid).net_connections("inet")
            if c.status == psutil.CONN_LISTEN and c.laddr.port != port
        }
        assert others
        assert all(_handshake(p, "https://evil.example") == "failed" for p in others)
    finally:
        bridge.send_signal(signal.SIGINT)
        rc = bridge.wait(30)
    assert rc == 0
    assert bridge.stderr is not None
    err = bridge.stderr.read()
    assert "refused a WebSocket from Origin https://evil.example" in err, err
