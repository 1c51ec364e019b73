"""A finished log with damaged bytes: every good chunk read, the loss named, nothing overwritten.

What each chunk holds is taken from the undamaged file with the mcap library's own
reader, independently of hil's damage-tolerant one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tel_helpers import record_controller_run

from hil.errors import LogError
from hil.telemetry.mcap_io import read_log, recover
from hil.telemetry.messages import CONTROL, JOINT_STATE, TIMING, TOPICS
from hil.telemetry.replay import rerun

CYCLES = 1113


@pytest.fixture(scope="module")
def recorded(root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The recorder's log of a controller run, in six chunks."""
    path = tmp_path_factory.mktemp("damage") / "run.mcap"
    record_controller_run(root, path, CYCLES, chunk_size=215_000)
    assert len(_chunks(path)) == 6
    return path


def _chunks(path: Path) -> list[dict[str, list[dict[str, Any]]]]:
    """Per chunk, its decoded messages by topic, read with the mcap library."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
        assert summary is not None
        topic = {cid: ch.topic for cid, ch in summary.channels.items()}
        fh.seek(0)
        out = []
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                msgs: dict[str, list[dict[str, Any]]] = {}
                for m in breakup_chunk(rec):
                    if isinstance(m, Message):
                        msgs.setdefault(topic[m.channel_id], []).append(json.loads(m.data))
                out.append(msgs)
    return out


def _offsets(path: Path) -> list[tuple[int, int]]:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


def _flip(src: Path, dst: Path, at: int, count: int = 16) -> None:
    data = bytearray(src.read_bytes())
    for i in range(at, at + count):
        data[i] ^= 0xFF
    dst.write_bytes(bytes(data))


def _expected(path: Path, lost: set[int]) -> dict[str, list[dict[str, Any]]]:
    """The hil topics' messages (what read_log reads; not the foxglove.* views) of every chunk
    but those in ``lost`` (0-based), in file order."""
    out: dict[str, list[dict[str, Any]]] = {}
    for k, chunk in enumerate(_chunks(path)):
        if k not in lost:
            for topic, msgs in chunk.items():
                if topic in TOPICS:
                    out.setdefault(topic, []).extend(msgs)
    return out


def _chunk_2_damaged(recorded: Path, tmp_path: Path) -> Path:
    """The log with 16 bytes flipped in the middle of chunk 2 (its compressed data)."""
    bad = tmp_path / "bad.mcap"
    start, length = _offsets(recorded)[1]
    _flip(recorded, bad, start + length // 2)
    return bad


def _count(path: Path, k: int) -> int:
    return sum(len(v) for v in _chunks(path)[k].values())


def _rerunnable(path: Path) -> int:
    """The leading cycles that a rerun can compare when every chunk after the first is lost:
    those whose joint state, control and timing messages all lie in chunk 1, read from the
    undamaged file. A cycle's messages may straddle two chunks (a chunk ends where its bytes
    do, not where a cycle does), and rerun stops at the first cycle without all three."""
    first = _chunks(path)[0]
    held = [{m["cycle"] for m in first.get(t, [])} for t in (JOINT_STATE, CONTROL, TIMING)]
    cycles = [m["cycle"] for m in _expected(path, set())[JOINT_STATE]]
    n = 0
    while n < len(cycles) and all(cycles[n] in h for h in held):
        n += 1
    assert n > 0
    return n


def _hil(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120
    )


def _messages(log: Any) -> dict[str, list[dict[str, Any]]]:
    return {t: m for t, m in log.topics.items() if m}


def test_a_bad_chunk_is_skipped_and_every_other_one_read(recorded: Path, tmp_path: Path) -> None:
    """16 flipped bytes inside chunk 2 of 6: chunks 1 and 3-6 are all there, chunk 2 named."""
    bad = _chunk_2_damaged(recorded, tmp_path)
    log = read_log(bad)
    assert log.complete and _messages(log) == _expected(recorded, {1})
    (loss,) = log.losses
    assert (loss.chunk, loss.chunks, loss.messages) == (2, 6, _count(recorded, 1))
    line = log.loss_lines()[0]
    assert "chunk 2 of 6" in line and f"{_count(recorded, 1)} messages" in line
    # rerun compares the unbroken start and stops at the gap, rather than diverging after it
    r = rerun(log)
    assert r.max_abs_du == 0.0 and r.cycles == _rerunnable(recorded)
    assert "the skipped chunk 2 of 6" in r.stopped


def test_rerun_compares_every_whole_cycle_before_the_lost_chunk(root: Path, tmp_path: Path) -> None:
    """Wherever chunk 1 ends, inside a cycle's messages or between two cycles, the rerun
    compares exactly the cycles it holds whole (a float comparison of slot and log times
    once dropped the last of them when t * 1e9 rounded down)."""
    kinds: set[bool] = set()
    for size in range(212_000, 218_000, 400):
        path = tmp_path / f"run{size}.mcap"
        record_controller_run(root, path, CYCLES, chunk_size=size)
        if len(_chunks(path)) != 6:
            continue
        r = rerun(read_log(_chunk_2_damaged(path, tmp_path)))
        whole = _rerunnable(path)
        assert (r.cycles, r.max_abs_du) == (whole, 0.0), size
        kinds.add(whole < len(_chunks(path)[0][CONTROL]))  # a cycle straddles chunks 1 and 2
        if len(kinds) == 2:
            return
    pytest.fail(f"no chunk size gave both layouts: {kinds}")


def test_hil_replay_analyses_the_rest_and_exits_6_naming_the_loss(
    recorded: Path, tmp_path: Path
) -> None:
    bad = _chunk_2_damaged(recorded, tmp_path)
    r = _hil("replay", str(bad), "--csv", str(tmp_path / "csv"))
    assert r.returncode == 6 and "Traceback" not in r.stderr
    assert "spsdc-ga" in r.stdout  # the summary of everything readable
    err = r.stderr.strip().splitlines()
    assert any("chunk 2 of 6" in line for line in err[:-1])
    assert err[-1].startswith("hil replay: error:") and "damaged" in err[-1]
    rows = (tmp_path / "csv" / "joint_state.csv").read_text().splitlines()
    assert len(rows) - 1 == len(_expected(recorded, {1})["/joint_state"])


def test_recover_keeps_every_good_chunk_and_never_overwrites(
    recorded: Path, tmp_path: Path
) -> None:
    bad = _chunk_2_damaged(recorded, tmp_path)
    taken = tmp_path / "bad.recovered.mcap"
    taken.write_bytes(b"an earlier recovery")
    r = _hil("replay", str(bad), "--recover", "--rerun")
    assert r.returncode == 0, r.stderr
    assert taken.read_bytes() == b"an earlier recovery"
    fixed = tmp_path / "bad.recovered-2.mcap"
    assert f"into {fixed}" in r.stdout
    again = read_log(fixed)
    assert again.complete and not again.losses
    assert _messages(again) == _expected(recorded, {1})
    assert again.recovery is not None and "chunk 2 of 6" in again.recovery["lost"]
    assert "recovered from bad.mcap" in r.stderr and "chunk 2 of 6" in r.stderr
    assert f"rerun: {_rerunnable(recorded)} of" in r.stdout
    with pytest.raises(LogError, match="never overwrites"):
        recover(bad, taken)
    assert taken.read_bytes() == b"an earlier recovery"


def test_a_broken_chunk_length_is_skipped_through_the_index(recorded: Path, tmp_path: Path) -> None:
    """The length field of chunk 3 damaged: its framing is gone, the summary's index is not."""
    bad = tmp_path / "bad.mcap"
    start, _ = _offsets(recorded)[2]
    _flip(recorded, bad, start + 1, count=4)  # the record length, just after the opcode
    log = read_log(bad)
    assert _messages(log) == _expected(recorded, {2})
    (loss,) = log.losses
    assert (loss.chunk, loss.messages) == (3, _count(recorded, 2))


