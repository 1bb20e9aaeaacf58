"""One name, one number (issue 31): every output of one run (summary.csv, analysis/points.csv,
report.md, fits.json, the web's JSON, ``labflux watch``'s frame and text, the run's table of
points) gives one value under one column or label name; the measured Φ and the depth-corrected
Φ are two names; a figure's title and its lines are one number; a run of a single setup gets a
right Fig. 4 legend, a whole Fig. 1 error bar and a report that says what it could not fit."""

import io
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from rich.console import Console

from labflux.analysis import figures
from labflux.analysis.columns import DEPTH_CORRECTED, MEASURED, POINTS_COLUMN_DEFS, columns_markdown
from labflux.analysis.report import write_analysis
from labflux.analysis.runs import load_run
from labflux.cli.run import print_points
from labflux.running.prepare import prepare_run
from labflux.running.session import execute_run
from labflux.store.contract import SUMMARY_COLUMN_DEFS
from labflux.watch import read_frame
from labflux.watch.render import point_lines
from labflux.web.catalog import RunRef
from labflux.web.views import detail_json

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    """The quick start on the simulated rig, short, and its analysis (figures captured as drawn)."""
    out = tmp_path_factory.mktemp("runs")
    done = execute_run(prepare_run("quickstart", overrides={"acquisition_s": 30, "repeats": 3}), out=out)
    drawn = {}
    real_save = figures._save

    def keep(fig, path, dpi=figures.DPI):
        drawn[path.name] = fig
        return real_save(fig, path, dpi)

    mp = pytest.MonkeyPatch()
    mp.setattr(figures, "_save", keep)
    try:
        analysis = write_analysis([done.run_dir])
    finally:
        mp.undo()
    return done.run_dir, analysis, drawn


def _close(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str) or a is None or b is None:
        return (a if a == a else None) == (b if b == b else None)  # NaN and None are both "none"
    a, b = float(a), float(b)
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-15)


