"""The closed Γ loop (labflux.control) against the simulated shaker plant on a SimWorld."""


import numpy as np
import pytest

from labflux import physics
from labflux.control import GammaLoop, LoopSettings
from labflux.errors import EnvelopeError, ShakerFault
from labflux.flux_model import ContinuumFluxModel
from labflux.hal import SettleCriteria, VibrationReading
from labflux.sim.clock import VirtualClock
from labflux.sim.config import SimRigConfig
from labflux.sim.plant import ShakerPlant, SimDriveOutput, SimVibrationSensors
from labflux.sim.world import SimWorld

pytestmark = pytest.mark.timeout(120)  # a hang guard: the fuzz runs took over 10 s with other work on the cores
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


# --- the loop's documented law on a plant without noise or lag ---------------------------------
#
# A deterministic drive and pair of sensors: Γ = G(V) V with the output on, read by sensors a
# and b with their own factors and phases, each measurement taking WINDOW_S of rig time.

import cmath  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402

from labflux.errors import LinkLost, SensorFault, ShakerLinkLost  # noqa: E402
from loop_fakes import Measured  # noqa: E402

WINDOW_S = 0.1


class FakeOutput:
    min_vpp, max_vpp = 0.01, 10.0

    def __init__(self, clock=None):
        self.on, self.vpp, self.log = False, 0.0, []
        self.ignores_off = self.off_now_fails = False
        self.clock, self.changed_s, self.previous_vpp = clock, -math.inf, 0.0

    @property
    def output_on(self):
        return self.on

    def prepare(self, frequency_hz, range_vpp):
        self.log.append(("prepare", frequency_hz, range_vpp))
        self.on, self.vpp = False, self.min_vpp

    def set_frequency(self, frequency_hz):
        self.log.append(("frequency", frequency_hz))

    def set_vpp(self, vpp):
        self.log.append(("vpp", vpp))
        self.previous_vpp, self.vpp = self.vpp, vpp
        if self.clock is not None:
            self.changed_s = self.clock.now()

    def output(self, on):
        self.log.append(("output", on))
        if on or not self.ignores_off:
            self.on = bool(on)

    def output_off_now(self):
        self.log.append(("off now",))
        if self.off_now_fails:
            raise OSError("generator gone")
        self.on = False



class FakeSensors:
    def __init__(self, output, clock, gain=lambda v: 0.5):
        self.output, self.clock, self.gain = output, clock, gain
        self.frequency_hz = None
        self.factor = [1.0, 1.0]
        self.phase_deg = [10.0, 10.0]
        self.fail = None  #: an exception the next measurement raises
        self.diagnostics = None
        self.lag_s = 0.0  #: a measurement started sooner than this after a drive change sees the old drive

    def gamma(self, vpp=None):
        vpp = self.output.vpp if vpp is None else vpp
        return self.gain(vpp) * vpp if self.output.on else 0.0

    def measure(self, frequency_hz):
        if self.fail is not None:
            raise self.fail
        lagging = self.clock.now() - self.output.changed_s < self.lag_s - 1e-12
        self.clock.sleep(WINDOW_S)
        g = self.gamma(self.output.previous_vpp if lagging else None)
        a, b = (g * k * cmath.exp(1j * math.radians(p)) for k, p in zip(self.factor, self.phase_deg))
        diag = (lambda d=self.diagnostics: d) if self.diagnostics is not None else None
        return Measured(self.clock.now(), frequency_hz, a, b, diag)

    def window_s(self, frequency_hz):
        return WINDOW_S


def fake_loop(gain=lambda v: 0.5, nominal_gain=0.5, **settings):
    clock = VirtualClock()
    out = FakeOutput(clock)
    sensors = FakeSensors(out, clock, gain)
    trace = []
    loop = GammaLoop(out, sensors, clock, CFG.envelope, nominal_gain, LoopSettings(**settings),
                     trace=lambda t, what, vpp, r: trace.append((t, what, vpp, r)))
    return loop, out, sensors, clock, trace


def compressive(v):
    return 0.5 / (1.0 + v / 10.0)  # the gain falls with drive: the feed-forward lands short


