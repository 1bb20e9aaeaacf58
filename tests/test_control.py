"""The closed Γ loop (labflux.control) against the simulated shaker plant on a SimWorld."""


import numpy as np
import pytest

from labflux import physics
from labflux.control import GammaLoop, LoopSettings
from labflux.errors import EnvelopeError, ShakerFault
from labflux.hal import SettleCriteria
from labflux.sim.clock import VirtualClock
from labflux.sim.config import SimRigConfig
from labflux.flux_model import ContinuumFluxModel
from labflux.sim.plant import ShakerPlant, SimDriveOutput, SimVibrationSensors
from labflux.sim.world import SimWorld

pytestmark = pytest.mark.timeout(30)
CFG = SimRigConfig()
FAST = SettleCriteria(tolerance_db=0.1, hold_s=0.0, timeout_s=10.0)


def make(max_vpp=10.0, nominal_factor=1.0, settings=LoopSettings(), seed=(1, 2, 3)):
    clock = VirtualClock()
    world = SimWorld(CFG, ContinuumFluxModel(), clock)
    world.seed_repeat(seed)
    plant = ShakerPlant(world)
    out = SimDriveOutput(plant, max_vpp=max_vpp)
    sensors = SimVibrationSensors(plant)
    loop = GammaLoop(out, sensors, clock, CFG.envelope, lambda f: nominal_factor * plant.nominal_gain(f), settings)
    return loop, plant, sensors, clock


def grid():
    for f in (6.0, 7.0, 10.0, 14.4, 20.0, 40.0, 100.0, 250.0, 400.0):
        for g in (1.25, 2.0, 4.0, 7.0, 10.0):
            if not CFG.envelope.drive_problems(f, g):
                yield f, g


def trajectory(plant, clock, n=6000):
    t = np.linspace(0.0, clock.now(), n)
    return t, plant.gamma_history(t)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])  # sensor noise
@pytest.mark.parametrize("nominal_factor", [1.0, 0.4, 2.5])  # rig file's gain right, or off by −8/+8 dB
def test_settles_within_1_percent_in_under_2_s_across_the_envelope_and_never_leaves_it(nominal_factor, seed):
    cases = list(grid())
    assert len(cases) >= 30 and (6.0, 1.25) in cases and (14.4, 10.0) in cases and (400.0, 10.0) in cases
    worst = 0.0
    for f, g in cases:
        loop, plant, _, clock = make(nominal_factor=nominal_factor, seed=(seed,))
        loop.drive(f, g)
        report = loop.wait_settled(FAST)
        assert report.settled
        assert report.elapsed_s < 2.0, (f, g, report.elapsed_s)
        t, gam = trajectory(plant, clock)
        assert gam[-1] == pytest.approx(g, rel=0.01), (f, g)
        worst = max(worst, report.elapsed_s)
        # never outside the envelope, not even for a moment, not even at its boundary
        limit = CFG.envelope.max_gamma_at(f)
        assert gam.max() <= limit, (f, g, gam.max(), limit)
        assert physics.amplitude_m(f, gam.max()) <= CFG.envelope.max_stroke_mm * 1e-3
        assert physics.peak_velocity_m_s(f, gam.max()) <= CFG.envelope.max_vmax_m_s
        loop.stop()
        assert not loop.driven and plant.history[-1].gamma_to == 0.0
    assert worst > 0.5  # the low frequencies take real time: measurement windows are whole cycles


def test_the_loop_corrects_a_plant_that_is_not_linear():
    loop, plant, _, clock = make()
    loop.drive(60.0, 10.0)
    loop.wait_settled(FAST)
    # compression: the gain at full drive is below the gain at the loop check, so the loop
    # had to correct the feed-forward level; it did so in clipped steps
    assert loop.state.updates > 3
    _, gam = trajectory(plant, clock)
    assert gam[-1] == pytest.approx(10.0, rel=0.01)


def test_loop_check_starts_20_dB_below():
    loop, plant, _, clock = make()
    loop.drive(40.0, 5.0)
    first_on = next(d for d in plant.history if d.gamma_to > 0)
    assert first_on.gamma_to == pytest.approx(0.5, rel=0.02)


def test_envelope_is_checked_before_anything_is_driven():
    loop, plant, _, _ = make()
    with pytest.raises(EnvelopeError, match="stroke"):
        loop.drive(10.0, 10.0)  # A = 24.8 mm
    with pytest.raises(EnvelopeError):
        loop.drive(500.0, 2.0)
    assert not loop.driven and all(d.gamma_to == 0 for d in plant.history)


