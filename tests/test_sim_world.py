"""The SimWorld asks an expensive flux model for steady states only."""

from labflux.hal import OperatorStep, SettleCriteria, SetupSI
from labflux.sim.config import SimRigConfig
from labflux.sim.rig import build_sim_rig


class CountingModel:
    name = "counting"
    steady_state_only = True

    def __init__(self):
        self.states = set()

    def mean_flux_kg_s(self, state):
        self.states.add(state)
        return 5e-3


def test_a_steady_state_model_sees_one_state_per_set_point_not_one_per_loop_step():
    rig = build_sim_rig(SimRigConfig())
    model = CountingModel()
    rig.state.flux_model = model
    setup = SetupSI(0, "s", 6.4e-3, 0.91e-3, 1500.0, 2500.0)
    rig.operator.perform(OperatorStep("prepare", "", setup, fill_to_layers=90.0))
    for f in (30.0, 60.0):
        rig.shaker.drive(f, 4.0)
        rig.shaker.wait_settled(SettleCriteria())
        for _ in rig.balance.stream(60.0, 10.0):
            pass
    rig.shaker.stop()
    gammas = {(s.frequency_hz, s.gamma) for s in model.states}
    assert gammas <= {(30.0, 4.0), (60.0, 4.0), (0.0, 0.0)}
    assert {s.bed_layers % 10 for s in model.states} == {0}
    assert len(model.states) <= 6


def test_the_simulated_balance_reports_overload_above_its_capacity():
    """The balance itself raises (not a patched tare): on read, on tare and while streaming."""
    import numpy as np
    import pytest

    from labflux.errors import BalanceOverload

    rig = build_sim_rig()
    world = rig.state
    capacity_kg = world.config.balance.capacity_g * 1e-3
    pan_kg = world.config.balance.collector_mass_g * 1e-3
    world.collected_kg = capacity_kg - pan_kg - 0.01  # 10 g below capacity: still reads
    rig.balance.tare()
    assert abs(rig.balance.read().mass_kg) < 1e-3
    world.collected_kg = capacity_kg - pan_kg + 0.01
    with pytest.raises(BalanceOverload, match="6200 g capacity"):
        rig.balance.read()
    with pytest.raises(BalanceOverload):
        rig.balance.tare()
    # grains landing take it over: the stream raises when the load crosses the capacity
    rig.operator.perform(OperatorStep("prepare", "fit", SetupSI(0, "x", 6.4e-3, 0.91e-3, 1500.0, 2500.0), fill_to_layers=90))
    world.collected_kg = capacity_kg - pan_kg - 0.02  # 20 g free: 4 s of the 5 g/s flux
    seen = []
    with pytest.raises(BalanceOverload, match=r"at t = \d"):
        for block in rig.balance.stream(20.0, 1.0):
            seen.append(block)
    assert 2 <= len(seen) <= 5 and np.all(np.diff(np.concatenate([b.t_s for b in seen])) > 0)
