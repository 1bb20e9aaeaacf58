"""The Γ loop's safety checks, each in both directions and on every path that stops it
(``labflux.control``, on the deterministic fakes of ``loop_fakes``):

- after settling, Γ more than 3 dB above *or* below the set-point aborts with the output off at
  once; inside the band it is corrected, not aborted; before settling it is not armed;
- on the way up the drive is held to V_max(f), the level at which the measured gain reaches the
  envelope's limit at f, whichever binds: the stroke, the peak velocity or Γ_max;
- every way the loop stops leaves the output off, and says so only when the output is off.
"""

from __future__ import annotations

import math
import re

import pytest

import labflux
from conftest import SMALL_PROTOCOL
from labflux import physics
from labflux.errors import EnvelopeError, LinkLost, SensorFault, ShakerFault, ShakerLinkLost
from labflux.hal import SettleCriteria
from labflux.rigspec import Envelope
from loop_fakes import FAST, make_loop

pytestmark = pytest.mark.timeout(60)


def _settled(f=40.0, gamma=4.0, **kw):
    loop, out, sensors, plant, clock = make_loop(**kw)
    loop.drive(f, gamma)
    loop.wait_settled(FAST)
    loop.read()
    assert out.on and loop.state.armed
    return loop, out, sensors, plant, clock


def _off_at_once(loop, out):
    assert not out.on and out.log[-1] == ("off now",)  # no ramp: cut at once
    assert (loop.state.vpp, loop.state.settled, loop.state.armed) == (0.0, False, False)
    assert not loop.driven


# -- Γ after settling: above and below -----------------------------------------------------------

@pytest.mark.parametrize("deviation_db", [3.5, -3.5, 8.0, -8.0], ids=["above", "below", "far-above", "far-below"])
def test_gamma_past_the_abort_band_after_settling_aborts_either_way(deviation_db):
    loop, out, sensors, plant, clock = _settled()
    plant.factor = 10 ** (deviation_db / 20)
    with pytest.raises(ShakerFault, match=re.escape(f"is {-deviation_db:+.1f} dB from the set-point 4 after settling")) as info:
        loop.read()
    assert type(info.value) is ShakerFault and "lost control" in str(info.value)  # both sensors agree
    _off_at_once(loop, out)


@pytest.mark.parametrize("deviation_db", [2.5, -2.5], ids=["above", "below"])
def test_gamma_inside_the_abort_band_is_corrected_not_aborted_either_way(deviation_db):
    loop, out, sensors, plant, clock = _settled(gamma=3.0)
    plant.factor = 10 ** (deviation_db / 20)
    report = loop.wait_settled(FAST)
    assert out.on and report.gamma_a == pytest.approx(3.0, rel=0.012)
    assert plant.gamma(out) == pytest.approx(3.0, rel=0.012)  # the vessel's Γ, not only the reading


@pytest.mark.parametrize("nominal_gain", [0.5 / 3.5, 0.5 * 3.5], ids=["plant-11dB-strong", "plant-11dB-weak"])
def test_before_settling_a_far_off_gamma_is_the_loops_to_correct(nominal_gain):
    """The abort is armed only once settled: a rig file's gain 11 dB off (inside the loop
    check's 12 dB) makes the first drive far off target, and the loop settles it."""
    loop, out, sensors, plant, clock = make_loop(nominal_gain=nominal_gain)
    loop.drive(40.0, 4.0)
    assert not loop.state.armed
    assert loop.wait_settled(FAST).gamma_a == pytest.approx(4.0, rel=0.012) and loop.state.armed


@pytest.mark.parametrize("factor", [0.5, 2.0], ids=["reads-low", "reads-high"])
def test_one_sensor_drifting_after_settling_is_a_sensor_fault_either_way(factor):
    loop, out, sensors, plant, clock = _settled()
    sensors.factor = [1.0, factor]
    with pytest.raises(SensorFault):
        for _ in range(3):
            loop.read()
    _off_at_once(loop, out)


# -- the envelope on the way up -----------------------------------------------------------------

VELOCITY_BOUND = Envelope(max_vmax_m_s=0.2)  # at 40 Hz: Γ ≤ 0.2 m/s · ω / g = 5.12
LIMITS = [(10.0, Envelope(), "stroke"), (40.0, VELOCITY_BOUND, "velocity"), (40.0, Envelope(), "gamma")]
PLANTS = {"linear": lambda v: 1.0, "compressive": lambda v: 2.0 / (1.0 + v / 10.0)}


def _binding(f, env, which):
    limits = {"stroke": physics.gamma_from_amplitude(f, env.max_stroke_mm * 1e-3),
              "velocity": env.max_vmax_m_s / physics.peak_velocity_m_s(f, 1.0), "gamma": env.max_gamma}
    assert min(limits, key=limits.get) == which  # the case is bound by the limit it names
    return env.max_gamma_at(f)


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("f,env,which", LIMITS, ids=[w for *_, w in LIMITS])
def test_a_set_point_on_the_limit_is_reached_from_below_and_settles_half_a_percent_inside(f, env, which, plant):
    limit = _binding(f, env, which)
    loop, out, sensors, p, clock = make_loop(gain=PLANTS[plant], nominal_gain=1.0, envelope=env)
    loop.drive(f, limit)
    report = loop.wait_settled(FAST)
    peak = max(g for _, g in out.true_gamma)
    assert peak <= limit * loop.settings.envelope_margin * (1 + 1e-9)  # never past it, not for a moment
    assert report.gamma_a == pytest.approx(limit * loop.settings.envelope_margin, rel=0.012)
    assert physics.amplitude_m(f, peak) <= env.max_stroke_mm * 1e-3
    assert physics.peak_velocity_m_s(f, peak) <= env.max_vmax_m_s


