"""The SimWorld asks an expensive flux model for steady states only."""

from labflux.sim.config import SimRigConfig
from labflux.sim.rig import build_sim_rig
from labflux.hal import OperatorStep, SetupSI
from labflux.hal import SettleCriteria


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
