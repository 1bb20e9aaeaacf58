"""The fourteen planted bugs of the third pass that survived the test files of their modules
(issue 35), each with a test that fails on the planted form and passes on the right one. Each
test's docstring says which form it guards; docs/testing.md ("Planted bugs, third pass") lists
them with the file and function each was planted in.

1. the bed-budget gate one-sided (a bed that holds more than the estimate passes);
2. the no-flow gate letting a NaN flux through;
3. the readers' digest cache keyed on path and size only;
4. a symbolic link in place of a run's file returned early as intact;
5. the journal's append following a symbolic link planted at its name;
6. the world check comparing identities only for roles present at both times;
7. ``labflux stop`` saying "off" when the holder said off OR the manifest says off;
8. the stop's asker taking any answer file as the answer to its request;
9. a run that is not running and recorded no shaker state reported off;
10. the web's path-escape check by string prefix (``runs-other`` inside ``runs``);
11. the lab time of a journal counting a step journaled twice twice;
12. every planned settle given the new set-point's ramp, also a repeat at the same set-point;
13. the generator emulator coupling channel 1 to the shaker whatever ``drive_channel`` says;
14. the Γ loop's cached envelope limit keyed on the envelope only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

import labflux
from labflux.errors import DataError
from labflux.protocol import labtime
from labflux.rigspec import QualitySpec
from labflux.safety import stop_request
from labflux.safety.stop_run import stop_run
from labflux.store import RunStore, read_journal
from labflux.store.records import steps_done
from loop_fakes import FAST, make_loop

pytestmark = pytest.mark.timeout(120)  # a hang guard only: no test waits on a wall-clock deadline


# -- shared fixtures ------------------------------------------------------------------------------


@pytest.fixture
def run_copy(finished_run, tmp_path) -> Path:
    """A copy of conftest's finished quick start (1 repeat × 10 s a point), to damage."""
    return Path(shutil.copytree(finished_run, tmp_path / finished_run.name, symlinks=True))


@pytest.fixture
def running_manifest(tmp_path, monkeypatch):
    """A run folder whose manifest says it is running in this process (``pid``, ``host``), and
    its store, to answer a stop as the run would; the stop's files in a folder of the test's own."""
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    store = RunStore.create(
        tmp_path / "runs",
        "demo",
        {
            "protocol": {"name": "demo"},
            "backend": "sim",
            "status": "running",
            "pid": os.getpid(),
            "host": socket.gethostname(),
        },
    )
    yield store
    store.close()


def _mt(flux_kg_s=5e-3, duration_s=30.0, rate_hz=10.0, readability_kg=1e-5, seed=0):
    """An m(t) as a balance reads it: grains falling at ``flux_kg_s``, reading noise, rounded."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration_s, 1 / rate_hz)
    m = np.cumsum(rng.poisson(flux_kg_s / rate_hz / 1e-6, t.size)) * 1e-6 + rng.normal(0, 5e-6, t.size)
    return t, np.round(m / readability_kg) * readability_kg


def _findings(t, m, fit=None, **kw):
    from labflux.analysis.flux import fit_flux
    from labflux.analysis.quality import repeat_findings

    fit = fit if fit is not None else fit_flux(t, m, 2.0, grain_kg=1e-6)
    return repeat_findings(
        t, m, fit, predicted_flux_kg_s=5e-3, transient_s=2.0, readability_kg=1e-5, spec=QualitySpec(), **kw
    )


# -- 1. the bed-budget gate, both ways --------------------------------------------------------------


def test_a_vessel_holding_more_than_the_budget_says_is_a_hard_failure_too():
    """Guards ``abs(off_layers) > budget_layers`` in ``analysis.quality.repeat_findings``: the
    planted ``off_layers > budget_layers`` stops a run whose grains went elsewhere, but keeps as
    good a repeat whose vessel holds 4 layers more than the fill less the grains collected (grains
    poured in unrecorded, a wrong fill, a collector that missed grains): the plan's bed is wrong."""
    t, m = _mt()
    found = _findings(t, m, bed_estimate_kg=1.0, bed_known_kg=1.0 + 4 * 0.025, layer_kg=0.025)
    assert [(f.gate, f.hard) for f in found] == [("budget", True)]
    assert "-4.0 layers" in found[0].text and "the vessel holds 1100 g" in found[0].text
    assert _findings(t, m, bed_estimate_kg=1.0, bed_known_kg=1.0 + 2 * 0.025, layer_kg=0.025) == []