def test_the_loop_check_drives_20_db_below_the_nominal_prediction_and_the_ramp_rises_in_equal_db_steps():
    loop, out, sensors, clock, trace = fake_loop(nominal_gain=lambda f: 0.25)
    loop.drive(40.0, 4.0)
    assert out.log[0] == ("prepare", 40.0, out.max_vpp)  # range fixed for the largest drive, output off
    drives = [e[1] for e in out.log if e[0] == "vpp"]
    assert drives[0] == pytest.approx(0.1 * 4.0 / 0.25)  # 20 dB below what the nominal gain predicts
    assert out.log.index(("output", True)) == 2  # switched on at the loop-check level, not before
    t, what, vpp, r = trace[0]
    assert (t, what, vpp, r.frequency_hz) == (r.t_s, "loop_check", drives[0], 40.0) and r.gamma_a == pytest.approx(0.8)
    ramp = drives[1:]
    assert len(ramp) == loop.settings.ramp_up_steps and ramp[-1] == pytest.approx(4.0 / 0.5)  # the measured gain
    ratios = np.diff(np.log(drives))
    assert ratios == pytest.approx(np.full(len(ramp), ratios[0]))  # equal steps in dB
    s = loop.settings
    assert clock.now() == pytest.approx(s.loop_check_settle_s + WINDOW_S + 3 * s.ramp_up_step_s + s.plant_settle_s)
    assert sensors.frequency_hz == 40.0
    loop, out, *_ = fake_loop(nominal_gain=1.0)
    loop.drive(40.0, 4.0)
    assert out.log[1] == ("vpp", pytest.approx(0.1 * 4.0 / 1.0))  # a number is the gain at every f
    clock = VirtualClock()
    assert GammaLoop(out, FakeSensors(out, clock), clock, CFG.envelope).nominal_gain(40.0) == 1.0  # the default


def test_each_update_corrects_the_drive_by_k_times_the_error_in_db_at_most_half_a_db():
    loop, out, sensors, clock, trace = fake_loop(gain=compressive, nominal_gain=0.5)
    loop.drive(40.0, 2.0)
    loop.wait_settled(FAST)
    updates = [(t, vpp, r) for t, what, vpp, r in trace if what == "update"]
    assert len(updates) >= 4 and loop.state.updates == len(updates)
    s = loop.settings
    steps = []
    for (t0, v0, r0), (t1, v1, _) in zip(updates, updates[1:]):
        err = 20 * math.log10(2.0 / r0.gamma_mean)
        step = max(-s.max_step_db, min(s.max_step_db, s.gain_k * err))
        assert 20 * math.log10(v1 / v0) == pytest.approx(step, abs=1e-9)
        # a full settling wait after a step of 0.1 dB or more, half after a smaller one
        wait = s.plant_settle_s if abs(step) >= s.settled_db else 0.5 * s.plant_settle_s
        assert t1 - t0 == pytest.approx(WINDOW_S + wait)
        steps.append(step)
    assert max(steps) == pytest.approx(s.max_step_db)  # the clip was reached
    assert loop.state.last == updates[-1][2]


def test_settled_means_three_updates_in_a_row_within_the_band_counted_from_drive():
    loop, out, sensors, clock, trace = fake_loop(gain=compressive, nominal_gain=0.5)
    t_drive = clock.now()
    loop.drive(40.0, 2.0)
    clock.sleep(5.0)  # time between drive() and wait_settled() counts
    report = loop.wait_settled(FAST)
    updates = [r for _, what, _, r in trace if what == "update"]
    errs = [abs(20 * math.log10(2.0 / r.gamma_mean)) for r in updates]
    assert all(e < 0.1 for e in errs[-3:]) and errs[-4] >= 0.1  # three in a row, the one before out
    assert report.elapsed_s == pytest.approx(clock.now() - t_drive)
    assert (report.gamma_a, report.gamma_b) == (updates[-1].gamma_a, updates[-1].gamma_b)


def test_a_set_point_on_the_envelope_boundary_settles_half_a_percent_inside_it():
    loop, out, sensors, clock, trace = fake_loop()
    limit = CFG.envelope.max_gamma_at(10.0)  # the stroke binds at 10 Hz
    assert limit < CFG.envelope.max_gamma
    loop.drive(10.0, limit)
    report = loop.wait_settled(FAST)
    assert report.gamma_a == pytest.approx(limit * loop.settings.envelope_margin, rel=1e-9)
    assert max(r.gamma_a for _, _, _, r in trace) <= limit * loop.settings.envelope_margin * (1 + 1e-9)


