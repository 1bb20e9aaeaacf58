"""Each point's uncertainty budget (labflux.analysis.budget): the components a reviewer reads,
combined as the GUM has it, with the sensitivities of the model the fits use, in the summary a
run writes and in the report `labflux analyze` writes."""

import math
import pathlib
import shutil

import numpy as np
import pytest

from labflux import physics
from labflux.analysis.budget import BUDGET_COMPONENTS, point_budget
from labflux.cli import main
from labflux.flux_model import ContinuumFluxModel, FlowState, log_sensitivities
from labflux.rigspec import UncertaintySpec
from labflux.store import read_summary
from labflux.store.contract import BUDGET_COLUMNS

D_M, d_M = 6.4e-3, 0.91e-3


def _state(frequency_hz=0.0, gamma=0.0):
    return FlowState(D_M, d_M, physics.BULK_DENSITY_KG_M3, frequency_hz, gamma, 50.0)


def _point(**kw):
    point = {
        "flux_kg_s": 4.2e-3,
        "flux_std_kg_s": 5e-5,
        "n_repeats": 5,
        "hole_diameter_m": D_M,
        "grain_diameter_m": d_M,
        "bulk_density_kg_m3": physics.BULK_DENSITY_KG_M3,
        "vibrated": True,
        "frequency_hz": 60.0,
        "gamma": 4.0,
    }
    return {**point, **kw}


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    assert main(["run", "quickstart", "--out", str(out), "--quiet"]) == 0
    (run_dir,) = out.iterdir()
    return run_dir


def test_the_hole_and_grain_sensitivities_of_an_unvibrated_point_are_beverloos():
    # ∂ln Φ0/∂D = 5/2 / (D − k d), ∂ln Φ0/∂d = −5/2 k / (D − k d) (reference/traceability.md)
    s = log_sensitivities(ContinuumFluxModel(), _state())
    by_hand_d, by_hand_grain = physics.beverloo_log_sensitivities(D_M, d_M)
    assert by_hand_d == pytest.approx(2.5 / (D_M - 1.3 * d_M))
    assert s.per_hole_diameter_m == pytest.approx(by_hand_d, rel=1e-6)
    assert s.per_grain_diameter_m == pytest.approx(by_hand_grain, rel=1e-6)
    assert s.per_gamma == 0.0  # not vibrated: Γ's calibration does not enter


def test_the_gamma_sensitivity_is_the_dilation_laws_derivative():
    # eq. 5 below the saturation knee and at Γ ≥ 2 (no take-off share): Φ/Φ0 = (1 + s)^-3 with
    # s = v_max²/(α g d) ∝ Γ², so ∂ln Φ/∂Γ = −6 s / (Γ (1 + s))
    f_hz, gamma = 60.0, 4.0
    s = float(physics.gap_ratio(physics.peak_velocity_m_s(f_hz, gamma), physics.alpha_for_grain(d_M), d_M))
    assert s < physics.PLATEAU_GAP_RATIO
    by_hand = -6.0 * s / (gamma * (1.0 + s))
    assert log_sensitivities(ContinuumFluxModel(), _state(f_hz, gamma)).per_gamma == pytest.approx(by_hand, rel=1e-6)


def test_the_gamma_sensitivity_below_take_off_follows_the_model_through_its_bed_rest_share():
    # Γ = 1.5: the take-off correction (not eq. 5 alone) is what Φ does; a coarser independent
    # difference of the model agrees with the budget's
    model = ContinuumFluxModel()
    h = 1e-3
    up, down = (model.mean_flux_kg_s(_state(30.0, 1.5 + x)) for x in (h, -h))
    coarse = (math.log(up) - math.log(down)) / (2 * h)
    assert log_sensitivities(model, _state(30.0, 1.5)).per_gamma == pytest.approx(coarse, rel=1e-3)


def test_the_combined_uncertainty_is_the_root_sum_square_of_the_components():
    b = point_budget(_point(), UncertaintySpec())
    parts = [getattr(b, name) for name in BUDGET_COMPONENTS]
    assert all(math.isfinite(u) and u > 0 for u in parts)
    assert b.flux_u_kg_s == pytest.approx(math.sqrt(sum(u * u for u in parts)), rel=1e-12)
    assert b.flux_expanded_u_kg_s == pytest.approx(2.0 * b.flux_u_kg_s)
    assert b.u_repeats_kg_s == pytest.approx(5e-5 / math.sqrt(5))  # Type A: the standard deviation of the mean


def test_each_component_follows_its_rig_file_input():
    base = point_budget(_point(), UncertaintySpec())
    doubled = point_budget(
        _point(),
        UncertaintySpec(
            balance_scale_relative_u=2e-4,
            gamma_relative_u=0.02,
            hole_diameter_tolerance_mm=0.2,
            grain_diameter_relative_tolerance=0.1,
            coverage_factor=3,
        ),
    )
    for name in ("u_balance_kg_s", "u_gamma_kg_s", "u_hole_kg_s", "u_grain_kg_s"):
        assert getattr(doubled, name) == pytest.approx(2 * getattr(base, name)), name
    assert doubled.u_repeats_kg_s == base.u_repeats_kg_s
    assert doubled.flux_expanded_u_kg_s == pytest.approx(3 * doubled.flux_u_kg_s)
    exact = point_budget(
        _point(),
        UncertaintySpec(
            balance_scale_relative_u=0,
            gamma_relative_u=0,
            hole_diameter_tolerance_mm=0,
            grain_diameter_relative_tolerance=0,
        ),
    )
    assert exact.flux_u_kg_s == pytest.approx(exact.u_repeats_kg_s)