def test_open_sensor_fails_the_loop_check_with_the_output_off():
    loop, plant, sensors, clock = make()
    sensors.dead[1] = True
    with pytest.raises(ShakerFault, match="sensor b.*open"):
        loop.drive(30.0, 4.0)
    assert not loop.driven
    _, gam = trajectory(plant, clock)
    assert gam.max() < 0.5 * 1.05  # never above the loop-check level
    assert plant.history[-1].gamma_to == 0.0


def test_sensor_going_silent_after_settling_aborts_with_output_off():
    loop, plant, sensors, clock = make()
    loop.drive(30.0, 4.0)
    loop.wait_settled(FAST)
    loop.read()
    sensors.dead[0] = True
    with pytest.raises(ShakerFault):
        for _ in range(5):
            loop.read()
    assert not loop.driven and not plant.on
    _, gam = trajectory(plant, clock)
    assert gam.max() < 4.0 * 1.05  # it did not chase the silent sensor up


def test_sensors_disagreeing_warn_then_abort():
    loop, plant, sensors, _ = make()
    loop.drive(30.0, 4.0)
    loop.wait_settled(FAST)
    sensors.extra_gain[1] = 1.07  # past the 5 % warning, below the 10 % abort
    for _ in range(4):
        loop.read()
    assert loop.driven and any("disagree" in w for w in loop.state.warnings)
    sensors.extra_gain[1] = 1.2
    loop.read()  # first update past the threshold: warns
    assert loop.driven
    with pytest.raises(ShakerFault, match="disagree"):
        loop.read()
    assert not loop.driven


def test_phase_disagreement_aborts():
    loop, _, sensors, _ = make()
    loop.drive(100.0, 3.0)
    loop.wait_settled(FAST)
    sensors.extra_phase_deg[1] = 20.0
    with pytest.raises(ShakerFault, match="phase"):
        for _ in range(3):
            loop.read()
    assert not loop.driven


def test_flipped_sensor_collapses_the_mean_and_is_caught():
    loop, _, sensors, _ = make()
    sensors.extra_phase_deg[1] = 180.0
    with pytest.raises(ShakerFault):
        loop.drive(50.0, 3.0)
    assert not loop.driven


def test_stop_ramps_down_before_switching_off():
    loop, plant, _, clock = make()
    loop.drive(50.0, 6.0)
    loop.wait_settled(FAST)
    n = len(plant.history)
    t0 = clock.now()
    loop.stop()
    ramp = plant.history[n:]
    targets = [d.gamma_to for d in ramp]
    assert len(ramp) >= 5 and targets == sorted(targets, reverse=True)
    assert targets[-2] < 0.1 * 6.0 and targets[-1] == 0.0  # off only from the bottom
    assert clock.now() - t0 >= loop.settings.ramp_down_s * 0.99
    loop.stop()  # safe to call again


def test_unreachable_set_point_times_out_with_output_off():
    loop, plant, _, _ = make(max_vpp=0.5)
    loop.drive(50.0, 6.0)
    with pytest.raises(ShakerFault, match="did not settle"):
        loop.wait_settled(SettleCriteria(tolerance_db=0.1, hold_s=0.0, timeout_s=2.0))
    assert not loop.driven and plant.history[-1].gamma_to == 0.0


def test_exception_in_the_sensors_switches_off_at_once():
    loop, plant, sensors, _ = make()
    loop.drive(50.0, 3.0)
    loop.wait_settled(FAST)

    def broken(f):
        raise RuntimeError("digitizer fell over")

    sensors.measure = broken
    with pytest.raises(ShakerFault, match="digitizer fell over"):
        loop.read()
    assert not loop.driven and plant.history[-1].gamma_to == 0.0


def test_retarget_at_same_frequency_and_new_frequency():
    loop, plant, _, clock = make()
    loop.drive(50.0, 2.0)
    loop.wait_settled(FAST)
    loop.drive(50.0, 5.0)
    loop.wait_settled(FAST)
    assert trajectory(plant, clock)[1][-1] == pytest.approx(5.0, rel=0.01)
    loop.drive(120.0, 3.0)  # ramps down, new loop check at 120 Hz
    loop.wait_settled(FAST)
    assert plant.frequency_hz == 120.0
    assert trajectory(plant, clock)[1][-1] == pytest.approx(3.0, rel=0.01)