def _table(text: str, header_start: str) -> tuple[list[str], list[list[str]]]:
    """A markdown table of report.md by the start of its header line: (header cells, rows)."""
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header_start))
    cells = [c.strip() for c in lines[i].strip("|").split("|")]
    rows = []
    for line in lines[i + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return cells, rows


def _number(cell: str) -> float:
    return float(cell.split("±")[0])


def test_no_two_outputs_give_different_values_under_one_name(quickstart):
    run_dir, analysis, _ = quickstart
    summary = pd.read_csv(run_dir / "summary.csv")
    points = pd.read_csv(analysis.points_path)
    # the CSVs: every column both have holds the same values, point by point
    shared = [c for c in summary.columns if c in points.columns]
    assert {"flux_kg_s", "flux_std_kg_s", "flux_sem_kg_s", "n_repeats", "vmax_m_s"} <= set(shared)
    for col in shared:
        for a, b in zip(summary[col], points[col]):
            assert _close(a, b), (col, a, b)
    assert (points[DEPTH_CORRECTED.value] != points[MEASURED.value]).any()  # two quantities, two names
    # the web's JSON and watch's frame: each key a summary column, the same value
    ref = RunRef(run_dir.name, run_dir, run_dir.parent)
    frame = read_frame(run_dir)
    web = detail_json(ref, frame, allow_operator=False)
    by_point = summary.set_index("point")
    for p, shown in zip(frame.points, web["points"]):
        for key, value in shown.items():
            if key in by_point.columns:
                assert _close(value, by_point.loc[shown["point"], key]), ("web", key)
                assert _close(getattr(p, key), by_point.loc[p.point, key]), ("watch", key)
    # words on screen: watch's table and the run's table say "measured" and show the summary's Φ
    lines = point_lines(frame.points, 10)
    assert "Φ meas." in lines[0] and "measured" in lines[0]
    for line, (_, row) in zip(lines[1:], summary.iterrows()):
        assert f"{row['flux_kg_s'] * 1e3:8.3f}" in line
    buf = io.StringIO()
    print_points(summary.to_dict("records"), Console(file=buf, width=200))
    assert "Φ measured (g/s)" in buf.getvalue()
    for _, row in summary.iterrows():
        assert f"{row['flux_kg_s'] * 1e3:.3f}" in buf.getvalue()
    # report.md: the measured and the depth-corrected Φ in columns of their own, each as in points.csv
    report = analysis.report_path.read_text()
    cells, rows = _table(report, "| run | point |")
    measured = cells.index("Φ measured ± std [g/s]")
    corrected = cells.index("Φ depth-corrected ± std [g/s]")
    for row, (_, pt) in zip(rows, points.iterrows()):
        assert _number(row[measured]) == pytest.approx(pt["flux_kg_s"] * 1e3, rel=1e-3)
        assert _number(row[corrected]) == pytest.approx(pt[DEPTH_CORRECTED.value] * 1e3, rel=1e-3)
    cells, rows = _table(report, "| run | D [mm] |")
    (phi0_row,) = rows
    phi0 = points.loc[points["vibrated"], DEPTH_CORRECTED.phi0].iloc[0]
    assert "depth-corrected" in cells[3] and _number(phi0_row[3]) == pytest.approx(phi0 * 1e3, rel=1e-3)
    doc = analysis.analysis.fits_json()
    assert doc["phi0"][0]["value_kg_s"] == pytest.approx(phi0) and doc["phi0"][0]["flux"] == "depth-corrected"
    assert json.loads(analysis.fits_path.read_text())["points_schema"] == 2


def test_the_mt_figures_title_and_its_mean_line_are_one_number_the_measured_phi(quickstart):
    run_dir, analysis, drawn = quickstart
    summary = load_run(run_dir).summary
    for _, row in summary.iterrows():
        fig = drawn[f"p{int(row['point']):03d}.png"]
        title = fig._suptitle.get_text()
        said = float(re.search(r"Φ(?: measured)? = ([0-9.]+) g/s", title).group(1))
        (mean,) = [line for ax in fig.axes for line in ax.get_lines() if line.get_label() == "mean"]
        drawn_g_s = float(np.asarray(mean.get_ydata())[0])
        assert said == pytest.approx(drawn_g_s, abs=0.5e-3 * 10 ** math.floor(math.log10(drawn_g_s))), title
        assert "Φ measured = " in title  # and says which Φ it is
        assert drawn_g_s == pytest.approx(row["flux_kg_s"] * 1e3, rel=1e-9)  # the summary's Φ, as measured


def test_a_single_setups_fig4_legend_names_only_the_kinds_of_point_drawn(quickstart):
    _, analysis, drawn = quickstart
    assert not analysis.analysis.alpha  # a single setup of 3 points: no α (two are within the cuts)
    fig = drawn["fig4_ratio_vs_vmax.png"]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert not any("in the fit" in x for x in labels), labels
    points = analysis.analysis.points
    vib = points[points["vibrated"]]
    beyond = int((vib["vmax_m_s"] > analysis.analysis.vmax_max).sum())
    assert any("outside the v_max cut" in x for x in labels) == (beyond > 0)
    assert any("not fitted" in x for x in labels)


def test_a_single_setups_fig1_shows_each_error_bar_whole(quickstart):
    _, analysis, drawn = quickstart
    fig = drawn["fig1_phi0_vs_hole_diameter.png"]
    (ax,) = fig.axes
    lo, hi = ax.get_ylim()
    (bars,) = ax.containers  # the unvibrated points' error bars, as drawn
    ends = np.concatenate([seg[:, 1] for seg in bars.lines[2][0].get_segments()])
    assert ends.size == 2 * len(analysis.analysis.points.query("not vibrated"))
    margin = 0.05 * (hi - lo)  # the caps inside the frame, not on it
    assert lo + margin <= float(ends.min()) and float(ends.max()) <= hi - margin, (lo, hi, ends)


def test_a_single_setups_report_says_no_fit_instead_of_an_empty_table(quickstart):
    _, analysis, _ = quickstart
    report = analysis.report_path.read_text()
    fits = report.split("## Fits", 1)[1].split("\n## ", 1)[0]
    lines = fits.splitlines()
    for k, line in enumerate(lines):
        if line.startswith("| quantity |"):
            assert lines[k + 2].startswith("|"), "a fits table with no row"
    assert "No fit" in fits and "Not fitted" in fits


def test_the_data_contract_in_the_docs_lists_every_column_with_its_unit_as_the_code_declares(quickstart):
    run_dir, analysis, _ = quickstart
    doc = (ROOT / "docs" / "data.md").read_text()
    assert columns_markdown(SUMMARY_COLUMN_DEFS) in doc
    assert columns_markdown(POINTS_COLUMN_DEFS) in doc
    listed = {name for name, _, _ in SUMMARY_COLUMN_DEFS} | {name for name, _, _ in POINTS_COLUMN_DEFS}
    assert set(pd.read_csv(run_dir / "summary.csv").columns) <= listed
    assert set(pd.read_csv(analysis.points_path).columns) <= listed