# -- 2. the no-flow gate and a NaN flux ---------------------------------------------------------------


def test_a_repeat_whose_flux_is_nan_is_no_flow_never_kept_as_good():
    """Guards ``not math.isfinite(flux) or flux <= floor`` in ``repeat_findings``: every
    comparison with NaN is false, so the planted ``flux <= floor`` finds nothing, the mass-gain
    and model gates skip a NaN too, and a repeat with no flux at all would count as "ok"."""
    t, m = _mt()
    from labflux.analysis.flux import fit_flux

    nan_fit = dataclasses.replace(fit_flux(t, m, 2.0, grain_kg=1e-6), flux_kg_s=math.nan)
    found = _findings(t, m, fit=nan_fit, bed_estimate_kg=1.27, layer_kg=0.025)
    assert [(f.gate, f.hard) for f in found] == [("flow", True)]
    assert "no flow" in found[0].text and "nan g/s where the model expects 5 g/s" in found[0].text


# -- 3. the readers' digest cache --------------------------------------------------------------------


def test_a_file_rewritten_in_place_at_the_same_size_is_refused_by_a_reader_that_read_it_before(run_copy):
    """Guards the key ``(path, inode, size, mtime)`` of ``integrity._seen`` (``damage``): keyed on
    path and size only, a reader that checked a file once (``labflux watch`` every second, a
    notebook's ``open_run``) trusts its old digest for a file rewritten in place to the same size,
    and reads the new bytes as the run's data."""
    path = run_copy / "data" / "p000_r00.parquet"
    assert labflux.open_run(run_copy).mt(0, 0)["mass_kg"].size  # read, checked, its digest cached
    before = path.stat()
    data = bytearray(path.read_bytes())
    data[200:264] = b"\x7f" * 64  # as doubles 1.4e306, a value no balance reads
    with open(path, "r+b") as fh:  # in place: the same inode, the same size
        fh.write(bytes(data))
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns + 1_000_000_000))  # rewritten a second later
    after = path.stat()
    assert (after.st_ino, after.st_size) == (before.st_ino, before.st_size)
    with pytest.raises(
        DataError, match=r"data/p000_r00\.parquet \(damaged: its SHA-256 is not the one the run recorded\)"
    ):
        labflux.open_run(run_copy)
    with pytest.raises(DataError, match=r"p000_r00\.parquet: damaged"):
        labflux.Run(run_copy).mt(0, 0)


# -- 4. a symbolic link in place of a run's file -------------------------------------------------------


def test_a_symbolic_link_to_an_identical_copy_is_not_the_runs_file(run_copy, tmp_path):
    """Guards ``if path.is_symlink(): return "a symbolic link ..."`` in ``integrity.damage``: a
    link returned early as intact (no digest taken) lets ``labflux verify`` say intact and the
    readers read through it to any file elsewhere; even one with the same bytes today is not
    the file the run wrote (it can change under the run's name)."""
    path = run_copy / "data" / "p000_r00.csv"
    outside = tmp_path / "elsewhere.csv"
    shutil.copyfile(path, outside)
    path.unlink()
    path.symlink_to(outside)
    report = labflux.verify(run_copy)
    assert not report.intact
    assert dict(report.problems)["data/p000_r00.csv"] == f"a symbolic link (to {outside}), not the file the run wrote"
    with pytest.raises(DataError, match=r"data/p000_r00\.csv \(a symbolic link"):
        labflux.open_run(run_copy)


# -- 5. the journal's append and a planted link ---------------------------------------------------------