def test_a_second_wait_at_the_same_set_point_counts_from_now():
    """Repeats at one point call drive() (nothing to do) and wait_settled() again, long after
    the first drive: that must not count as a settle timeout."""
    loop, _, _, clock = make()
    loop.drive(40.0, 3.0)
    loop.wait_settled(FAST)
    clock.sleep(60.0)  # an acquisition
    loop.read()
    loop.drive(40.0, 3.0)
    report = loop.wait_settled(SettleCriteria(tolerance_db=0.1, hold_s=0.2, timeout_s=5.0))
    assert report.settled and report.elapsed_s < 2.0


def test_simulated_rig_runs_this_loop_and_its_state_survives_a_snapshot():
    import json

    from labflux.sim.rig import build_sim_rig

    rig = build_sim_rig()
    rig.shaker.drive(40.0, 3.0)
    rig.shaker.wait_settled(FAST)
    assert rig.shaker.loop.state.updates >= 3  # the closed loop, not a set-point shortcut
    snap = json.loads(json.dumps(rig.snapshot(), allow_nan=False))  # strict JSON for the journal
    other = build_sim_rig()
    other.restore(snap)
    assert other.shaker.driven and other.shaker.loop.state.vpp == pytest.approx(rig.shaker.loop.state.vpp)
    other.shaker.drive(40.0, 3.0)  # same set-point: no new loop check, no ramp from rest
    report = other.shaker.wait_settled(FAST)
    assert report.gamma_a == pytest.approx(3.0, rel=0.01)
    assert all(d.gamma_to > 2.5 for d in other.shaker.plant.history)
    with pytest.raises(EnvelopeError):
        rig.shaker.drive(6.0, 10.0)
    rig.shaker.stop()
    assert not rig.shaker.driven and rig.state.gamma_at(rig.clock.now()) == 0.0


def test_sim_sensor_window_mean_is_the_exact_mean_of_the_drive():
    from labflux.sim.world import Drive

    loop, plant, _, clock = make()
    plant.world.drive = Drive(50.0, 1.0, 3.0, 10.0, 0.05)
    for t0, t1 in ((9.0, 9.5), (9.9, 10.2), (10.01, 10.07), (11.0, 11.3)):
        ts = np.linspace(t0, t1, 200001)
        expected = np.mean([plant.world.drive.gamma_at(float(t)) for t in ts[::100]])
        assert plant.mean_gamma(t0, t1) == pytest.approx(expected, rel=2e-3)


def _settle_with_trace(hold_s):
    clock = VirtualClock()
    world = SimWorld(CFG, ContinuumFluxModel(), clock)
    world.seed_repeat((5,))
    plant = ShakerPlant(world)
    readings = []
    loop = GammaLoop(SimDriveOutput(plant, max_vpp=10.0), SimVibrationSensors(plant), clock, CFG.envelope,
                     plant.nominal_gain, trace=lambda t, what, vpp, r: readings.append(r))
    loop.drive(40.0, 4.0)
    report = loop.wait_settled(SettleCriteria(tolerance_db=0.1, hold_s=hold_s, timeout_s=30.0))
    return report, readings, clock.now()


def test_settling_holds_gamma_within_the_tolerance_for_the_hold_time():
    """README: Γ must hold within 0.1 dB on both sensors for 1 s before the balance is tared."""
    quick, _, _ = _settle_with_trace(0.0)
    report, readings, t_end = _settle_with_trace(1.0)
    assert report.settled
    assert quick.elapsed_s + 1.0 - 0.1 <= report.elapsed_s <= quick.elapsed_s + 1.5  # the hold is waited for
    held = [r for r in readings if r.t_s >= t_end - 1.0]
    assert len(held) >= 5  # the loop kept measuring through the hold
    for r in held:
        for gamma in (r.gamma_a, r.gamma_b, r.gamma_mean):
            assert abs(20 * np.log10(gamma / 4.0)) < 0.1 + 0.05, r  # mean within 0.1 dB; sensors 0.5 % apart
        assert abs(20 * np.log10(r.gamma_mean / 4.0)) < 0.1


def test_a_reading_outside_the_tolerance_restarts_the_hold():
    """A Γ that leaves the band during the hold does not count: the hold starts again."""
    report, readings, t_end = _settle_with_trace(1.0)
    big = [r for r in readings if abs(20 * np.log10(max(r.gamma_mean, 1e-9) / 4.0)) >= 0.1]
    last_out = max(r.t_s for r in big)  # the ramp up is outside the band
    assert t_end - last_out >= 1.0 - 1e-6