def test_damage_in_a_truncated_log_is_skipped_by_searching(recorded: Path, tmp_path: Path) -> None:
    """No footer, no index: the next chunk is found by its well-formed header."""
    offsets = _offsets(recorded)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[: offsets[5][0] + 40])  # killed while writing chunk 6
    bad = tmp_path / "bad.mcap"
    _flip(cut, bad, offsets[1][0] + 1, count=4)  # chunk 2's length
    log = read_log(bad)
    assert not log.complete and log.torn_at == offsets[5][0]
    assert _messages(log) == _expected(recorded, {1, 5})
    (loss,) = log.losses
    assert loss.chunk is None and loss.offset == offsets[1][0]
    fixed = tmp_path / "fixed.mcap"
    assert recover(bad, fixed) == sum(_count(recorded, k) for k in range(6) if k not in {1, 5})
    assert read_log(fixed).complete


def test_losing_the_first_chunk_keeps_the_channels(recorded: Path, tmp_path: Path) -> None:
    """The channel records live in chunk 1; the later chunks still map to their topics."""
    offsets = _offsets(recorded)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[: offsets[5][0]])  # no summary to fall back on
    bad = tmp_path / "bad.mcap"
    start, length = offsets[0]
    _flip(cut, bad, start + length // 2)
    log = read_log(bad)
    assert _messages(log) == _expected(recorded, {0, 5})
    fixed = tmp_path / "fixed.mcap"
    recover(bad, fixed)
    assert _messages(read_log(fixed)) == _expected(recorded, {0, 5})


def test_a_damaged_footer_cuts_nothing_short(recorded: Path, tmp_path: Path) -> None:
    """The footer's summary_start points into chunk 3: the summary is not trusted, all is read."""
    data = bytearray(recorded.read_bytes())
    footer = len(data) - 8 - 29  # opcode, length, summary_start, summary_offset_start, crc
    data[footer + 9 : footer + 17] = (_offsets(recorded)[2][0] + 100).to_bytes(8, "little")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    assert _messages(log) == _expected(recorded, set()) and not log.losses


def _subsequence(got: list[Any], of: list[Any]) -> bool:
    rest = iter(of)
    return all(any(m == o for o in rest) for m in got)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    flips=st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1, max_size=30),
    cut=st.none() | st.floats(0.01, 1),
)
def test_any_damage_reads_back_original_messages_or_is_one_log_error(
    recorded: Path, tmp_path_factory: pytest.TempPathFactory, flips: Any, cut: float | None
) -> None:
    """Whatever bytes change, the reader returns messages of the original file, in order,
    and nothing else (chunk CRCs), or says in one line why it cannot read the file."""
    data = bytearray(recorded.read_bytes())
    for where, xor in flips:
        data[min(len(data) - 1, int(where * len(data)))] ^= xor
    if cut is not None:
        data = data[: int(cut * len(data))]
    bad = tmp_path_factory.mktemp("fuzz") / "bad.mcap"
    bad.write_bytes(bytes(data))
    try:
        log = read_log(bad)
    except LogError as exc:
        assert "\n" not in str(exc)
        return
    want = _expected(recorded, set())
    for topic, msgs in _messages(log).items():
        assert _subsequence(msgs, want[topic]), topic