@pytest.mark.parametrize("f,env,which", LIMITS, ids=[w for *_, w in LIMITS])
def test_a_plant_that_weakens_at_the_limit_is_driven_back_only_to_the_limit(f, env, which):
    """A 2 dB sag while held at the limit: the loop drives up again, and V_max(f), from the gain
    it measures now, stops it at the limit."""
    limit = _binding(f, env, which)
    loop, out, sensors, plant, clock = make_loop(gain=lambda v: 2.0, nominal_gain=2.0, envelope=env)
    loop.drive(f, limit)
    loop.wait_settled(FAST)
    plant.factor = 10 ** (-2 / 20)
    n = len(out.true_gamma)
    loop.wait_settled(FAST)
    assert max(g for _, g in out.true_gamma[n:]) <= limit * loop.settings.envelope_margin * (1 + 1e-9)
    assert plant.gamma(out) == pytest.approx(limit * loop.settings.envelope_margin, rel=0.012)


@pytest.mark.xfail(strict=True, reason="the ramp goes to V_max from the loop check's gain: a plant whose gain "
                   "rises with drive (a bed that takes off lightens the load) overshoots the envelope (issue 24 report)")
def test_a_plant_whose_gain_rises_with_drive_stays_inside_the_envelope_on_the_way_up():
    loop, out, sensors, plant, clock = make_loop(gain=lambda v: 1.0 + v / 10.0, nominal_gain=1.0)
    limit = Envelope().max_gamma_at(10.0)
    loop.drive(10.0, limit)
    loop.wait_settled(FAST)
    assert max(g for _, g in out.true_gamma) <= limit


@pytest.mark.parametrize("f,gamma,what", [(10.0, 5.0, "stroke"), (40.0, 6.0, "peak velocity"), (40.0, 10.5, "outside")])
def test_a_set_point_past_a_limit_is_refused_before_anything_is_driven(f, gamma, what):
    loop, out, sensors, plant, clock = make_loop(envelope=VELOCITY_BOUND if what == "peak velocity" else None)
    with pytest.raises(EnvelopeError, match=what):
        loop.drive(f, gamma)
    assert out.log == [] and not out.on


# -- every stop path leaves the output off ------------------------------------------------------

def test_stop_ramps_down_then_switches_off_and_can_be_called_again():
    loop, out, sensors, plant, clock = _settled()
    n = len(out.log)
    loop.stop()
    assert out.log[-1] == ("output", False) and not out.on and not loop.driven
    ramp = [e[1] for e in out.log[n:] if e[0] == "vpp"]
    assert ramp == sorted(ramp, reverse=True) and ramp[-1] == out.min_vpp
    loop.stop()
    assert out.log[-1] == ("output", False) and len([e for e in out.log if e == ("output", False)]) == 1


def test_a_generator_that_stays_on_is_not_reported_off():
    loop, out, sensors, plant, clock = _settled()
    out.ignores_off = True
    loop.stop()
    assert out.on and loop.driven  # the loop says driven: what the generator says, not what was asked


STOPS = {
    "settle timeout": lambda loop, out, sensors, plant: (setattr(plant, "factor", 0.1),
                                                         loop.wait_settled(SettleCriteria(0.1, 0.0, 2.0))),
    "sensor exception": lambda loop, out, sensors, plant: (setattr(sensors, "fail", RuntimeError("gone")), loop.read()),
    "lost link": lambda loop, out, sensors, plant: (setattr(sensors, "fail", LinkLost("silent")), loop.read()),
    "open sensor": lambda loop, out, sensors, plant: (setattr(sensors, "factor", [0.0, 1.0]), loop.read()),
    "new frequency's loop check": lambda loop, out, sensors, plant: (setattr(sensors, "factor", [1.0, 0.0]),
                                                                     loop.drive(80.0, 4.0)),
}


@pytest.mark.parametrize("how", STOPS)
def test_every_fault_path_switches_the_output_off_and_says_so(how):
    loop, out, sensors, plant, clock = make_loop()
    loop.drive(40.0, 4.0)
    if how != "settle timeout":
        loop.wait_settled(FAST)
    with pytest.raises(ShakerFault) as info:
        STOPS[how](loop, out, sensors, plant)
    assert not out.on and ("off now",) in out.log and not loop.driven
    if how == "lost link":  # the generator may not have heard: unconfirmed until it answers
        assert type(info.value) is ShakerLinkLost and "unconfirmed" in str(info.value)


def test_ctrl_c_inside_the_loop_leaves_the_ramp_down_to_stop():
    loop, out, sensors, plant, clock = _settled()
    sensors.fail = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt):
        loop.read()
    assert out.on  # not cut: the caller ramps it down
    sensors.fail = None
    loop.stop()
    assert not out.on and out.log[-1] == ("output", False)


def test_a_run_stopped_by_a_sensor_fault_records_the_shaker_off(tmp_path):
    """The run's record says "off" only once the shaker says so (the simulated rig, a sensor
    fault at the first loop check)."""
    rig = tmp_path / "rocking.toml"
    rig.write_text("[sim_shaker]\nsensor_mismatch_fraction = 0.2\n")
    protocol_file = tmp_path / "small.toml"
    protocol_file.write_text(SMALL_PROTOCOL)
    with pytest.raises(SensorFault):
        labflux.run(labflux.load_protocol(protocol_file), rig=rig, out=tmp_path / "runs", progress=False)
    (run_dir,) = (tmp_path / "runs").iterdir()
    run = labflux.open_run(run_dir)
    assert run.status == "failed" and run.manifest["shaker_state"] == "off"
    assert "SensorFault" in run.manifest["reason"] and math.isfinite(len(run.summary))
