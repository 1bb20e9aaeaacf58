"""Issue 30: ``labflux bench faults`` shows every fault kind ending stopped, redone or flagged,
with no wrong repeat kept as ``ok``; ``collector-miss`` and ``balance-stuck`` (plausible bad data
nothing on the rig measures) have the spoilt attempt set aside and end stopped or redone (or, when
the fault outlasts the redo on a busy machine, flagged), never complete with the wrong value kept
as ok."""

import pytest

from conftest import FAULT_BENCH_TIME_SCALE
from labflux.bench.faults import PHASES, run_cell


@pytest.mark.timeout(600)
@pytest.mark.parametrize("kind", ["collector-miss", "balance-stuck"])
@pytest.mark.parametrize("phase", PHASES)
def test_grains_beside_the_collector_and_a_stuck_pan_end_stopped_or_redone(tmp_path, fault_bench_clean, kind, phase):
    cell = run_cell(kind, phase, FAULT_BENCH_TIME_SCALE, fault_bench_clean, folder=tmp_path)
    # stopped or redone; on a machine so busy that the fault's 30 rig s outlast the redo, the redo
    # may be spoilt too, less: then it is flagged, never kept as ok (seen once in a full suite at
    # load 7: collector-miss while settling, the redo at -27 %, flagged for scatter)
    assert cell["ending"] in ("stopped", "redone", "flagged"), cell
    assert cell["wrong_ok"] == 0 and cell["lost"] == 0 and cell["output"] == "off", cell
    assert cell["redone"] >= 1  # the spoilt repeat was set aside: stopped on its redo, or redone
