import io

import pytest

from labflux.backends.operators import ConsoleOperator
from labflux.errors import RigFault
from labflux.hal import OperatorStep, SetupSI

STEP = OperatorStep("refill", "Refill the vessel to 90 layers", SetupSI(0, "s", 6.4e-3, 0.91e-3, 1500.0, 2500.0), 90.0)


def test_prompt_names_the_step_and_waits_for_enter():
    out = io.StringIO()
    ConsoleOperator(io.StringIO("\n"), out).perform(STEP)
    assert "Refill the vessel to 90 layers" in out.getvalue() and "shaker is off" in out.getvalue()


def test_closed_input_is_a_fault_not_a_silent_skip():
    with pytest.raises(RigFault, match="input is closed"):
        ConsoleOperator(io.StringIO(""), io.StringIO()).perform(STEP)
