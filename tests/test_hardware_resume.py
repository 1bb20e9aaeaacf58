"""Item 6 of issue 10: an interrupted hardware run prints a resume command that works as
printed; the resumed run's manifest drops the old reason; a rig file of the other backend is
named in one line; ``labflux emulate``'s hint is a short run."""

import json
import shlex
from pathlib import Path

import pytest

from labflux.backends.operators import EmulatorOperator
from labflux.cli import main
from labflux.sim.emulated_rig import EmulatedRig

ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "protocols" / "quickstart.toml")


@pytest.fixture
def emulated():
    emu = EmulatedRig(time_scale=50.0, seed=4)
    yield emu
    emu.close()


@pytest.mark.timeout(90)
def test_interrupted_hardware_run_resumes_with_the_printed_command(tmp_path, emulated, capsys, monkeypatch):
    rig_file = emulated.write_rig(tmp_path / "rig.toml")
    real_perform = EmulatorOperator.perform

    def ctrl_c(self, step):
        raise KeyboardInterrupt

    monkeypatch.setattr(EmulatorOperator, "perform", ctrl_c)
    rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(tmp_path / "hw"),
               "--acquisition-s", "4", "--repeats", "1", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 130
    hint = err.split("Resume with:")[1].strip().splitlines()[0]
    argv = shlex.split(hint)
    assert argv[:2] == ["labflux", "run"]
    assert "--backend hardware" in hint and f"--rig {rig_file}" in hint
    run_dir = Path(argv[argv.index("--resume") + 1])
    assert json.loads((run_dir / "manifest.json").read_text())["reason"] == "interrupted by the user"

    monkeypatch.setattr(EmulatorOperator, "perform", real_perform)
    assert main(argv[1:] + ["--quiet"]) == 0, capsys.readouterr().err
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    assert "reason" not in manifest and "shaker_state" not in manifest
    events = [json.loads(line)["event"] for line in (run_dir / "journal.jsonl").read_text().splitlines()]
    assert "interrupted" in events and events[-1] == "finished"  # the history stays in the journal


@pytest.mark.timeout(60)
def test_a_rig_file_of_the_other_backend_is_named_in_one_line(tmp_path, emulated, capsys):
    rig_file = emulated.write_rig(tmp_path / "rig.toml")
    rc = main(["run", QUICKSTART, "--rig", str(rig_file), "--dry-run"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "is a hardware rig file" in err[0] and "--backend hardware" in err[0]
    sim_rig = tmp_path / "sim.toml"
    sim_rig.write_text('flux_model = "continuum"\n[sim_balance]\nnoise_g = 0.01\n')
    rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(sim_rig), "--dry-run"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "is a sim rig file" in err[0] and "--backend sim" in err[0]
