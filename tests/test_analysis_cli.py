"""``labflux analyze`` end to end on small synthetic run folders: what it writes, what it
refuses, and the headline ``labflux run`` prints."""

import json
import struct

import pytest

from analysis_synth import beverloo_points, frequency_sweep_points, write_run
from labflux import physics
from labflux.analysis.headline import headline_text, safe_headline_text
from labflux.analysis.runs import load_run
from labflux.cli import main
from labflux.store import read_mt

PARAMS = physics.ContinuumParameters(beverloo_c=0.58, beverloo_k=1.5, alpha_slope_per_mm=26.0)
FIGURES = (
    "fig1_phi0_vs_hole_diameter.png",
    "fig2_ratio_vs_amplitude.png",
    "fig3_flux_vs_A_vmax_gamma.png",
    "fig4_ratio_vs_vmax.png",
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    bev = write_run(base, "fig1-run", beverloo_points(holes_mm=(4, 5, 6.4, 8)), PARAMS, repeats=3, seed=1,
                    protocol_name="fig1_hole_diameter")
    sweep = write_run(base, "fig3-run", frequency_sweep_points(gammas=(1.5, 2.0, 4.0), vmax_m_s=(0.05, 0.1, 0.2, 0.3, 0.5)),
                      PARAMS, repeats=3, seed=77, protocol_name="fig3_frequency_sweep")
    return bev, sweep


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def analysed(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("analysis")
    assert main(["analyze", str(runs[0]), str(runs[1]), "--out", str(out)]) == 0
    return out


def test_analyze_writes_every_figure(analysed, runs):
    for name in FIGURES:
        w, h = _png_size(analysed / name)
        assert w > 300 and h > 200 and (analysed / name).stat().st_size > 10_000
    for run in runs:
        n = len(load_run(run).summary)
        pngs = sorted((analysed / "mt" / run.name).glob("p*.png"))
        assert [p.name for p in pngs] == [f"p{i:03d}.png" for i in range(n)]
        assert all(p.stat().st_size > 5_000 for p in pngs)


def test_fits_json_names_every_fit(analysed):
    doc = json.loads((analysed / "fits.json").read_text())
    for name in ("C", "k", "alpha_slope_per_mm"):
        if name == "alpha_slope_per_mm":
            assert name not in doc  # one grain size: no slope, and it says why
            assert "2 or more grain sizes" in doc["refused"][name]
            continue
        assert set(doc[name]) == {"value", "stderr"} and doc[name]["stderr"] > 0
    assert doc["C"]["value"] == pytest.approx(0.58, rel=0.08)
    (alpha,) = doc["alpha"]
    assert {"grain_diameter_m", "value", "stderr"} <= set(alpha)
    assert alpha["grain_diameter_m"] == pytest.approx(0.91e-3)
    assert alpha["value"] == pytest.approx(26.0 * 0.91, rel=0.06)
    assert set(doc["collapse"]) >= {"vmax", "amplitude", "gamma"}
    assert doc["collapse"]["vmax"]["value"] < doc["collapse"]["amplitude"]["value"]
    assert doc["phi0_source"] == ["unvibrated"]
    assert [r["run_id"] for r in doc["runs"]] == ["fig1-run", "fig3-run"]


def test_report_ties_runs_fits_and_figures(analysed):
    text = (analysed / "report.md").read_text()
    assert "fig3_frequency_sweep" in text and "fig1_hole_diameter" in text
    assert "| sim |" in text and "| 77 |" in text  # backend and seed of the runs
    for name in FIGURES:
        assert f"]({name})" in text
    assert "](mt/fig3-run/p000.png)" in text
    assert "Beverloo C" in text and "α, d = 0.91 mm" in text
    points = (analysed / "points.csv").read_text().splitlines()
    assert len(points) == 1 + 4 + 16


def test_analyze_defaults_to_analysis_in_the_first_run(runs, tmp_path):
    run = write_run(tmp_path, "bev-only", beverloo_points(), PARAMS, repeats=3)
    assert main(["analyze", str(run), "--no-mt-figures"]) == 0
    assert (run / "analysis" / "fits.json").is_file()
    assert (run / "analysis" / FIGURES[0]).stat().st_size > 10_000
    assert not (run / "analysis" / "mt").exists()


def test_analyze_refuses_what_the_data_cannot_support(tmp_path, capsys):
    run = write_run(tmp_path, "two-holes", beverloo_points(holes_mm=(5, 8)), repeats=3)
    assert main(["analyze", str(run), "--no-mt-figures"]) == 0  # it wrote what the runs support
    err = capsys.readouterr().err
    assert "Beverloo fit refused" in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("labflux: no fit these runs support")
    doc = json.loads((run / "analysis" / "fits.json").read_text())
    assert "C" not in doc and "k" not in doc and "beverloo" in doc["refused"]


def test_analyze_cuts_are_options(runs, tmp_path, capsys):
    out = tmp_path / "nocut"
    assert main(["analyze", str(runs[0]), str(runs[1]), "--out", str(out), "--gamma-min", "none", "--vmax-max", "none",
                 "--no-mt-figures"]) == 0
    doc = json.loads((out / "fits.json").read_text())
    assert doc["cuts"] == {"gamma_min": None, "vmax_max_m_s": None}
    assert doc["alpha"][0]["n_points"] == 15
    assert main(["analyze", str(runs[1]), "--vmax-max", "-1"]) == 2
    assert "--vmax-max" in capsys.readouterr().err


def test_analyze_rejects_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert main(["analyze", str(tmp_path)]) == 2
    assert "no manifest.json" in capsys.readouterr().err


def test_headline_for_each_kind_of_run(runs, tmp_path):
    bev, sweep = runs
    text = headline_text(bev)
    assert text.startswith("Beverloo: C = 0.5") and "k = " in text
    text = headline_text(sweep)
    assert "α = " in text and "d = 0.91 mm" in text and "Beverloo" not in text
    nothing = write_run(tmp_path, "two-holes", beverloo_points(holes_mm=(5, 8)), repeats=3)
    assert headline_text(nothing) is None
    assert safe_headline_text(tmp_path / "no-such-run") is None


def test_mt_csv_carries_the_same_data_and_metadata(runs):
    bev = runs[0]
    pq_df, pq_meta = read_mt(bev / "data" / "p001_r00.parquet")
    csv_df, csv_meta = read_mt(bev / "data" / "p001_r00.csv")
    assert pq_meta == csv_meta and pq_meta["point"] == 1
    assert list(csv_df.columns) == ["t_s", "mass_kg", "stable", "gamma_a", "gamma_b"]
    assert csv_df["mass_kg"].to_numpy() == pytest.approx(pq_df["mass_kg"].to_numpy())


def test_csv_only_run_folders_are_read(tmp_path):
    run = write_run(tmp_path, "csv-only", beverloo_points(holes_mm=(4, 5, 6.4)), PARAMS, repeats=3)
    (run / "summary.parquet").unlink()
    for p in (run / "data").glob("*.parquet"):
        p.unlink()
    out = tmp_path / "a"
    assert main(["analyze", str(run), "--out", str(out)]) == 0
    doc = json.loads((out / "fits.json").read_text())
    # the same fit as from the Parquet files: C and k of the data's law, within its error
    c, k = doc["C"], doc["k"]
    assert 0 < c["stderr"] < 0.05 and abs(c["value"] - PARAMS.beverloo_c) < 4 * c["stderr"]
    assert abs(k["value"] - PARAMS.beverloo_k) < 4 * k["stderr"]
    assert (out / "mt" / "csv-only" / "p002.png").stat().st_size > 5_000
