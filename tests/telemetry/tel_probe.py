"""A separate subscriber for the telemetry test: ``python tel_probe.py ENDPOINT RIG``.

Connects on loopback, collects ``state`` and ``estimator`` samples and one status reply,
prints them as one JSON line and exits (after at most ~20 s).
"""

from __future__ import annotations

import json
import sys
import time

import zenoh


def main() -> None:
    ep, rig = sys.argv[1], sys.argv[2]
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("connect/endpoints", json.dumps([ep]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    got: dict[str, list] = {"state": [], "estimator": []}

    def on_sample(s: zenoh.Sample) -> None:
        got[str(s.key_expr).rsplit("/", 1)[-1]].append(json.loads(s.payload.to_bytes()))

    status = None
    with zenoh.open(cfg) as session:
        subs = [session.declare_subscriber(f"hil/{rig}/{k}", on_sample) for k in got]
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if status is None:
                for reply in session.get(f"hil/{rig}/status", timeout=1.0):
                    if reply.ok is not None:
                        status = json.loads(reply.ok.payload.to_bytes())
            if status is not None and all(len(v) >= 20 for v in got.values()):
                break
            time.sleep(0.05)
        del subs
    print(
        json.dumps(
            {"state": got["state"][:20], "estimator": len(got["estimator"]), "status": status}
        )
    )


if __name__ == "__main__":
    main()
