"""Independent anchors: numbers someone else wrote down (the paper, DESIGN.md, the README) and
hand calculations written out here, never the code under test compared with itself.

The synthetic data for the fits are made from formulas written in this file, with parameters
away from the simulator's defaults, so a fit that drifts together with ``labflux.physics``
(e.g. the exponent of Eqn 5 changed in both places it is written) fails here.
"""

import math

import numpy as np
import pytest

from labflux import physics
from labflux.analysis.fits.pipeline import analyse
from labflux.analysis.runs import combined_points, load_runs
from labflux.store import SUMMARY_COLUMNS, RunStore

G = 9.81  # the paper's g, written out


def eqn5_by_hand(v_m_s, alpha, d_m):
    """Φ/Φ0 = (1 + v²/(α g d))^-3, the paper's Eqn 5."""
    return (1.0 + v_m_s**2 / (alpha * G * d_m)) ** -3


def beverloo_by_hand(D_m, d_m, c=0.54, k=1.3, rho=1500.0):
    """Φ0 = C ρ_B √g (D − k d)^(5/2), the paper's Eqn 1."""
    return c * rho * math.sqrt(G) * (D_m - k * d_m) ** 2.5


# --- Eqn 5 -------------------------------------------------------------------------------------

@pytest.mark.parametrize("vmax_m_s,paper", [(0.1, 0.968), (0.2, 0.880), (0.3, 0.755), (0.4, 0.618)])
def test_eqn5_gives_the_papers_numbers_for_2_mm_grains(vmax_m_s, paper):
    """README's DEM table: Φ/Φ0 of the paper's law with α = 46.8 for d = 2 mm."""
    got = physics.dilation_flux_ratio(vmax_m_s, 46.8, 2e-3)
    assert got == pytest.approx(paper, abs=6e-4)  # the paper's three digits
    assert got == pytest.approx(eqn5_by_hand(vmax_m_s, 46.8, 2e-3), rel=1e-12)


def test_eqn5_hand_calculation_at_one_point():
    # v = 0.3 m/s, α = 21.3, d = 0.91 mm: α g d = 0.190147 m²/s², s = 0.09 / 0.190147 = 0.47332,
    # Φ/Φ0 = 1.47332^-3 = 0.31268
    assert physics.gap_ratio(0.3, 21.3, 0.91e-3) == pytest.approx(0.47332, abs=1e-5)
    assert physics.dilation_flux_ratio(0.3, 21.3, 0.91e-3) == pytest.approx(0.31268, abs=1e-5)


@pytest.mark.parametrize("vmax_m_s", [0.05, 0.1, 0.2, 0.25])
def test_the_simulated_flux_follows_eqn5_below_the_saturation_knee(vmax_m_s):
    """The continuum model's own copy of the law, against the hand formula (α = 23.4 × 0.91)."""
    d = 0.91e-3
    f = 4.0 * G / (2 * math.pi * vmax_m_s)  # Γ = 4: f = Γ g / (2π v)
    got = physics.continuum_flux_ratio(f, 4.0, d)
    assert got == pytest.approx(eqn5_by_hand(vmax_m_s, 23.4 * 0.91, d), rel=1e-9)


def test_alpha_is_proportional_to_grain_size_with_the_papers_slope():
    assert physics.alpha_for_grain(0.91e-3) == pytest.approx(21.294, abs=1e-3)
    assert physics.alpha_for_grain(2e-3) == pytest.approx(46.8, abs=1e-9)


def test_kinematics_by_hand():
    # f = 50 Hz, Γ = 4: ω = 314.159 rad/s, A = 4 · 9.81 / ω² = 0.39758 mm, v = A ω = 0.12490 m/s
    assert physics.amplitude_m(50.0, 4.0) == pytest.approx(0.39758e-3, rel=1e-4)
    assert physics.peak_velocity_m_s(50.0, 4.0) == pytest.approx(0.124905, rel=1e-4)
    assert physics.frequency_from_vmax(0.124905, 4.0) == pytest.approx(50.0, rel=1e-4)
    assert physics.gamma_from_vmax(50.0, 0.124905) == pytest.approx(4.0, rel=1e-4)
    assert physics.amplitude_from_vmax(50.0, 0.124905) == pytest.approx(0.39758e-3, rel=1e-4)
    assert physics.peak_velocity_from_amplitude(50.0, 0.39758e-3) == pytest.approx(0.124905, rel=1e-4)
    assert physics.frequency_from_amplitude_and_vmax(0.39758e-3, 0.124905) == pytest.approx(50.0, rel=1e-4)


