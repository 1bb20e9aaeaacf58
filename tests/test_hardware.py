"""The hardware backend: rig files, building a Rig of real drivers, and a whole protocol run
over the emulated instruments compared with the simulated backend."""

import json
import math
from pathlib import Path

import pandas as pd
import pytest

from conftest import record_fsyncs
from labflux.backends.hardware import build_hardware_rig, load_hardware_config
from labflux.cli import main
from labflux.errors import UserError
from labflux.sim.emulated_rig import EmulatedRig

ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "protocols" / "quickstart.toml")
#: loop updates a settle makes before its rig-time timeout may fail it: at × 25 on a busy machine
#: the 20 rig s of a timeout were a few updates (progress, not seconds, is what the test waits for)
SETTLE_UPDATES = 40


@pytest.fixture
def emulated():
    emu = EmulatedRig(time_scale=25.0, seed=4)  # 250 balance lines a second: stamps hold on a busy machine
    yield emu
    emu.close()


@pytest.fixture
def emulated_at_10():
    """The emulators at × 10: the comparison of Φ with the simulated backend is the one test here
    whose numbers a machine too busy for × 25 bends (a fresh-clone suite: 60 Hz −9 %, once; the
    slower pace leaves the emulators the CPU they need, as docs/hardware.md's time-scale table says)."""
    emu = EmulatedRig(time_scale=10.0, seed=4)
    yield emu
    emu.close()


@pytest.mark.timeout(60)  # a hang guard: a busy machine runs a settle over the emulators slowly
def test_rig_file_errors_name_the_file_and_the_field(tmp_path, emulated):
    good = emulated.rig_toml()
    cfg = load_hardware_config(emulated.write_rig(tmp_path / "rig.toml"))
    assert cfg.balance.port == emulated.urls["balance"] and len(cfg.sensors) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text(good.replace("sensitivity_mv_per_g = 100.0", "sensitivity_mv_per_g = -5", 1))
    with pytest.raises(UserError, match=r"bad\.toml: sensors\[0\]\.sensitivity_mv_per_g"):
        load_hardware_config(bad)
    bad.write_text(good.replace("[digitizer]", "[digitiser]"))
    with pytest.raises(UserError, match=r"bad\.toml: .*digiti"):
        load_hardware_config(bad)
    bad.write_text(good.replace("xonxoff = true", 'xonxoff = "maybe"'))
    with pytest.raises(UserError, match=r"bad\.toml: balance\.xonxoff"):
        load_hardware_config(bad)
    with pytest.raises(UserError, match="no such rig file"):
        load_hardware_config(tmp_path / "missing.toml")


@pytest.mark.timeout(60)  # a hang guard: a busy machine runs a settle over the emulators slowly
def test_build_refuses_a_port_with_the_wrong_instrument(tmp_path, emulated):
    text = emulated.rig_toml().replace(emulated.urls["balance"], emulated.urls["generator"])
    path = tmp_path / "rig.toml"
    path.write_text(text.replace("timeout_s = 1.0", "timeout_s = 0.3"))
    with pytest.raises(UserError, match=r"\[balance\] port = 'socket://127\.0\.0\.1:\d+'"):
        build_hardware_rig(path)
    path.write_text(emulated.rig_toml().replace(emulated.urls["digitizer"], "socket://127.0.0.1:9"))
    with pytest.raises(UserError, match=r"\[digitizer\]"):
        build_hardware_rig(path)


@pytest.mark.timeout(60)  # a hang guard: a busy machine runs a settle over the emulators slowly
def test_built_rig_drives_holds_and_stops_through_the_emulators(tmp_path, emulated):
    from labflux.hal import SettleCriteria

    rig = build_hardware_rig(emulated.write_rig(tmp_path / "rig.toml"))
    try:
        assert rig.backend == "hardware"
        assert rig.description["instruments"]["balance"]["serial_number"] == emulated.balance.serial_number
        rig.shaker.drive(30.0, 3.0)
        report = rig.shaker.wait_settled(SettleCriteria(0.1, 0.5, 20.0, min_updates=SETTLE_UPDATES))
        assert report.settled
        assert emulated.generator.state.output and not emulated.generator.state.range_auto
        assert emulated.world.gamma_at(emulated.clock.now()) == pytest.approx(3.0, rel=0.01)
        r = rig.accelerometers.read()
        assert r.frequency_hz == 30.0 and r.gamma_mean == pytest.approx(3.0, rel=0.01)
        rig.close()
        assert not emulated.generator.state.output
        assert emulated.generator.hazards == []
        log = emulated.generator.log
        assert "*RST" not in log
        writes = [i for i, c in enumerate(log) if not c.endswith("?")]
        assert all(log[i + 1] == "SYST:ERR?" for i in writes if i + 1 < len(log))
    finally:
        rig.close()


@pytest.mark.timeout(60)  # a hang guard: a busy machine runs a settle over the emulators slowly
def test_silent_digitizer_during_hold_switches_the_output_off(tmp_path, emulated):
    from labflux.errors import ShakerFault
    from labflux.hal import SettleCriteria

    text = emulated.rig_toml().replace("timeout_s = 2.0", "timeout_s = 0.3")
    (tmp_path / "rig.toml").write_text(text)
    rig = build_hardware_rig(tmp_path / "rig.toml")
    try:
        rig.shaker.drive(50.0, 2.0)
        rig.shaker.wait_settled(SettleCriteria(0.1, 0.2, 20.0, min_updates=SETTLE_UPDATES))
        emulated.digitizer.faults.silent = True
        with pytest.raises(ShakerFault, match="LinkTimeout"):
            rig.accelerometers.read()
        assert not emulated.generator.state.output
    finally:
        rig.close()


