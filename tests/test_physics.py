import math

import pytest

from labflux import physics


def test_beverloo_matches_design_number():
    # DESIGN.md: d = 0.91 mm, D = 6.4 mm gives Φ0 ≈ 4.99 g/s
    assert physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3) == pytest.approx(4.99e-3, rel=2e-3)


def test_beverloo_zero_below_annulus():
    assert physics.beverloo_flux_kg_s(1.0e-3, 0.91e-3) == 0.0


@pytest.mark.parametrize("gamma,expected", [(1.25, 0.58), (1.5, 0.43), (1.75, 0.34), (2.0, 0.26), (2.5, 0.14), (3.0, 0.05), (3.4, 0.0)])
def test_bed_rest_fraction_matches_reference(gamma, expected):
    assert physics.bed_rest_fraction(gamma) == pytest.approx(expected, abs=0.01)


def test_continuum_is_the_paper_law_below_0p3_m_s():
    d = 0.91e-3
    alpha = physics.alpha_for_grain(d)
    assert alpha == pytest.approx(21.3, abs=0.05)
    for v in (0.05, 0.1, 0.2, 0.25):
        f = physics.frequency_from_vmax(v, 4.0)
        assert physics.continuum_flux_ratio(f, 4.0, d) == pytest.approx(physics.dilation_flux_ratio(v, alpha, d), rel=1e-9)
    f = physics.frequency_from_vmax(0.3, 4.0)
    assert physics.continuum_flux_ratio(f, 4.0, d) == pytest.approx(physics.dilation_flux_ratio(0.3, alpha, d), rel=0.015)


def test_saturation_flattens_below_half():
    d = 0.91e-3
    ratios = [physics.continuum_flux_ratio(physics.frequency_from_vmax(v, 4.0), 4.0, d) for v in (0.4, 0.6, 0.8)]
    assert max(ratios) < 0.5
    assert max(ratios) / min(ratios) < 1.05  # near-constant over a factor two in v_max


def test_no_dilation_at_or_below_gamma_one_and_takeoff_raises_flux():
    d = 0.91e-3
    assert physics.continuum_flux_ratio(10.0, 1.0, d) == 1.0
    v = 0.2
    low = physics.continuum_flux_ratio(physics.frequency_from_vmax(v, 1.25), 1.25, d)
    high = physics.continuum_flux_ratio(physics.frequency_from_vmax(v, 4.0), 4.0, d)
    assert low > high * 1.2  # Γ < 2 points leave the v_max collapse, upwards


def test_bed_mass_dependence_under_ten_percent():
    effect = physics.bed_mass_factor(90) / physics.bed_mass_factor(20) - 1
    assert effect < 0.10  # the paper's bound
    assert effect == pytest.approx(0.046, abs=0.003)  # README's 4.6 %: 0 or a quarter off fails
    assert physics.bed_mass_factor(50) == 1.0


def test_kinematics_round_trip():
    f, g = 37.0, 4.0
    a = physics.amplitude_m(f, g)
    assert physics.gamma_from_amplitude(f, a) == pytest.approx(g)
    assert physics.peak_velocity_m_s(f, g) == pytest.approx(a * 2 * math.pi * f)
    assert physics.frequency_from_vmax(physics.peak_velocity_m_s(f, g), g) == pytest.approx(f)
    assert physics.frequency_from_amplitude(a, g) == pytest.approx(f)


def test_layer_and_grain_mass_match_design():
    assert physics.layer_mass_kg(0.91e-3) == pytest.approx(24.8e-3, rel=0.01)
    assert physics.grain_mass_kg(0.91e-3) == pytest.approx(0.986e-6, rel=0.01)
