"""The five bugs that once passed the whole suite (issue 24), each with a test that fails on the
planted form and passes on the right one. Each test's docstring says which form it guards.

1. the Γ loop not aborting when Γ rises far above the set-point after settling;
2. the scope's volts with y-origin and y-reference swapped;
3. the settled-bed cache key without the DEM engine's version;
4. the runner fitting the flux without the grain mass (no grain-count floor on stated errors);
5. ``--notify`` not told when a run fails.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

import labflux
from conftest import SMALL_PROTOCOL, run_labflux
from labflux import physics
from labflux.errors import ShakerFault
from loop_fakes import FAST, make_loop

pytestmark = pytest.mark.timeout(120)


# -- 1. the Γ loop's abort above the set-point ------------------------------------------------

@pytest.mark.parametrize("jump_db", [4.0, 6.0, 12.0])
def test_gamma_far_above_the_set_point_after_settling_aborts_with_the_output_off(jump_db):
    """Guards ``abs(err) > abort_deviation_db`` in ``GammaLoop.update``: the planted form
    ``err > abort_deviation_db`` aborts only when Γ falls too low, and lets a plant whose Γ rose
    past the 3 dB band (the dangerous direction, for the vessel and the shaker) be walked back
    down half a dB an update while it shakes."""
    loop, out, sensors, plant, clock = make_loop()
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    loop.read()
    assert out.on
    plant.factor = 10 ** (jump_db / 20)  # the plant suddenly gives more Γ per volt (a bed that took off)
    with pytest.raises(ShakerFault, match=rf"is -{jump_db:.1f} dB from the set-point 4 after settling"):
        loop.read()
    assert not out.on and out.log[-1] == ("off now",)  # off at once, no ramp
    assert loop.state.vpp == 0.0 and not loop.state.armed


# -- 2. the scope's volts: y-origin and y-reference -------------------------------------------

def test_volts_use_the_y_reference_and_the_y_origin_each_in_its_place():
    """Guards ``(code − yreference) · yincrement + yorigin`` in ``decode_words``: swapping the
    two (``(code − yorigin) · yincrement + yreference``) gives the same volts only when both are
    0, which is all the emulators reported before."""
    from labflux.drivers.digitizer import Preamble, decode_words

    pre = Preamble(1, 0, 3, 1, 1e-4, 0.0, 0.0, y_increment_v=1e-3, y_origin_v=0.25, y_reference=-200.0)
    words = np.array([-200, 0, 1000], dtype=">i2").tobytes()
    assert decode_words(words, pre) == pytest.approx([0.25, 0.45, 1.45], abs=1e-12)


@pytest.mark.parametrize("shift", [-12_000, 700, 20_000])
def test_the_scope_reads_the_same_gamma_and_volts_whatever_y_reference_it_reports(shift):
    """The same guard through the InfiniiVision driver and emulator: a scope that reports its
    y-reference ``shift`` codes away from 0 (and the y-origin that goes with it) gives the
    sensors' Γ and their volts, centred on 0. On the swapped form the volts carry an
    offset of thousands of volts and the trace is refused as clipped."""
    from labflux.drivers.digitizer import DigitizerAccelerometers, SensorCalibration
    from labflux.drivers.emulators.base import TcpServer
    from labflux.drivers.emulators.digitizer import sine_source
    from labflux.drivers.emulators.infiniivision import InfiniiVisionEmulator
    from labflux.drivers.infiniivision import InfiniiVisionScope
    from labflux.drivers.transport import Transport

    emu = InfiniiVisionEmulator(source=sine_source(gamma=(2.5, 1.5), frequency_hz=40.0), noise_v=0.0,
                                sensitivity_mv_per_g=(100.0, 100.0), seed=3, y_reference_shift=shift)
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=0.5) as t:
        acc = DigitizerAccelerometers(InfiniiVisionScope(t), (SensorCalibration(100.0), SensorCalibration(100.0)))
        m = acc.measure(40.0)
        acq = acc.digitizer.acquire((1, 2))
    assert (m.gamma_a, m.gamma_b) == pytest.approx((2.5, 1.5), rel=0.01)
    peaks = np.abs(acq.volts).max(axis=1)  # 0.1 V/g; the 1 % second harmonic adds to the peak
    assert peaks == pytest.approx([0.25, 0.15], rel=0.03) and np.abs(acq.volts.mean(axis=1)).max() < 0.005


# -- 3. the settled-bed cache key ---------------------------------------------------------------

def test_a_settled_bed_from_another_engine_version_is_not_reused(monkeypatch, tmp_path):
    """Guards ``data["engine_version"] = ENGINE_VERSION`` in the settled bed's key
    (``labflux.sim.dem.cache``): without it a bed settled by an older engine (a different bed,
    to the last bit) is loaded by a newer one. The key follows the settle's inputs, not the
    drive or the hole (one settled bed serves every drive of a scene)."""
    from labflux.sim.dem import cache
    from labflux.sim.dem.scene import parse_scene

    scene = parse_scene({"name": "a", "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7},
                         "container": {"box_x_mm": 30, "box_y_mm": 30, "hole_diameter_mm": 10},
                         "fill": {"z_high_mm": 40}})
    now = cache.settled_bed_path(scene, 1e-5, tmp_path)
    assert now == cache.settled_bed_path(scene, 1e-5, tmp_path)  # a key, not a fresh name
    assert now != cache.settled_bed_path(scene, 2e-5, tmp_path)  # the step is in it
    other_hole = scene.model_copy(update={"container": scene.container.model_copy(update={"hole_diameter_mm": 12})})
    assert cache.settled_bed_path(other_hole, 1e-5, tmp_path) == now  # the hole is closed while it settles
    other_grains = scene.model_copy(update={"grains": scene.grains.model_copy(update={"friction": 0.3})})
    assert cache.settled_bed_path(other_grains, 1e-5, tmp_path) != now
    monkeypatch.setattr(cache, "ENGINE_VERSION", cache.ENGINE_VERSION + 1)
    assert cache.settled_bed_path(scene, 1e-5, tmp_path) != now


# -- 4. the grain-count floor in a run ------------------------------------------------------------

@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    protocol = labflux.load_protocol(_protocol_file(tmp_path_factory.mktemp("p")))
    return labflux.run(protocol, out=tmp_path_factory.mktemp("runs"), progress=False)


def _protocol_file(folder):
    path = folder / "small.toml"
    path.write_text(SMALL_PROTOCOL)
    return path


def test_every_repeat_of_a_run_states_an_error_at_or_above_the_grain_count_limit(small_run):
    """Guards ``fit_flux(..., grain_kg=physics.grain_mass_kg(...))`` in the runner: without the
    grain mass, a run's repeats keep the random walk they fitted, some below grain counting's
    q = Φ m_grain, and state errors under √(Φ m_grain / T) (``fit_flux``'s own tests pass
    either way: this is the wiring between the runner and the fit)."""
    assert small_run.status == "complete"
    n = 0
    for row in small_run.points:
        for repeat in range(int(row["n_repeats"])):
            meta = small_run.mt(row["point"], repeat).attrs["labflux"]
            m_grain = physics.grain_mass_kg(meta["grain_diameter_m"], meta["particle_density_kg_m3"])
            flux = meta["flux_kg_s"]
            window_s = meta["acquisition_s"] - meta["transient_s"]  # the fit's window is within it
            assert meta["flux_random_walk_kg2_s"] >= flux * m_grain * (1 - 1e-3), (row["point"], repeat)
            assert meta["flux_stderr_kg_s"] >= math.sqrt(flux * m_grain / window_s), (row["point"], repeat)
            n += 1
    assert n == 9


# -- 5. --notify when a run fails ---------------------------------------------------------------

NOTIFY_SCRIPT = """import sys
with open(sys.argv[1], "a") as fh:
    fh.write(" ".join(sys.argv[2:]) + "\\n")
"""


def test_notify_is_told_once_when_a_run_fails(tmp_path, write_protocol):
    """Guards ``notifier("failed")`` where a run stops on a fault: an unattended run that fails
    must tell the command, once, with the run folder and ``failed`` (the planted form leaves
    ``told.txt`` unwritten)."""
    proto = write_protocol(SMALL_PROTOCOL)
    rig = tmp_path / "rocking.toml"
    rig.write_text("[sim_shaker]\nsensor_mismatch_fraction = 0.2\n")  # past the 10 % abort: a sensor fault
    script = tmp_path / "notify.py"
    script.write_text(NOTIFY_SCRIPT)
    told = tmp_path / "told.txt"
    res = run_labflux("run", proto, "--rig", rig, "--out", tmp_path / "runs", "--quiet",
                      "--notify", f"{sys.executable} {script} {told}")
    assert res.returncode == 3, res.stderr
    (run,) = (tmp_path / "runs").iterdir()
    assert labflux.open_run(run).status == "failed"
    assert told.exists(), "--notify was not told that the run failed"
    assert told.read_text().splitlines() == [f"{run} failed"]
