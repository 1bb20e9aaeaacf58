"""Issue 30: ``labflux bench faults`` shows every fault kind ending stopped, redone or flagged,
with no wrong repeat kept as ``ok`` (one phase a kind here; the bench runs all four). Its own
file, beside test_bench_faults.py, so the suite's workers run the two at once."""

import pytest

from labflux.bench.faults import ENDINGS, run_cell
from labflux.sim.rig_faults import KINDS

TIME_SCALE = 25.0


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    cell = run_cell(None, None, TIME_SCALE, folder=tmp_path_factory.mktemp("clean"))
    assert cell["ending"] == "redone" and cell["redone"] == 0 and cell["summary"] is not None
    return cell["summary"]


@pytest.mark.timeout(600)
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_fault_kind_ends_stopped_redone_or_flagged_with_no_wrong_repeat_kept_ok(tmp_path, clean, kind):
    cell = run_cell(kind, "acquiring", TIME_SCALE, clean, folder=tmp_path)
    assert cell["ending"] in ENDINGS, cell
    assert cell["wrong_ok"] == 0 and cell["output"] != "UNSAFE", cell