def test_retargeting_at_the_same_frequency_keeps_the_output_on_and_a_new_frequency_restarts():
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 2.0)
    loop.wait_settled(FAST)
    n = len(out.log)
    loop.drive(40.0, 3.0)
    loop.wait_settled(FAST)
    assert ("output", False) not in out.log[n:] and not any(e[0] == "prepare" for e in out.log[n:])
    loop.drive(80.0, 3.0)  # same Γ, new frequency: down, off, a new loop check at 80 Hz
    assert ("prepare", 80.0, out.max_vpp) in out.log and sensors.frequency_hz == 80.0
    assert loop.wait_settled(FAST).gamma_a == pytest.approx(3.0, rel=0.012)


def test_stop_ramps_down_over_its_time_in_falling_steps_and_leaves_the_state_off():
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    n, t0 = len(out.log), clock.now()
    loop.stop()
    ramp = [e[1] for e in out.log[n:] if e[0] == "vpp"]
    assert np.all(np.diff(ramp) < 0) and ramp[-1] == out.min_vpp and out.log[-1] == ("output", False)
    assert clock.now() - t0 == pytest.approx(loop.settings.ramp_down_s)
    st = loop.state
    assert (st.vpp, st.settled, st.armed) == (0.0, False, False)
    with pytest.raises(ShakerFault, match="wait_settled called with the shaker off"):
        loop.wait_settled(FAST)
    r = loop.read()  # off: a plain measurement at the last frequency, no drive change
    assert (r.frequency_hz, r.gamma_a, r.gamma_b) == (40.0, 0.0, 0.0) and out.log[-1] == ("output", False)
    off, _, _, off_clock, _ = fake_loop()
    off_clock.sleep(7.0)
    assert off.read() == VibrationReading(7.0, 0.0, 0.0, 0.0, 0.0)  # never driven: nothing to measure
    loop, out, *_ = fake_loop()
    loop.drive(40.0, 4.0)
    out.ignores_off = True  # a generator that did not switch off
    v = loop.state.vpp
    loop.stop()
    assert loop.state.vpp == out.min_vpp and v > out.min_vpp  # where it was left, not 0


def test_readings_give_each_sensors_gamma_and_b_s_phase_relative_to_a():
    loop, out, sensors, clock, _ = fake_loop()
    sensors.phase_deg = [10.0, 13.0]
    loop.drive(40.0, 1.5)
    r = loop.read()
    assert r.phase_deg_b == pytest.approx(3.0) and r.frequency_hz == 40.0
    assert loop.state.diagnostics is None
    sensors.diagnostics = {"distortion_a": 0.01}
    loop.read()
    assert loop.state.diagnostics == {"distortion_a": 0.01}
    low, out, sensors, clock, _ = fake_loop()
    sensors.phase_deg = [10.0, 13.0]
    out.on, out.vpp = True, 1.0  # 0.5 g: the phase of a small reading is still a phase
    sensors.frequency_hz = 40.0
    assert low.read().phase_deg_b == pytest.approx(3.0)
    sensors.factor = [0.0, 1.0]  # a dead sensor: no phase to give
    dead = low.read()
    assert (dead.gamma_a, dead.phase_deg_b) == (0.0, 0.0) and dead.gamma_b == pytest.approx(0.5)


def test_the_loop_check_allows_12_db_between_expected_and_measured_on_each_sensor():
    for factor_db in (-11.6, 11.6):  # both sensors, so that they agree with each other
        loop, out, sensors, clock, _ = fake_loop()
        sensors.factor = [10 ** (factor_db / 20)] * 2
        loop.drive(40.0, 1.5)
        assert out.on
    for factor_db, sensor in ((-12.2, 1), (12.2, 0)):
        loop, out, sensors, clock, _ = fake_loop()
        sensors.factor[sensor] = 10 ** (factor_db / 20)
        with pytest.raises(SensorFault, match=f"loop check at 40 Hz: sensor {'ab'[sensor]} reads") as info:
            loop.drive(40.0, 1.5)
        assert ("over 12 dB above" in str(info.value)) == (factor_db > 0)
        assert not out.on


