"""A hardware run over an emulated rig stopped at its first refill, for the resume tests
(``test_resume_world.py``, ``test_resume_redo.py``: two files, so that two test workers run them)."""

import json
from pathlib import Path

from labflux.backends.operators import EmulatorOperator
from labflux.cli import main

ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "protocols" / "quickstart.toml")
#: x 25, not more: at x 50 the balance reader's stamps on a busy machine moved the fitted flux
#: 4-7 % from the mass gained and the quality gates stopped runs these tests expect complete
TIME_SCALE = 25.0


def interrupted_run(tmp_path, emu, monkeypatch):
    """A hardware run stopped by Ctrl-C at its first refill (two repeats done)."""
    rig_file = emu.write_rig(tmp_path / "rig.toml")
    real = EmulatorOperator.perform

    def stop_at_the_refill(self, step):
        if step.kind == "refill":
            raise KeyboardInterrupt
        return real(self, step)

    monkeypatch.setattr(EmulatorOperator, "perform", stop_at_the_refill)
    rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(tmp_path / "hw"),
               "--acquisition-s", "60", "--repeats", "3", "--quiet"])
    assert rc == 130
    monkeypatch.setattr(EmulatorOperator, "perform", real)
    run_dir = next((tmp_path / "hw").iterdir())
    return rig_file, run_dir


def events_of(run_dir):
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
