"""A hardware run over an emulated rig stopped at the refill after point 2's first repeat, for the
resume tests (``test_resume_world.py``, ``test_resume_redo.py``: two files, so that two test workers
run them)."""

import json
from pathlib import Path

from labflux.backends.operators import EmulatorOperator
from labflux.cli import main
from labflux.running.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "protocols" / "quickstart.toml")
#: x 25, not more: at x 50 the balance reader's stamps on a busy machine moved the fitted flux
#: 4-7 % from the mass gained and the quality gates stopped runs these tests expect complete
TIME_SCALE = 25.0


def interrupted_run(tmp_path, emu, monkeypatch):
    """A hardware run stopped by Ctrl-C at the refill that follows point 2's first repeat (its
    other two to do, the refill done first on the resume: the bed drained while nobody ran the rig).

    Not simply the first refill: the emulated world runs on while the host works between repeats,
    so on a busy machine more grains fall than the plan foresaw and the run adds a refill before
    point 2 (the bed's check, as it should); a stop there came before point 2 had a repeat, and the
    redo these tests resume into had nothing to redo."""
    rig_file = emu.write_rig(tmp_path / "rig.toml")
    acquire, perform = Runner._acquire_step, EmulatorOperator.perform
    acquired = set()

    def acquire_and_note(self, i, step):
        acquire(self, i, step)
        acquired.add((step.point, step.repeat))

    def stop_at_the_refill_after_point_2s_first_repeat(self, step):
        if step.kind == "refill" and (2, 0) in acquired:
            raise KeyboardInterrupt
        return perform(self, step)

    monkeypatch.setattr(Runner, "_acquire_step", acquire_and_note)
    monkeypatch.setattr(EmulatorOperator, "perform", stop_at_the_refill_after_point_2s_first_repeat)
    rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(tmp_path / "hw"),
               "--acquisition-s", "60", "--repeats", "3", "--quiet"])
    assert rc == 130, f"the run was not stopped at a refill after point 2's first repeat (exit {rc})"
    monkeypatch.setattr(Runner, "_acquire_step", acquire)
    monkeypatch.setattr(EmulatorOperator, "perform", perform)
    run_dir = next((tmp_path / "hw").iterdir())
    return rig_file, run_dir


def events_of(run_dir):
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