# --- Beverloo ----------------------------------------------------------------------------------

def test_beverloo_gives_4_99_g_s_for_the_quickstart_hole_and_by_hand():
    # D − k d = 6.4 − 1.183 = 5.217 mm; 0.54 · 1500 · √9.81 · (5.217e-3)^2.5 = 4.988 g/s
    assert beverloo_by_hand(6.4e-3, 0.91e-3) == pytest.approx(4.988e-3, rel=1e-3)
    got = physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3)
    assert got == pytest.approx(4.99e-3, abs=0.005e-3)  # DESIGN.md and README: 4.99 g/s
    assert got == pytest.approx(beverloo_by_hand(6.4e-3, 0.91e-3), rel=1e-12)
    # other C, k, ρ_B, and the free-exponent form at n = 5/2 and at n = 3
    assert physics.beverloo_flux_kg_s(9.5e-3, 2e-3, 1600.0, 0.6, 1.5) == pytest.approx(
        beverloo_by_hand(9.5e-3, 2e-3, 0.6, 1.5, 1600.0), rel=1e-12)
    n3 = 0.54 * 1500 * math.sqrt(G) * (0.91e-3) ** 2.5 * (6.4 / 0.91 - 1.3) ** 3
    assert physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3, exponent=3.0) == pytest.approx(n3, rel=1e-12)


def test_beverloo_is_zero_at_and_below_the_empty_annulus():
    assert physics.beverloo_flux_kg_s(1.3 * 0.91e-3, 0.91e-3) == 0.0
    assert physics.beverloo_flux_kg_s(1.0e-3, 0.91e-3) == 0.0
    assert physics.beverloo_flux_kg_s(1.3 * 0.91e-3 + 1e-4, 0.91e-3) > 0.0


# --- the bed-mass law ---------------------------------------------------------------------------

def test_bed_mass_law_gives_the_documented_4_6_percent_between_20_and_90_layers():
    """README: Φ ∝ 1 + 0.03 ln(layers/50), 4.6 % between 20 and 90 layers. By hand:
    (1 + 0.03 ln 1.8) / (1 + 0.03 ln 0.4) − 1 = 1.017634 / 0.972511 − 1 = 0.0464.
    With the coefficient a quarter off (0.0225 or 0.0375) it is 3.4 % or 5.8 %: outside ±0.3 %."""
    effect = physics.bed_mass_factor(90) / physics.bed_mass_factor(20) - 1
    assert effect == pytest.approx(0.0464, abs=0.003)
    assert physics.bed_mass_factor(50) == 1.0
    assert physics.bed_mass_factor(90) == pytest.approx(1 + 0.03 * math.log(1.8), rel=1e-12)


def test_the_simulated_world_applies_the_bed_mass_law():
    from labflux.flux_model import ContinuumFluxModel, FlowState

    model = ContinuumFluxModel()
    deep = model.mean_flux_kg_s(FlowState(6.4e-3, 0.91e-3, 1500.0, 0.0, 0.0, 90.0))
    shallow = model.mean_flux_kg_s(FlowState(6.4e-3, 0.91e-3, 1500.0, 0.0, 0.0, 20.0))
    assert deep / shallow - 1 == pytest.approx(0.0464, abs=0.003)


def test_layer_mass_by_hand():
    # ρ_B π R² d = 1500 · π · 0.076² · 0.91e-3 = 24.77 g
    assert physics.layer_mass_kg(0.91e-3) == pytest.approx(1500 * math.pi * 0.076**2 * 0.91e-3, rel=1e-12)
    assert physics.layer_mass_kg(0.91e-3) == pytest.approx(24.77e-3, abs=0.01e-3)