@pytest.mark.timeout(60)  # a hang guard: a busy machine runs a settle over the emulators slowly
def test_sensor_going_dead_during_hold_aborts_with_output_off(tmp_path, emulated):
    from labflux.errors import ShakerFault
    from labflux.hal import SettleCriteria

    rig = build_hardware_rig(emulated.write_rig(tmp_path / "rig.toml"))
    try:
        rig.shaker.drive(80.0, 3.0)
        rig.shaker.wait_settled(SettleCriteria(0.1, 0.2, 20.0, min_updates=SETTLE_UPDATES))
        r = rig.accelerometers.read()
        diag = rig.shaker.state.diagnostics
        assert diag["a"]["distortion"] == pytest.approx(0.01, abs=3e-3)  # the plant's 1 % 2f
        assert diag["a"]["peak_g"] == pytest.approx(r.gamma_a * 1.01, rel=0.02)
        emulated.digitizer.dead[1] = True  # sensor b's cable pulled
        with pytest.raises(ShakerFault, match="silent sensor"):
            for _ in range(3):
                rig.accelerometers.read()
        assert not emulated.generator.state.output
        assert emulated.world.gamma_at(emulated.clock.now()) == 0.0
    finally:
        rig.close()


def _summary(out: Path) -> pd.DataFrame:
    runs = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(runs) == 1
    return pd.read_csv(runs[0] / "summary.csv"), runs[0]




@pytest.mark.timeout(120)
def test_quickstart_over_the_emulators_agrees_with_the_simulated_backend(tmp_path, emulated_at_10, capsys, monkeypatch):
    emulated = emulated_at_10
    rig_file = emulated.write_rig(tmp_path / "rig.toml")
    hw_out, sim_out = tmp_path / "hw", tmp_path / "sim"
    common = ["--acquisition-s", "10", "--repeats", "2", "--quiet"]
    synced = record_fsyncs(monkeypatch)
    assert main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(hw_out), *common]) == 0
    # README: hardware runs fsync both m(t) files of every repeat before renaming them into place
    data = [p for p in synced if "/data/" in p]
    for n in range(3 * 2):
        stem = f"p{n // 2:03d}_r{n % 2:02d}"
        assert any(p.endswith(f"{stem}.csv.part") for p in data), (stem, data)
        assert any(p.endswith(f"{stem}.parquet.tmp") for p in data), (stem, data)
    synced.clear()
    assert main(["run", QUICKSTART, "--out", str(sim_out), *common]) == 0
    assert not [p for p in synced if "/data/" in p]  # the simulated rig does not wait for the disk
    hw, hw_dir = _summary(hw_out)
    sim, _ = _summary(sim_out)
    manifest = json.loads((hw_dir / "manifest.json").read_text())
    assert manifest["backend"] == "hardware" and manifest["status"] == "complete"
    assert len(hw) == len(sim) == 4 and (hw["n_repeats"] == 2).all()  # three drives and Φ0
    # the emulated instruments drove the world: the operator filled the vessel, the shaker is off
    assert emulated.operator.steps and not emulated.generator.state.output
    # Within the error bars: the difference of the two means of 2 repeats has the standard
    # deviation σ_repeat · √(1/2 + 1/2) = σ_repeat, pooled over the three points and both
    # backends (2 repeats alone give a poor std); the simulated rig's 1.5 % scatter bounds it.
    rel_var_hw = float(((hw["flux_std_kg_s"] / hw["flux_kg_s"]) ** 2).mean())
    rel_var_sim = float(((sim["flux_std_kg_s"] / sim["flux_kg_s"]) ** 2).mean())
    for (_, h), (_, s) in zip(hw.iterrows(), sim.iterrows()):
        assert h["frequency_hz"] == s["frequency_hz"]
        sigma_diff = s["flux_kg_s"] * math.sqrt((rel_var_hw + rel_var_sim) / 2)
        sigma_diff = min(sigma_diff, s["flux_kg_s"] * 0.015 * 2)  # a pooled std far above 1.5 % is no bar
        assert abs(h["flux_kg_s"] - s["flux_kg_s"]) <= 3 * sigma_diff, (h["frequency_hz"], h["flux_kg_s"],
                                                                         s["flux_kg_s"], sigma_diff)
    # and the physics is there, not a constant: vibration at 20 Hz cuts the flux by > 2×
    assert hw["flux_kg_s"].iloc[0] < 0.5 * hw["flux_kg_s"].iloc[2]


@pytest.mark.timeout(120)
def test_balance_that_stops_streaming_mid_run_fails_the_run_with_the_shaker_off(tmp_path, emulated, capsys):
    rig_file = emulated.write_rig(tmp_path / "rig.toml")
    emulated.balance.stream_stop_after = 30  # 3 s into the first acquisition
    rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(tmp_path / "hw"),
               "--acquisition-s", "10", "--repeats", "1", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "stopped streaming" in err and "Traceback" not in err
    assert not emulated.generator.state.output  # ramped down and off
    run = next((tmp_path / "hw").iterdir())
    assert json.loads((run / "manifest.json").read_text())["status"] == "failed"