def test_the_journal_is_never_appended_through_a_symbolic_link_planted_at_its_name(tmp_path):
    """Guards ``O_NOFOLLOW`` in ``safefile.open_append`` (the run's journal, the campaign's, the
    web's action log): without it a link planted at ``journal.jsonl`` before the store's first
    line sends the run's records into whatever file it points to (and the run's own journal stays
    empty). The append is refused, a storage fault naming the journal, and the target untouched."""
    from labflux.errors import StorageFault

    store = RunStore.create(tmp_path / "runs", "demo", {"protocol": {"name": "demo"}})
    store.close()  # the journal is opened again at its next line
    outside = tmp_path / "outside.txt"
    outside.write_text("not the run's\n")
    store.journal_path.unlink()
    store.journal_path.symlink_to(outside)
    with pytest.raises(StorageFault, match=r"cannot write the journal .*journal\.jsonl"):
        store.journal("log", message="a line")
    store.close()
    assert outside.read_text() == "not the run's\n"
    from labflux.safefile import open_append

    with pytest.raises(OSError):
        open_append(store.journal_path)
    assert outside.read_text() == "not the run's\n"


# -- 6. the world check: an instrument gone or added -------------------------------------------------------


def test_the_world_check_names_an_instrument_gone_or_added_since_the_start():
    """Guards ``set(recorded) | set(found)`` in ``world_check.identity_differences``: comparing
    only the roles present at both times (``&``), a resume on a rig whose digitizer is gone and
    a second balance added says nothing changed, and the operator is asked to confirm a rig "as
    the run left it"."""
    from labflux.running.world_check import identity_differences

    was = {"balance": {"model": "MS6002S", "serial_number": "B1"}, "digitizer": {"model": "DSOX3024T"}}
    now = {"balance": {"model": "MS6002S", "serial_number": "B1"}, "balance_2": {"model": "XS204"}}
    assert identity_differences(was, now) == [
        "balance_2 model: None at the start, 'XS204' now",
        "digitizer model: 'DSOX3024T' at the start, None now",
    ]
    assert identity_differences(was, {}) == [
        "balance model: 'MS6002S' at the start, None now",
        "balance serial_number: 'B1' at the start, None now",
        "digitizer model: 'DSOX3024T' at the start, None now",
    ]


# -- 7-9. labflux stop: off only as confirmed ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("holder", "recorded", "state"),
    [("off", "unknown", "unknown"), ("unknown", "off", "unknown"), ("off", "off", "off")],
)
def test_labflux_stop_says_off_only_when_the_holder_and_its_record_both_say_off(
    running_manifest, holder, recorded, state
):
    """Guards ``outcome.state == "off" and shaker_state == "off"`` in ``stop_run._ask_the_run``:
    with ``or``, a run whose shutdown answered off while its manifest recorded the output
    unknown (or the other way round) is reported off, exit 0, and nobody goes to the amplifier."""
    store = running_manifest
    listener = None

    def shut_down(request):  # the run's shutdown: its record, then its answer
        store.update_manifest(status="interrupted", shaker_state=recorded, reason="stopped by labflux stop")
        listener.answer(holder, f"run stopped: output {holder}")

    listener = stop_request.StopListener(shut_down, None, run_dir=store.run_dir, grace_s=30, poll_s=0.02).start()
    try:
        report = stop_run(store.run_dir, answer_s=20, finish_s=20)
    finally:
        listener.close()
    assert report.state == state and report.exit_status == (0 if state == "off" else 3), report.lines
    assert f"output {'off' if recorded == 'off' else 'not confirmed off'}" in report.lines[1]
    assert (report.lines[-1] == report.unknown_line) == (state != "off")


