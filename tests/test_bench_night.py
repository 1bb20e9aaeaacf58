"""``labflux bench night`` on a short protocol: faults drawn from the seed at their rig times,
the campaign completes unattended over the emulators, no finished repeat lost or duplicated,
and the figures it prints (each fault and what recovery did, the agreement with the
reference) are there. The fig3 night itself is the bench (docs/hardware.md)."""

import re

import pytest

from labflux.bench.faults import PROTOCOL as FAULTS_PROTOCOL
from labflux.bench.night import DRAWN_S, EXCLUDED, SENSOR_S, draw_faults
from labflux.cli import main
from labflux.sim.rig_faults import KINDS

PROTOCOL = FAULTS_PROTOCOL.replace("repeats = 2", "repeats = 3")  # two points x three repeats x 10 s


def test_the_draw_is_reproducible_about_the_rate_asked_and_only_recoverable_kinds():
    a = draw_faults(37_000.0, 1.0, DRAWN_S, seed=5)
    assert a == draw_faults(37_000.0, 1.0, DRAWN_S, seed=5) != draw_faults(37_000.0, 1.0, DRAWN_S, seed=6)
    assert len(a) == 10 and all(0 < f.at_s < 37_000.0 for f in a)
    assert [f.at_s for f in a] == sorted(f.at_s for f in a)
    slot_s = 37_000.0 / 10
    assert all(k * slot_s < f.at_s < (k + 1) * slot_s for k, f in enumerate(a))  # one a lab hour, none bunched
    assert {f.kind for f in a} <= set(DRAWN_S)
    assert draw_faults(37_000.0, 0.0, DRAWN_S, seed=5) == []
    # every kind is either drawn or excluded with its reason
    assert set(DRAWN_S) | set(SENSOR_S) | set(EXCLUDED) == set(KINDS)


@pytest.mark.timeout(120)
def test_a_short_night_completes_unattended_with_nothing_lost(tmp_path, capsys):
    proto = tmp_path / "p.toml"
    proto.write_text(PROTOCOL)
    rc = main(["bench", "night", "--protocol", str(proto), "--faults-per-hour", "120", "--seed", "4",
               "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert "outcome: complete (exit 0)" in out and "the emulated generator's output off" in out
    assert re.search(r"repeats: 6 finished of 6 planned, \d+ attempts abandoned .*lost 0, duplicated 0", out)
    rows = [line for line in out.splitlines() if re.match(r"\s+\d+ [a-z-]+\s+\d+\.\d", line)]
    injected = [r for r in rows if "not reached" not in r]
    assert len(rows) == 3 and injected  # 120 a lab hour over the plan's 87 s of lab time
    for row in rows:  # each fault says what recovery did
        assert re.search(r"abandoned \(\w+\), (redo|point \d+ skipped)|no repeat abandoned|not reached", row), row
    agreement = re.search(r"agreement: (\d+) of (\d+) points within 3 σ", out)
    assert agreement and int(agreement[2]) == 2
    assert rc == (0 if agreement[1] == agreement[2] else 1)
    assert "not drawn: generator-drop" in out and "not drawn: sensor-dead" in out
    assert "finished repeats with no flow (a vessel run dry): 0" in out


def test_bad_figures_are_one_user_error(capsys):
    assert main(["bench", "night", "--time-scale", "0"]) == 2
    assert main(["bench", "night", "--faults-per-hour", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--time-scale must be in [1, 1000]" in err and "--faults-per-hour must be in [0, 120]" in err
    assert "Traceback" not in err


def test_bench_faults_compares_fluxes_at_one_depth_with_the_error_a_mean_of_repeats_has():
    import pandas as pd

    from labflux import physics
    from labflux.bench.faults import fluxes_agree

    def table(flux_kg_s, layers, stderr_kg_s=2e-5):
        return pd.DataFrame({"flux_kg_s": [flux_kg_s], "flux_weighted_stderr_kg_s": [stderr_kg_s],
                             "bed_layers_mean": [layers], "n_repeats": [2]})

    clean = table(4.70e-3, 83.0)
    # a recovery drained the bed: Φ lower by the bed-mass law alone agrees
    shallower = 4.70e-3 * physics.bed_mass_factor(60.0) / physics.bed_mass_factor(83.0)
    assert fluxes_agree(table(shallower, 60.0), clean)
    # 1.5 % a repeat over √2 and the stated errors: 2 % is inside 3 σ, 6 % is not
    assert fluxes_agree(table(4.70e-3 * 1.02, 83.0), clean)
    assert not fluxes_agree(table(4.70e-3 * 1.06, 83.0), clean)
    # a run that summarized fewer points does not agree on the ones it lacks
    assert not fluxes_agree(table(4.70e-3, 83.0).iloc[:0], clean)