# --- fits on synthetic data made here -----------------------------------------------------------

def _row(i, setup, D, d, f_hz, gamma, flux, rel_sd=0.002, n=5):
    vib = gamma > 0
    omega = 2 * math.pi * f_hz
    row = dict(point=i, setup=setup, label=f"p{i}", hole_diameter_m=D, grain_diameter_m=d,
               bulk_density_kg_m3=1500.0, vibrated=vib, frequency_hz=f_hz, gamma=gamma,
               gamma_measured=gamma, amplitude_m=gamma * G / omega**2 if vib else 0.0,
               vmax_m_s=gamma * G / omega if vib else 0.0, flux_kg_s=flux, flux_std_kg_s=rel_sd * flux,
               flux_sem_kg_s=rel_sd * flux / math.sqrt(n), n_repeats=n, acquisition_s=120.0, transient_s=2.0)
    return {c: row.get(c, math.nan) for c in SUMMARY_COLUMNS}  # the optional columns empty


def _write_run(root, name, rows):
    store = RunStore(root / name)
    store.data_dir.mkdir(parents=True)
    store.write_manifest({"run_id": name, "status": "complete", "backend": "sim", "seed": 1,
                          "protocol": {"name": name, "transient_s": 2.0}, "protocol_path": f"{name}.toml"})
    store.write_summary(rows)
    return store.run_dir


def test_fits_recover_parameters_of_data_made_from_the_papers_formulas(tmp_path):
    """C = 0.60, k = 1.5 and α = 30 (0.91 mm) / 80 (2 mm), not the simulator's defaults; 0.2 %
    multiplicative noise from a fixed seed. Written with this file's formulas only."""
    rng = np.random.default_rng(11)
    c_true, k_true = 0.60, 1.5
    alpha_true = {0.91e-3: 30.0, 2e-3: 80.0}
    rows, i = [], 0
    holes = {0.91e-3: (4.0e-3, 5.0e-3, 6.4e-3, 8.0e-3, 10.0e-3), 2e-3: (9.5e-3, 12e-3, 15e-3)}
    for setup_d, d in enumerate(alpha_true):
        for D in holes[d]:
            phi0 = beverloo_by_hand(D, d, c_true, k_true)
            rows.append(_row(i, setup_d, D, d, 0.0, 0.0, phi0 * (1 + 0.002 * rng.standard_normal())))
            i += 1
        D = holes[d][2]
        phi0 = beverloo_by_hand(D, d, c_true, k_true)
        for gamma in (2.0, 4.0, 6.0):
            for v in (0.05, 0.1, 0.15, 0.2, 0.25, 0.3):
                f = gamma * G / (2 * math.pi * v)
                flux = phi0 * eqn5_by_hand(v, alpha_true[d], d) * (1 + 0.002 * rng.standard_normal())
                rows.append(_row(i, setup_d, D, d, f, gamma, flux))
                i += 1
    run = _write_run(tmp_path, "synthetic", rows)
    result = analyse(combined_points(load_runs([run])))
    assert result.beverloo.c.value == pytest.approx(c_true, rel=0.01)
    assert result.beverloo.k.value == pytest.approx(k_true, abs=0.03)
    alphas = {round(a.grain_diameter_m * 1e5): a.alpha for a in result.alpha}
    # within three standard errors, and those a few % (Eqn 5's exponent off by 1/6 moves α by ~17 %)
    for key, true in ((91, 30.0), (200, 80.0)):
        a = alphas[key]
        assert 0 < a.stderr < 0.03 * a.value
        assert abs(a.value - true) < 3 * a.stderr, (key, a.value, a.stderr)
    # α = slope × d[mm] through the two: (30/0.91 and 80/2 weighted), between 32.9 and 40
    assert 32.9 <= result.slope.slope_per_mm.value <= 40.0
    # the collapse: Φ/Φ0 is one curve of v_max for each grain size, not of A or Γ
    sc = result.collapse.scatter
    assert sc["vmax"].value < 0.01 and sc["amplitude"].value > 3 * sc["vmax"].value