def test_labflux_stop_never_takes_an_earlier_requests_answer_for_its_own(running_manifest):
    """Guards ``got.get("id") == rid`` in ``stop_request.ask_to_stop``: an answer file left by an
    earlier request to a process of the same id (an earlier run, an earlier ``labflux stop``)
    says "off"; taken as the answer, ``labflux stop`` of a run that never answered says the
    output is off. The request is not answered: the state is unknown, and the request stays."""
    store = running_manifest
    request, answer = stop_request._paths(os.getpid())
    answer.parent.mkdir(parents=True, exist_ok=True)
    answer.write_text(
        json.dumps(
            {
                "id": "an-earlier-request",
                "pid": os.getpid(),
                "state": "off",
                "detail": "run stopped: shaker ramped down and off",
                "run_dir": "elsewhere",
            }
        )
    )
    outcome = stop_request.ask_to_stop(os.getpid(), "a test", answer_s=0.5, finish_s=0.5)  # nobody listens
    assert not outcome.answered and outcome.state is None
    report = stop_run(store.run_dir, answer_s=0.5, finish_s=0.5)
    assert report.state == "unknown" and report.exit_status == 3 and report.unanswered
    assert "did not answer within 0.5 s" in report.lines[0] and report.lines[-1] == report.unknown_line
    assert request.exists()  # the request stays: the run stops when it runs again


def test_an_answer_to_another_request_written_while_the_asker_waits_is_not_its_final_word(
    running_manifest, monkeypatch
):
    """The same guard in the asker's second wait (its request answered "stopping", the final
    state to come): an answer file of another request id that says "off" (another asker's, a
    process of the same id), written once the asker read "stopping", is not this request's final
    word; none came, so no state is said."""
    _, answer = stop_request._paths(os.getpid())
    read = stop_request._read

    def asker_reads(path):
        got = read(path)
        if path == answer and got is not None and got.get("state") == "stopping":
            answer.write_text(
                json.dumps({"id": "another-request", "pid": os.getpid(), "state": "off", "detail": "off"})
            )
        return got

    monkeypatch.setattr(stop_request, "_read", asker_reads)
    listener = stop_request.StopListener(lambda request: None, None, grace_s=30, poll_s=0.02).start()
    try:
        outcome = stop_request.ask_to_stop(os.getpid(), "a test", answer_s=20, finish_s=0.5)
    finally:
        listener.close("unknown", "the test ended")  # its final word, after the asker gave up
    assert outcome.answered and outcome.state is None and outcome.detail == "stopping"


@pytest.mark.parametrize("status", ["failed", "interrupted"])
def test_a_run_not_running_that_recorded_no_shaker_state_is_not_reported_off(tmp_path, monkeypatch, capsys, status):
    """Guards ``manifest.get("shaker_state") or "unknown"`` in ``stop_run._ask_the_run``: a run
    that ended without recording the output's state (killed, or written by a labflux before the
    state was recorded) was planted to read as off; only a complete run, or one whose record says
    off, is off."""
    from labflux.cli import main

    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    store = RunStore.create(
        tmp_path / "runs", "demo", {"protocol": {"name": "demo"}, "backend": "sim", "status": status}
    )
    store.close()
    report = stop_run(store.run_dir, answer_s=0.5, finish_s=0.5)
    assert report.state == "unknown" and report.exit_status == 3
    assert report.lines[0].endswith("its record says the output is not confirmed off")
    capsys.readouterr()
    assert main(["stop", str(store.run_dir)]) == 3
    said = capsys.readouterr()
    assert said.out.strip().endswith("not confirmed off") and "the output state is UNKNOWN" in said.err


# -- 10. the web's served folders and a sibling with a longer name ------------------------------------------


def test_a_run_in_a_sibling_folder_whose_name_starts_like_the_served_one_is_not_served(runs, tmp_path):
    """Guards ``root in real.parents`` in ``web.catalog._inside``: by string prefix,
    ``/…/served-other/run`` starts with ``/…/served``, so a link in the served folder to a run
    in its sibling ``served-other`` is listed and served, files and all."""
    pytest.importorskip("starlette", reason="labflux[web] is not installed")
    pytest.importorskip("httpx", reason="httpx (the test extra) is not installed")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from starlette.testclient import TestClient
    from labflux.web.app import create_app

    run_id = next(runs.iterdir()).name
    sibling = runs.parent / f"{runs.name}-other"
    shutil.copytree(runs / run_id, sibling / "private-run")
    (sibling / "private-run" / "notes.txt").write_text("not for the web")
    os.symlink(sibling / "private-run", runs / "private-run")
    token = "t0k3n-" + "b" * 40
    headers = {"Authorization": f"Bearer {token}"}
    with TestClient(create_app([runs], token, 8765, False), base_url="http://127.0.0.1:8765") as client:
        assert [r["id"] for r in client.get("/api/runs", headers=headers).json()["runs"]] == [run_id]
        assert client.get("/api/runs/private-run", headers=headers).status_code == 404
        res = client.get("/runs/private-run/files/manifest.json", headers=headers)
        assert res.status_code == 404 and "run_id" not in res.text


