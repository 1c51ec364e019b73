"""docs/protocol.md's frame tables are the codec's layout table, byte for byte, and its
state machine is the table the simulated drive runs."""

from __future__ import annotations

import re
from pathlib import Path

from firmware_sim.drive import Drive
from hil.protocol_doc import generated, generated_section
from hil.protocols.default import LAYOUTS, DriveState, FaultCode, WireConfig
from hil.protocols.drive_states import TRANSITIONS, Event

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"


def test_the_reference_is_generated_from_the_layouts() -> None:
    assert generated_section(DOC) == generated().strip("\n"), (
        "docs/protocol.md is stale: run `python -m hil.protocol_doc docs/protocol.md`"
    )


def test_every_frame_is_documented_with_its_length_and_contiguous_bytes() -> None:
    """Read back from the text: each frame's rows cover its bytes 0..DLC-1 with no gap."""
    text = generated_section(DOC)
    cfg = WireConfig()
    for layout in LAYOUTS.values():
        section = text.split(f"### {layout.name}\n", 1)[1].split("\n### ", 1)[0]
        section = section.split("\n## ", 1)[0]
        assert f"{layout.packer.size} data bytes" in section
        assert (
            f"`{layout.id_attr}`" in section and f"{getattr(cfg, layout.id_attr):#05x}" in section
        )
        spans = re.findall(r"^\| (\d+)(?:–(\d+))? \|", section, re.M)
        covered = [b for lo, hi in spans for b in range(int(lo), int(hi or lo) + 1)]
        assert covered == list(range(layout.packer.size)), layout.name


def _machine() -> str:
    return generated_section(DOC).split("## Drive state machine\n", 1)[1]


def test_the_documented_transitions_are_the_drives() -> None:
    """Read back from the text: every (from, event) -> to row, against what a simulated
    drive does for every pair (a pair without a row must change nothing)."""
    rows = re.findall(r"^\| ([A-Z]+) \| ([A-Z]+) \| ([A-Z]+) \| [^|]+ \|$", _machine(), re.M)
    documented = {(DriveState[a], Event[e]): DriveState[b] for a, e, b in rows}
    assert documented == TRANSITIONS
    for state in DriveState:
        for event in Event:
            d = Drive(1, 15.0, 0.02)
            d.state = state
            d.handle(event, 0.0, FaultCode.INTERNAL)
            assert d.state is documented.get((state, event), state), (state, event)


def test_every_state_and_event_is_described_and_drawn() -> None:
    text = _machine()
    states = re.findall(r"^\| (\d+) \| (\w+) \| .+ \|$", text, re.M)
    assert [(int(v), n) for v, n in states] == [(int(s), s.name) for s in DriveState]
    for e in Event:
        assert re.search(rf"^\| {e.name} \| .+ \|$", text, re.M), e
    drawn = set(re.findall(r"^    (\w+) --> (\w+): (\w+)$", text, re.M))
    assert drawn == {(a.name, b.name, e.name) for (a, e), b in TRANSITIONS.items() if a is not b}