def test_a_point_of_one_repeat_takes_its_fits_own_error_and_a_point_without_any_states_none():
    one = point_budget(_point(n_repeats=1, flux_std_kg_s=math.nan, flux_weighted_stderr_kg_s=3e-5), UncertaintySpec())
    assert one.u_repeats_kg_s == pytest.approx(3e-5)
    unknown = point_budget(_point(n_repeats=1, flux_std_kg_s=math.nan), UncertaintySpec())
    assert math.isnan(unknown.flux_u_kg_s)  # never a combined uncertainty that leaves a component out


def test_the_quickstarts_points_carry_a_budget(quickstart):
    summary = read_summary(quickstart)
    assert set(BUDGET_COLUMNS) <= set(summary.columns)
    parts = summary[list(BUDGET_COMPONENTS)].to_numpy(float)
    assert np.all(np.isfinite(parts))
    np.testing.assert_allclose(summary["flux_u_kg_s"], np.sqrt((parts**2).sum(axis=1)), rtol=1e-12)
    vib = summary["vibrated"].to_numpy(bool)
    assert np.all(summary.loc[~vib, "u_gamma_kg_s"] == 0)
    # Γ = 4 at 20 Hz (v_max 0.31 m/s) dilates the bed: Γ's calibration matters there, not at 400 Hz
    by_f = dict(zip(summary.loc[vib, "frequency_hz"], summary.loc[vib, "u_gamma_kg_s"] / summary.loc[vib, "flux_kg_s"]))
    assert by_f[20.0] > 0.005 > 0.0005 > by_f[400.0]
    assert np.all(summary["flux_u_kg_s"] > summary["flux_sem_kg_s"])


def test_the_report_states_the_budget_and_its_formulas(quickstart, tmp_path):
    assert main(["analyze", str(quickstart), "--out", str(tmp_path / "an"), "--no-mt-figures"]) == 0
    report = (tmp_path / "an" / "report.md").read_text()
    section = report.split("## Uncertainty budget", 1)[1].split("## Method", 1)[0]
    assert "u_c = √(Σ u_i²)" in section and "a_D/√3" in section and "∂Φ/∂Γ" in section
    for label in BUDGET_COMPONENTS.values():
        assert label in section
    rows = [line for line in section.splitlines() if line.startswith(f"| `{quickstart.name}` | ")]
    assert len(rows) == 1 + 4  # the run's inputs, then its four points


def test_a_rig_files_uncertainty_is_used_and_a_bad_one_refused_in_one_line(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text("[uncertainty]\nhole_diameter_tolerance_mm = 0.0\n")
    out = tmp_path / "runs"
    assert main(["run", "quickstart", "--rig", str(rig), "--out", str(out), "--quiet", "--repeats", "2"]) == 0
    (run_dir,) = out.iterdir()
    assert np.all(read_summary(run_dir)["u_hole_kg_s"] == 0)
    rig.write_text("[uncertainty]\ngamma_relative_u = -0.01\n")
    capsys.readouterr()
    assert main(["run", "quickstart", "--rig", str(rig), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gamma_relative_u" in err and "rig.toml" in err
    assert len(list(out.iterdir())) == 1  # nothing run


def test_a_summary_from_before_the_budget_gets_one_when_analysed(quickstart, tmp_path):
    # a run folder as the code before the budget wrote it: the old-run fixture's summary has none
    from labflux.analysis.runs import load_run

    old = tmp_path / "old"
    shutil.copytree(pathlib.Path(__file__).parent / "fixtures" / "old_run", old)
    (run_dir,) = old.iterdir()
    assert not set(BUDGET_COLUMNS) & set(read_summary(run_dir).columns)
    run = load_run(run_dir)
    measured = run.summary["n_repeats"] > 0  # its third point was never acquired: no budget to state
    assert np.all(np.isfinite(run.summary.loc[measured, "flux_u_kg_s"]))
    assert not np.isfinite(run.summary.loc[~measured, "flux_u_kg_s"]).any()
    assert measured.sum() == 2
    assert any("predates the uncertainty budget" in note for note in run.notes)


def test_certificates_in_force_take_the_place_of_the_defaults():
    # the manifest's calibrations block (labflux.calibration.CertificateInForce.to_manifest)
    from labflux.analysis.budget import uncertainty_spec_of_manifest

    manifest = {
        "rig": {"config": {"uncertainty": {"hole_diameter_tolerance_mm": 0.02}}},
        "calibrations": {
            "certificates": [
                {"role": "balance", "relative_standard_uncertainty": 2e-5},
                {"role": "accelerometer_a", "relative_standard_uncertainty": 0.004},
                {"role": "accelerometer_b", "relative_standard_uncertainty": 0.006},
            ]
        },
    }
    spec = uncertainty_spec_of_manifest(manifest)
    assert spec.balance_scale_relative_u == 2e-5
    assert spec.gamma_relative_u == pytest.approx(0.005)
    assert spec.hole_diameter_tolerance_mm == 0.02  # the rig file's, recorded with the run
    assert uncertainty_spec_of_manifest({}) == UncertaintySpec()  # a run from before: the defaults
