"""A polled drive's sample taken late in its span, the arm moving fast: no POSITION_JUMP.

A polled drive (MIT, ODrive, moteus, Robstride) samples when the host's request reaches
it. The host's frames of one cycle held up ``HOLD_S`` (``[faults]`` ``side = "host"``,
``delay_s``: a loaded host or bus) make that cycle's sample ``HOLD_S`` later than the one
before it, whatever their cycles say: joint 2, near its peak speed, moves further between
the two than ``max_speed_deg_s`` allows in one period. It cannot move further than that
speed allows from the earliest the one before can have been taken (its request out) to
the latest this one can (its reply in), which is what the jump check now judges by;
judged by the cycles alone, every such run latched POSITION_JUMP.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from can_helpers import REALTIME, rig_config
from fault_cases import TIMING

from hil.rig import run

PERIOD_S = 0.01
#: The request/response profiles' command k is sent as cycle k ends and answered by cycle
#: k + 1's deadline (0.9 T after it starts): held this long, its reply still comes in
#: time. (ODrive polls as the cycle starts, its reply due by that cycle's deadline: a hold
#: short enough for that leaves too little motion to tell the rules apart here.)
HOLD_S = 0.008
#: The cycle whose requests are held up. From rest to the target (0°, 0° to 45°, 45°) at
#: 10 ms, joint 2 moves at 280 to 400 deg/s through cycles 14 to 22 (a lockstep run of the
#: same gains, |Δq| / T).
HELD = 17
#: Above the true arm's peak (joint 2: 440 to 490 deg/s, the held cycle's longer push
#: included; a run beyond it is no case of this test and runs again): a jump check by one
#: period allows 5.5° between samples, which 310 deg/s over ``T + HOLD_S`` exceeds.
MAX_SPEED = 550.0


def watch_speed(plant: Any, peak: list[float]) -> None:
    """The true arm's largest |joint speed| (deg/s) over every integration step."""
    advance = plant.advance

    def watched(dt: float, steps: int = 0) -> None:
        advance(dt, steps)
        for i, v in enumerate(plant.dq):
            peak[i] = max(peak[i], abs(math.degrees(v)))

    plant.advance = watched


def held_run(profile: str) -> tuple[Any, list[float]]:
    ov: dict[str, dict[str, Any]] = {"run": {"duration_s": 0.4, "exit_on_fault": True}}
    for k, v in REALTIME.items():
        ov.setdefault(k, {}).update(v)
    ov["safety"]["max_speed_deg_s"] = MAX_SPEED
    held = {"side": "host", "frames": ("all",), "delay_s": HOLD_S, "from_cycle": HELD,
            "until_cycle": HELD}  # fmt: skip
    cfg = rig_config(f"config/sim_{profile}.toml", **ov).with_overrides(faults=held)
    peak = [0.0, 0.0]
    rep = run(
        cfg, with_sim=True, quiet=True, record=False,
        sim_hook=lambda node: watch_speed(getattr(node.plant, "plant", node.plant), peak),
    )  # fmt: skip
    return rep, peak


@pytest.mark.parametrize("profile", ["mit", "moteus", "robstride"])
def test_a_late_sample_of_a_fast_arm_is_no_jump(profile):
    """Real time at 10 ms, one cycle's requests held 8 ms as joint 2 nears its peak speed:
    no fault. A run the machine's load spoiled (a timing fault, or the true arm as fast as
    ``max_speed_deg_s``: a trip would then be no false one) runs again."""
    for _ in range(3):
        rep, peak = held_run(profile)
        if rep.stats.fault_reason not in TIMING and max(peak) < MAX_SPEED:
            break
    else:
        pytest.skip(f"three real-time runs spoiled by the machine's load: {rep.stats.fault}")
    assert rep.faults.buses[0].counters.delayed >= 2  # the held cycle's requests, both drives'
    # fast enough that one period at max_speed_deg_s is less than its motion over T + HOLD_S
    assert peak[1] > MAX_SPEED * PERIOD_S / (PERIOD_S + HOLD_S), peak
    assert not rep.stats.fault, rep.stats.fault