# -- 11. lab time done: each step once ----------------------------------------------------------------------


def test_a_step_journaled_twice_by_a_resume_counts_once_in_the_lab_time_done(finished_run):
    """Guards the last record of each step in ``labtime.LabTime.of_journal`` and
    ``labtime.Done.of_records``: a resumed run journals again the step it was in (a repeat
    redone, an operator step done again); counted twice, the resumed run's progress bar and ETA
    start past what was done, and a finished run's lab time is more than happened."""
    events = read_journal(finished_run / "journal.jsonl")
    manifest = json.loads((finished_run / "manifest.json").read_text())
    acquisition_s, hold_s = manifest["protocol"]["acquisition_s"], manifest["protocol"]["settle"]["hold_s"]
    once_lab = labtime.LabTime.of_journal(events, acquisition_s)
    once_done = labtime.Done.of_records(steps_done(events), acquisition_s, hold_s)
    steps = [e for e in events if e["event"] == "step_done"]
    repeat = next(e for e in steps if e["kind"] == "acquire" and e["settle_s"])
    operator = next(e for e in steps if e["kind"] not in ("acquire", "skipped"))
    again = [*events, {**operator}, {**repeat, "settle_s": repeat["settle_s"] + 2.0}]  # as a resume journals them
    twice_lab = labtime.LabTime.of_journal(again, acquisition_s)
    assert once_lab.total_s == pytest.approx(once_done.lab_s) and once_lab.total_s > 0
    assert twice_lab.operator_s == pytest.approx(once_lab.operator_s)
    assert twice_lab.acquiring_s == pytest.approx(once_lab.acquiring_s)
    assert twice_lab.settling_s == pytest.approx(once_lab.settling_s + 2.0)  # the last record counts
    twice_done = labtime.Done.of_records(steps_done(again), acquisition_s, hold_s)
    assert twice_done.lab_s == pytest.approx(once_done.lab_s + 2.0)
    assert twice_done.planned_s == pytest.approx(once_done.planned_s)
    assert twice_done.operator_s == pytest.approx(once_done.operator_s)


def test_the_watch_frame_counts_a_step_journaled_twice_once(finished_run, monkeypatch):
    """The same rule in ``labflux watch`` and the web view (``watch.frame.read_frame``): a step a
    resume journaled again is lab time done once, as ``labtime`` counts it (found beside the
    planted bugs: the frame summed every ``step_done``, 647.0 s became 657.5 s)."""
    from labflux.watch import frame as frame_mod

    events = read_journal(finished_run / "journal.jsonl")
    once = frame_mod.read_frame(finished_run, detail=False).lab_done_s
    repeat = next(e for e in events if e["event"] == "step_done" and e["kind"] == "acquire")
    monkeypatch.setattr(frame_mod, "read_journal", lambda path: [*events, dict(repeat)])
    assert frame_mod.read_frame(finished_run, detail=False).lab_done_s == pytest.approx(once)
    assert once > 0


# -- 12. the planned settle at the same set-point --------------------------------------------------------------