def test_alpha_fit_ignores_points_outside_its_cuts(tmp_path):
    """Γ < 2 and v_max > 0.3 m/s points do not move α (cuts of the README's fig3 line)."""
    d, D, alpha = 0.91e-3, 6.4e-3, 25.0
    phi0 = beverloo_by_hand(D, d)
    rows = [_row(0, 0, D, d, 0.0, 0.0, phi0)]
    for gamma in (1.25, 2.0, 4.0):
        for v in (0.05, 0.1, 0.2, 0.3, 0.5):
            f = gamma * G / (2 * math.pi * v)
            ratio = eqn5_by_hand(v, alpha, d)
            if gamma < 2 or v > 0.3:
                ratio = 0.5 * ratio + 0.5  # far off the law: the cut must drop it
            rows.append(_row(len(rows), 0, D, d, f, gamma, phi0 * ratio))
    result = analyse(combined_points(load_runs([_write_run(tmp_path, "cuts", rows)])))
    (fit,) = result.alpha
    assert fit.n_points == 8  # Γ ∈ {2, 4} × v ∈ {0.05, 0.1, 0.2, 0.3}
    assert fit.alpha.value == pytest.approx(alpha, rel=1e-3)


# --- the laws' edges, types and parameters (what the mutation run found unguarded) ------------

SCALAR_LAWS = [
    (physics.angular_frequency_rad_s, (50.0,), 2 * math.pi * 50),
    (physics.amplitude_m, (50.0, 4.0), 4 * G / (2 * math.pi * 50) ** 2),
    (physics.peak_velocity_m_s, (50.0, 4.0), 4 * G / (2 * math.pi * 50)),
    (physics.gamma_from_amplitude, (50.0, 4e-4), 4e-4 * (2 * math.pi * 50) ** 2 / G),
    (physics.peak_velocity_from_amplitude, (50.0, 4e-4), 4e-4 * 2 * math.pi * 50),
    (physics.amplitude_from_vmax, (50.0, 0.1), 0.1 / (2 * math.pi * 50)),
    (physics.gamma_from_vmax, (50.0, 0.1), 0.1 * 2 * math.pi * 50 / G),
    (physics.frequency_from_vmax, (0.1, 4.0), 4 * G / (2 * math.pi * 0.1)),
    (physics.frequency_from_amplitude, (4e-4, 4.0), math.sqrt(4 * G / 4e-4) / (2 * math.pi)),
    (physics.frequency_from_amplitude_and_vmax, (4e-4, 0.1), 0.1 / 4e-4 / (2 * math.pi)),
    (physics.beverloo_flux_kg_s, (6.4e-3, 0.91e-3), beverloo_by_hand(6.4e-3, 0.91e-3)),
]


@pytest.mark.parametrize("law,args,by_hand", SCALAR_LAWS, ids=[f[0].__name__ for f in SCALAR_LAWS])
def test_each_law_by_hand_a_float_for_scalars_an_array_for_arrays(law, args, by_hand):
    got = law(*args)
    assert type(got) is float and got == pytest.approx(by_hand, rel=1e-12)
    arr = law(*(np.array([a, a]) for a in args))
    assert isinstance(arr, np.ndarray) and arr.shape == (2,) and arr == pytest.approx([by_hand] * 2, rel=1e-12)


def test_g_is_a_parameter_of_every_law_that_uses_it():
    g = 9.0
    f, gamma, d, alpha = 50.0, 4.0, 1e-3, 25.0
    w = 2 * math.pi * f
    assert physics.amplitude_m(f, gamma, g) == pytest.approx(gamma * g / w**2, rel=1e-12)
    assert physics.peak_velocity_m_s(f, gamma, g) == pytest.approx(gamma * g / w, rel=1e-12)
    assert physics.gamma_from_amplitude(f, 4e-4, g) == pytest.approx(4e-4 * w**2 / g, rel=1e-12)
    assert physics.gamma_from_vmax(f, 0.1, g) == pytest.approx(0.1 * w / g, rel=1e-12)
    assert physics.frequency_from_vmax(0.1, gamma, g) == pytest.approx(gamma * g / (2 * math.pi * 0.1), rel=1e-12)
    assert physics.frequency_from_amplitude(4e-4, gamma, g) == pytest.approx(math.sqrt(gamma * g / 4e-4) / (2 * math.pi))
    assert physics.dilation_flux_ratio(0.2, alpha, d, g) == pytest.approx((1 + 0.04 / (alpha * g * d)) ** -3, rel=1e-12)
    assert physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3, g_m_s2=g) == pytest.approx(
        0.54 * 1500 * math.sqrt(g) * (6.4e-3 - 1.3 * 0.91e-3) ** 2.5, rel=1e-12)
    assert physics.stream_impact_load_kg(5e-3, 0.1, g) == pytest.approx(5e-3 * math.sqrt(2 * g * 0.1) / g, rel=1e-12)


