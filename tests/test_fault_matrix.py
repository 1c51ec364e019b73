"""The injected-fault matrix (docs/faults.md): every case through the whole stack.

Each case asserts: no torque frame on the wire beyond ``tau_max``; the designed fault
latched within the designed number of cycles (after a feedback loss the wire carries
zero torque from the ``stale_limit``-th cycle on), with its reason in the MCAP log's
``/events``, in the Zenoh status queryable and in the printed event lines; or, for the
cases designed not to fault, no latched fault and a counter that shows the anomaly. The
loop ends cleanly and every record is in the log, which reads back. Lockstep where time
does not matter; real time (with margins, retried when the machine itself latched a
timing fault before the injection) where it does.
"""

from __future__ import annotations

import pytest
from fault_cases import CASES, StatusProbe, problems, run_case, status_probe


@pytest.fixture(scope="module")
def probe():
    with status_probe() as p:
        yield p


def _param(case):
    marks = [pytest.mark.xfail(strict=True, reason=case.bug)] if case.bug else []
    return pytest.param(case, id=case.name, marks=marks)


@pytest.mark.zenoh
@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_fault_matrix(case, probe: StatusProbe, tmp_path):
    outcome = run_case(case, tmp_path, probe)
    assert problems(outcome) == []
