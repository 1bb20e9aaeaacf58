"""Issue 30: ``labflux bench faults`` shows every fault kind ending stopped, redone or flagged,
with no wrong repeat kept as ``ok`` (one phase a kind here; the bench runs all four). Its own
file, beside test_bench_faults.py, so the suite's workers run the two at once."""

import pytest

from conftest import FAULT_BENCH_TIME_SCALE
from labflux.bench.faults import ENDINGS, run_cell
from labflux.sim.rig_faults import KINDS


@pytest.mark.timeout(600)
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_fault_kind_ends_stopped_redone_or_flagged_with_no_wrong_repeat_kept_ok(tmp_path, fault_bench_clean, kind):
    cell = run_cell(kind, "acquiring", FAULT_BENCH_TIME_SCALE, fault_bench_clean, folder=tmp_path)
    assert cell["ending"] in ENDINGS, cell
    assert cell["wrong_ok"] == 0 and cell["output"] != "UNSAFE", cell