def test_stream_impact_load_by_hand():
    # 5 g/s falling 100 mm: Φ √(2 g h) / g = 5e-3 · 1.4007 / 9.81 = 0.714 g
    assert physics.stream_impact_load_kg(5e-3, 0.1) == pytest.approx(0.7139e-3, rel=1e-3)


def test_the_continuum_model_uses_its_parameters():
    d, v = 0.91e-3, 0.2
    f = 4.0 * G / (2 * math.pi * v)
    p = physics.ContinuumParameters(alpha_slope_per_mm=30.0)
    assert physics.continuum_flux_ratio(f, 4.0, d, p) == pytest.approx(eqn5_by_hand(v, 30.0 * 0.91, d), rel=1e-9)
    p = physics.ContinuumParameters(g_m_s2=9.0)
    f9 = 4.0 * 9.0 / (2 * math.pi * v)  # the same v_max under g = 9
    assert physics.continuum_flux_ratio(f9, 4.0, d, p) == pytest.approx(
        (1 + v**2 / (23.4 * 0.91 * 9.0 * d)) ** -3, rel=1e-9)
    # take-off below the reference Γ: at Γ = 2.5 nothing with the default 2, something with 3
    f25 = 2.5 * G / (2 * math.pi * v)
    assert physics.continuum_flux_ratio(f25, 2.5, d) == pytest.approx(eqn5_by_hand(v, 23.4 * 0.91, d), rel=1e-9)
    assert physics.continuum_flux_ratio(f25, 2.5, d, physics.ContinuumParameters(takeoff_reference_gamma=3.0)) > \
        eqn5_by_hand(v, 23.4 * 0.91, d) + 0.01


def test_no_vibration_means_no_dilation_whichever_of_f_and_gamma_is_zero():
    assert physics.continuum_flux_ratio(50.0, 0.0, 0.91e-3) == 1.0
    assert physics.continuum_flux_ratio(0.0, 4.0, 0.91e-3) == 1.0


def test_takeoff_weight_by_the_rest_fractions():
    """w = (rest(Γ) − rest(2)) / (1 − rest(2)): 0 at and above Γ = 2, (0.43 − 0.26)/0.74 at 1.5."""
    r2 = physics.bed_rest_fraction(2.0)
    assert physics.takeoff_weight(2.5) == 0.0 and physics.takeoff_weight(2.0) == 0.0
    assert physics.takeoff_weight(1.5) == pytest.approx((physics.bed_rest_fraction(1.5) - r2) / (1 - r2), rel=1e-12)
    assert physics.takeoff_weight(1.5) == pytest.approx(0.23, abs=0.02)
    assert physics.takeoff_weight(1.0) == 1.0


def test_bed_mass_factor_counts_at_least_one_layer():
    assert physics.bed_mass_factor(1.0) == pytest.approx(1 + 0.03 * math.log(1 / 50), rel=1e-12)
    assert physics.bed_mass_factor(0.2) == physics.bed_mass_factor(1.0)


def test_a_slow_large_drive_dilates_to_the_saturated_flux():
    # f = 0.5 Hz at Γ = 4: v_max = 12.5 m/s, far past the knee: Φ/Φ0 at the saturation floor
    assert physics.continuum_flux_ratio(0.5, 4.0, 0.91e-3) == pytest.approx(1.55**-3, rel=1e-3)