def test_the_plan_counts_no_ramp_for_a_point_at_the_set_point_the_shaker_already_holds(write_protocol):
    """Guards ``SETTLE_NEW_SETPOINT_S if new_setpoint else 0.0`` in ``labtime.planned_settle_s``
    (and ``(f, Γ) != self.drive`` in ``plan.Schedule.repeat_cost_s``): a point at the set-point
    the shaker already holds (two sweeps meeting at 30 Hz, Γ = 4; an adaptive design's repeat
    of its last point) needs the hold, not a ramp; with the ramp everywhere the estimate (the dry
    run, the ETA, the design's budget) counts 3 s a repeat that no rig spends."""
    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import load_protocol
    from labflux.rigspec import RigSpec

    proto = load_protocol(
        write_protocol("""name = "meet"
acquisition_s = 20
repeats = 2
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [30.0]
[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [30.0, 60.0]
""")
    )
    plan = make_plan(proto, RigSpec())
    assert [(p.frequency_hz, p.gamma) for p in plan.points] == [(30.0, 4.0), (30.0, 4.0), (60.0, 4.0)]
    hold_s = proto.settle.hold_s
    settles_s = 2 * (labtime.SETTLE_NEW_SETPOINT_S + hold_s) + 2 * hold_s + 2 * (labtime.SETTLE_NEW_SETPOINT_S + hold_s)
    assert plan.duration_s == pytest.approx(plan.operator_total_s + 6 * (20 + labtime.TARE_S) + settles_s)
    assert labtime.planned_settle_s(True, False, hold_s) == hold_s
    assert labtime.planned_settle_s(True, True, hold_s) == labtime.SETTLE_NEW_SETPOINT_S + hold_s


# -- 13. the generator emulator's coupled channel ---------------------------------------------------------------


def test_the_emulated_shaker_follows_the_generator_channel_it_is_wired_to():
    """Guards ``ch == self.drive_channel - 1`` in ``GeneratorEmulator._set``: coupled to channel 1
    whatever ``drive_channel`` says, a shaker wired to channel 2 moves with channel 1's commands
    and never sees its own channel's drive (the emulated bench drives one channel and measures
    the other)."""
    from labflux.drivers.emulators.generator import GeneratorEmulator

    amplifier = []
    gen = GeneratorEmulator(model="33522B", on_change=amplifier.append, drive_channel=2)

    def send(text: str) -> None:
        buf = bytearray(text.encode() + b"\n")
        for cmd in gen.command_ends(buf):
            gen.handle(cmd)

    send("FREQ 50;VOLT 1;OUTP ON")  # channel 1: not the shaker's
    assert amplifier == [] and not gen.state.output
    send("SOUR2:FREQ 40;SOUR2:VOLT 0.5;OUTP2 ON")
    assert amplifier and amplifier[-1] == gen.state == gen.channels[1]
    assert (amplifier[-1].frequency_hz, amplifier[-1].vpp, amplifier[-1].drive_vpp) == (40.0, 0.5, 0.5)
    n = len(amplifier)
    send("OUTP OFF")  # channel 1 off: the shaker still driven by channel 2
    assert len(amplifier) == n and amplifier[-1].output
    send("OUTP2 OFF")
    assert amplifier[-1].drive_vpp == 0.0 and not gen.state.output


# -- 14. the Γ loop's envelope limit after a frequency change --------------------------------------------------


def test_a_boundary_set_point_after_a_frequency_change_settles_inside_the_new_frequencys_limit():
    """Guards the frequency in the key of ``GammaLoop._max_gamma_at``'s cache: keyed on the
    envelope only, the loop keeps the Γ limit of the frequency it drove before (Γ_max = 10 at
    40 Hz) at 10 Hz, where the 12 mm stroke allows 4.8: V_max(f) then lets Γ settle on the
    boundary instead of half a percent inside it, and past the stroke on any overshoot."""
    loop, out, sensors, plant, clock = make_loop()
    envelope = loop.envelope
    loop.drive(40.0, 4.0)
    loop.wait_settled(FAST)
    limit = envelope.max_gamma_at(10.0)  # the stroke binds at 10 Hz
    assert limit < envelope.max_gamma_at(40.0)
    n = len(out.true_gamma)
    loop.drive(10.0, limit)
    report = loop.wait_settled(FAST)
    margin = loop.settings.envelope_margin
    assert report.gamma_a == pytest.approx(limit * margin, rel=1e-6)
    assert max(g for _, g in out.true_gamma[n:]) <= limit * margin * (1 + 1e-9)
