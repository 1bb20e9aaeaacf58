"""A hardware run over an emulated rig stopped once point 2's first repeat is done, for the resume
tests (``test_resume_world.py``, ``test_resume_redo.py``: two files, so that two test workers run them)."""

import json
from pathlib import Path

from labflux.cli import main
from labflux.running.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "protocols" / "quickstart.toml")
#: x 25, not more: at x 50 the balance reader's stamps on a busy machine moved the fitted flux
#: 4-7 % from the mass gained and the quality gates stopped runs these tests expect complete
TIME_SCALE = 25.0


def interrupted_run(tmp_path, emu, monkeypatch):
    """A hardware run stopped by Ctrl-C as point 2's second repeat begins: its first done, two to do.

    Stopped at a step, not at the first operator step: the emulated world runs on while the host
    works between repeats, so on a busy machine more grains fall than the plan foresaw and the run
    adds a refill before point 2 (the bed's check, as it should); a stop at the first refill then
    came before point 2 had a repeat, and the redo these tests resume into had nothing to redo."""
    rig_file = emu.write_rig(tmp_path / "rig.toml")
    real = Runner._acquire_step

    def stop_at_point_2s_second_repeat(self, i, step):
        if (step.point, step.repeat) == (2, 1):
            raise KeyboardInterrupt
        return real(self, i, step)

    monkeypatch.setattr(Runner, "_acquire_step", stop_at_point_2s_second_repeat)
    rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(tmp_path / "hw"),
               "--acquisition-s", "60", "--repeats", "3", "--quiet"])
    assert rc == 130
    monkeypatch.setattr(Runner, "_acquire_step", real)
    run_dir = next((tmp_path / "hw").iterdir())
    return rig_file, run_dir


def events_of(run_dir):
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