def test_sensors_that_disagree_warn_with_the_figures_and_a_dead_one_is_a_sensor_fault(caplog):
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    sensors.factor = [1.07, 1.0]
    with caplog.at_level(logging.WARNING, logger="labflux.control"):
        loop.read()
    assert "(7.0 %), phase 0.0°" in loop.state.warnings[-1] and caplog.records[-1].getMessage() == loop.state.warnings[-1]
    sensors.factor = [1.2, 1.0]
    loop.read()
    with pytest.raises(SensorFault, match="rocking or a loose sensor"):
        loop.read()
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    sensors.factor = [1.0, 0.0]  # sensor b goes silent: Γ falls 6 dB on the mean
    with pytest.raises(SensorFault, match="dB from the set-point 4 after settling .*silent sensor"):
        loop.read()
    assert not out.on and (loop.state.vpp, loop.state.armed) == (0.0, False)
    assert "(inf %), phase 180.0°" in loop.state.warnings[-1]
    for factor, phase in (([0.0, 0.0], [10.0, 10.0]), ([1.0, 1.0], [10.0, 190.0])):  # both silent; b flipped
        loop, out, sensors, clock, _ = fake_loop()
        loop.drive(40.0, 4.0)
        loop.wait_settled(FAST)
        sensors.factor, sensors.phase_deg = factor, phase
        with pytest.raises(SensorFault, match="dB from the set-point"):  # at the first reading: the mean collapses
            loop.read()
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    sensors.factor = [0.5, 0.5]  # both agree, and Γ is 6 dB off: lost control, not a sensor
    with pytest.raises(ShakerFault) as info:
        loop.read()
    assert type(info.value) is ShakerFault and "lost control" in str(info.value)


def test_a_fault_inside_the_loop_switches_off_at_once_and_says_what_it_was(caplog):
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    sensors.fail = RuntimeError("digitizer fell over")
    with pytest.raises(ShakerFault) as info:
        loop.read()
    assert type(info.value) is ShakerFault
    assert str(info.value) == "shaker loop failed (RuntimeError: digitizer fell over); output switched off"
    assert out.log[-1] == ("off now",) and (loop.state.vpp, loop.state.settled) == (0.0, False)
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    sensors.fail = LinkLost("digitizer silent")
    with pytest.raises(ShakerLinkLost, match=r"shaker loop lost a link \(LinkLost: digitizer silent\); output switched off"):
        loop.read()
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    out.off_now_fails = True
    sensors.fail = RuntimeError("digitizer fell over")
    with caplog.at_level(logging.ERROR, logger="labflux.control"), pytest.raises(ShakerFault):
        loop.read()
    assert caplog.records[-1].getMessage() == "could not switch the output off: generator gone"
    loop, out, sensors, clock, _ = fake_loop()
    loop.drive(40.0, 4.0)
    sensors.fail = KeyboardInterrupt()  # Ctrl-C: left to the runner's ramp down, not cut here
    with pytest.raises(KeyboardInterrupt):
        loop.read()
    assert out.on


def test_two_envelope_problems_are_both_named():
    loop, *_ = fake_loop()
    with pytest.raises(EnvelopeError, match=r"shaker refused f = 500 Hz, Γ = 20: .*; Γ = 20 is outside"):
        loop.drive(500.0, 20.0)


def test_each_update_is_in_the_debug_log_with_its_diagnostics(caplog):
    loop, out, sensors, clock, _ = fake_loop()
    sensors.diagnostics = {"distortion_a": 0.01}
    loop.drive(40.0, 4.0)
    with caplog.at_level(logging.DEBUG, logger="labflux.control"):
        r = loop.read()
    assert caplog.records[-1].getMessage() == (f"f = 40 Hz, Γ a/b = {r.gamma_a:.4g}/{r.gamma_b:.4g}, "
                                               "{'distortion_a': 0.01}")


