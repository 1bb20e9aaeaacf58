"""Issue 21 §2: repeats of a point on either side of a hardware resume that do not agree (60 %
of the grains missing the collector after it) redo the point whole, also when the redo is
itself interrupted. (Beside ``test_resume_world.py``, which holds the world check.)"""

import json

import pytest

from labflux.cli import main
from labflux.sim.emulated_rig import EmulatedRig
from resume_helpers import QUICKSTART, TIME_SCALE, events_of, interrupted_run


def _wide_model_band(rig_file):
    """The model band wide enough for Φ at 0.4 × the model's: on hardware a repeat outside it asks
    the operator and stops the run when it stays outside (issue 30), before the two sides of the
    resume could be compared, which is what these tests are about."""
    rig_file.write_text(rig_file.read_text() + "\n[quality]\nmodel_factor = 5\n")


@pytest.mark.timeout(240)
def test_a_point_whose_repeats_after_a_resume_do_not_match_is_redone_whole(tmp_path, monkeypatch):
    emu = EmulatedRig(time_scale=TIME_SCALE, seed=4)
    try:
        rig_file, run_dir = interrupted_run(tmp_path, emu, monkeypatch)  # point 2: repeat 0 done, 1 and 2 to do
        emu.start_fault("collector-miss")  # after the resume, 60 % of the grains miss the collector
        _wide_model_band(rig_file)
        assert main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--resume", str(run_dir),
                     "--quiet"]) == 0
    finally:
        emu.close()
    events = events_of(run_dir)
    redone = [e for e in events if e["event"] == "point_redone"]
    assert [(e["point"], e["repeats"]) for e in redone] == [(2, [0])]
    assert "after resume 1" in redone[0]["reason"]
    assert [(e["point"], e["repeat"]) for e in events if e["event"] == "repeat_redone"] == [(2, 0)]
    assert (run_dir / "data" / "p002_r00.superseded1.parquet").exists()  # the earlier repeat is kept, set aside
    assert (run_dir / "data" / "p002_r00.parquet").exists()
    import pandas as pd

    summary = pd.read_csv(run_dir / "summary.csv")
    row = summary[summary["point"] == 2].iloc[0]
    assert row["n_repeats"] == 3 and "after resume" not in str(row["quality_notes"])  # one rig state now


@pytest.mark.timeout(300)
def test_a_run_stopped_while_a_point_is_redone_whole_finishes_the_redo_when_resumed(tmp_path, monkeypatch):
    from labflux.store.writer import RunStore

    emu = EmulatedRig(time_scale=TIME_SCALE, seed=4)
    try:
        rig_file, run_dir = interrupted_run(tmp_path, emu, monkeypatch)
        emu.start_fault("collector-miss")
        _wide_model_band(rig_file)
        real_journal = RunStore.journal

        def stop_at_the_redo(self, event, sync=False, **fields):
            if event == "repeat_redone":
                raise KeyboardInterrupt  # Ctrl-C as the redone repeat is journaled
            return real_journal(self, event, sync, **fields)

        monkeypatch.setattr(RunStore, "journal", stop_at_the_redo)
        argv = ["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--resume", str(run_dir), "--quiet"]
        assert main(argv) == 130
        monkeypatch.setattr(RunStore, "journal", real_journal)
        with emu.lock:  # the hole flowed while nobody ran the rig: the operator tops the vessel up
            emu.world.fill_to_layers(90)
        assert main(argv) == 0
    finally:
        emu.close()
    events = events_of(run_dir)
    assert [e["point"] for e in events if e["event"] == "point_redone"] == [2]
    assert [(e["point"], e["repeat"]) for e in events if e["event"] == "repeat_redone"] == [(2, 0)]
    assert json.loads((run_dir / "manifest.json").read_text())["status"] == "complete"
    assert (run_dir / "data" / "p002_r00.parquet").exists()
