"""The user guide's fit table (docs/user-guide.md, "Analysis"), through the commands a user types: `labflux run` on the shipped
figure protocols (simulated rig, defaults, the protocols' own seeds), then `labflux analyze`.

Each number is checked against the README's value with the README's own ± (where it gives
one), and against the paper's value with the paper's error bar. About 20 s in all.
"""

import json
from pathlib import Path

import pytest

from conftest import run_labflux

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    root = tmp_path_factory.mktemp("readme_fits")
    cache: dict[str, dict] = {}

    def fits(name: str) -> dict:
        if name not in cache:
            out = root / name
            res = run_labflux("run", name, "--out", out, "--quiet", timeout=120)
            assert res.returncode == 0, res.stderr
            (run,) = [p for p in out.iterdir() if p.is_dir()]
            res = run_labflux("analyze", run, "--out", root / f"{name}-analysis", "--no-mt-figures", timeout=120)
            assert res.returncode == 0, res.stderr
            cache[name] = json.loads((root / f"{name}-analysis" / "fits.json").read_text())
        return cache[name]

    return fits


def _within(estimate: dict, value: float, plus_minus: float) -> None:
    assert abs(estimate["value"] - value) <= plus_minus, (estimate, value, plus_minus)


def test_fig1_beverloo_fit(analysed):
    """README: C = 0.546 ± 0.005, k = 1.32 ± 0.01 (paper 0.54 ± 0.03, 1.3 ± 0.2)."""
    doc = analysed("fig1_hole_diameter")
    _within(doc["C"], 0.546, 0.005)
    _within(doc["k"], 1.32, 0.01)
    _within(doc["C"], 0.54, 0.03)
    _within(doc["k"], 1.3, 0.2)
    assert 0.5 * 0.005 < doc["C"]["stderr"] < 2 * 0.005
    assert doc["beverloo"]["n_holes"] == 7


def test_fig3_alpha_and_collapse(analysed):
    """README: α = 21.27 ± 0.27 (Γ ≥ 2, v_max ≤ 0.3 m/s, 29 points), paper 21.3; collapse
    scatter of Φ/Φ0 (Γ ≥ 2): v_max 0.013, A 0.071, Γ 0.266: v_max collapses."""
    doc = analysed("fig3_frequency_sweep")
    (alpha,) = doc["alpha"]
    assert alpha["grain_diameter_m"] == pytest.approx(0.91e-3)
    assert alpha["n_points"] == 29 and alpha["gamma_min"] == 2.0 and alpha["vmax_max_m_s"] == 0.3
    _within(alpha, 21.27, 0.27)
    assert abs(alpha["value"] - 21.3) <= 3 * alpha["stderr"]  # the paper's α for 0.91 mm
    scatter = doc["collapse"]
    for name, readme in (("vmax", 0.013), ("amplitude", 0.071), ("gamma", 0.266)):
        _within(scatter[name], readme, max(scatter[name]["stderr"], 0.0005))
    assert scatter["vmax"]["value"] < scatter["amplitude"]["value"] / 3 < scatter["gamma"]["value"] / 9


def test_fig4_alpha_slope(analysed):
    """README: α/d = 22.6 ± 0.6 per mm (α = 20.8, 47.5, 62.9 for 0.91, 2, 3 mm), paper 23.4 ± 1.0."""
    doc = analysed("fig4_grain_size")
    slope = doc["alpha_slope_per_mm"]
    _within(slope, 22.6, 0.6)
    assert abs(slope["value"] - 23.4) <= 1.0 + slope["stderr"]
    alphas = {round(a["grain_diameter_m"] * 1e5): a["value"] for a in doc["alpha"]}
    assert alphas == {91: pytest.approx(20.8, abs=0.05), 200: pytest.approx(47.5, abs=0.05),
                      300: pytest.approx(62.9, abs=0.05)}


def test_the_user_guides_fit_table_is_what_the_fits_give(analysed):
    """The table in docs/user-guide.md is docs/generate.py's rendering of these very fits."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    generate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generate)
    fits = {name: analysed(name) for name in ("fig1_hole_diameter", "fig3_frequency_sweep", "fig4_grain_size")}
    stale = generate.stale_blocks(names={"fits"}, fits=fits)
    assert stale == [], f"stale: {stale}; rewrite with: python docs/generate.py --all"