def test_a_2_db_sag_at_the_lowest_gamma_is_corrected_not_aborted():
    gain = {"g": 0.5}
    loop, out, sensors, clock, _ = fake_loop(gain=lambda v: gain["g"])
    loop.drive(40.0, 1.25)
    loop.wait_settled(FAST)
    gain["g"] = 0.5 * 10 ** (-2.0 / 20)  # Γ falls to 0.99: below 1 g, inside the 3 dB abort band
    loop.read()
    assert out.on
    assert loop.wait_settled(FAST).gamma_a == pytest.approx(1.25, rel=0.012)


def test_the_gain_follows_the_plant_from_measurements_it_had_time_to_settle_for():
    """A measurement taken after only half the settling wait sees the drive before the change
    (this plant lags): it corrects Γ but must not set the gain, which V_max(f) is made from."""
    gain = {"g": 0.5}
    loop, out, sensors, clock, _ = fake_loop(gain=lambda v: gain["g"])
    sensors.lag_s = loop.settings.plant_settle_s
    loop.drive(40.0, 2.0)
    loop.wait_settled(FAST)
    gain["g"] = 0.5 * 1.05  # the plant warms up: 0.42 dB more Γ per volt
    loop.wait_settled(FAST)
    assert loop.state.gain_gamma_per_vpp == pytest.approx(gain["g"], rel=1e-9)


class StarvedWorldClock(VirtualClock):
    """An emulated world's clock as a loop starved of the CPU sees it (the governed clock of an
    in-process emulated rig beside busy processes): the world runs on while each of the loop's
    exchanges waits its turn."""

    emulated_world = True  #: as the emulators' governed and served clocks say


def test_a_settle_over_a_starved_emulated_world_makes_its_loop_updates_before_timing_out():
    """Beside busy processes, over the emulated rig at × 50 (bench night at 60 Hz, Γ = 4), the
    generator's set-up, the loop check and the ramp took 24 rig s of the settle's 30 and one
    loop update 5.8 (0.35 quiet): the first update, 0.13 dB short (the loop-check gain at
    -20 dB misses the plant's compression), was the only one before the timeout failed the
    settle with Γ in hand. The runner's criteria over an emulated world's clock make the loop
    updates of a quiet settle first; Γ is then held inside the band and the envelope."""
    from labflux.hal import SERVED_CLOCK_SETTLE_UPDATES, settle_update_floor

    def gain(v):  # Γ/V as the emulated plant's was measured at 60 Hz: 2.027 at 0.2 Vpp, 1.998 at 1.97
        return 2.03 / math.sqrt(1.0 + (v / 11.5) ** 2)

    clock = StarvedWorldClock()
    out = FakeOutput(clock)
    sensors = FakeSensors(out, clock, gain)
    trace = []
    loop = GammaLoop(out, sensors, clock, CFG.envelope, 2.03, trace=lambda t, what, vpp, r: trace.append((t, r)))

    def costs(fn, rig_s):
        def exchange(*args, **kwargs):
            clock.sleep(rig_s)  # answered late: the world ran on meanwhile
            return fn(*args, **kwargs)

        return exchange

    out.prepare = costs(out.prepare, 12.0)  # a dozen commands, each checked with SYST:ERR?
    out.output = costs(out.output, 1.5)
    out.set_vpp = costs(out.set_vpp, 1.1)
    sensors.measure = costs(sensors.measure, 5.6)  # DIG, *OPC?, two preambles and blocks

    criteria = SettleCriteria(tolerance_db=0.1, hold_s=1.0, timeout_s=30.0, min_updates=settle_update_floor(clock))
    loop.drive(60.0, 4.0)
    assert clock.now() > 20.0  # the bring-up alone took most of the timeout
    report = loop.wait_settled(criteria)
    assert report.settled and report.elapsed_s > criteria.timeout_s  # a settle the old floor (0) failed
    errors = [20 * math.log10(4.0 / r.gamma_mean) for _, r in trace[1:]]  # the loop check aside
    assert errors[0] > 0.1 and all(abs(e) < 0.1 for e in errors[-3:])  # first out of band, the last three in
    assert len(errors) < criteria.min_updates == SERVED_CLOCK_SETTLE_UPDATES  # a quiet settle's few
    assert max(r.gamma_mean for _, r in trace) <= CFG.envelope.max_gamma_at(60.0)
