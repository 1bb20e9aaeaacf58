"""End to end on the simulated rig: data, reproducibility, interruption, resume, bad input."""

import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest

from conftest import PROTOCOLS, ROOT, SMALL_PROTOCOL, labflux_cmd, run_labflux, sigint_default
from labflux import physics
from labflux.cli import main as labflux_main
from labflux.errors import BalanceOverload
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.running.manifest import new_manifest
from labflux.running.runner import Runner
from labflux.sim.rig import build_sim_rig
from labflux.store import SUMMARY_UTC_COLUMNS, RunStore


def only_run(out: Path) -> Path:
    runs = [p for p in out.iterdir() if p.is_dir()]
    assert len(runs) == 1, runs
    return runs[0]


def _summary_data(run: Path) -> pd.DataFrame:
    """The summary without its wall-clock columns (when each point was measured)."""
    return pd.read_parquet(run / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS))


def _summary_csv_data(run: Path) -> list[list[str]]:
    """The summary CSV's cells as text, without the wall-clock columns."""
    rows = [line.split(",") for line in (run / "summary.csv").read_text().splitlines()]
    drop = [i for i, name in enumerate(rows[0]) if name.strip('"') in SUMMARY_UTC_COLUMNS]
    return [[cell for i, cell in enumerate(row) if i not in drop] for row in rows]


def read_all_mt(run: Path) -> dict[str, pd.DataFrame]:
    return {p.stem: pd.read_parquet(p) for p in sorted((run / "data").glob("*.parquet"))}


@pytest.mark.timeout(120)
def test_quickstart_gives_the_lab_data_and_beverloo_at_the_highest_frequency(tmp_path):
    res = run_labflux("run", PROTOCOLS / "quickstart.toml", "--out", tmp_path, "--quiet")
    assert res.returncode == 0, res.stderr
    run = only_run(tmp_path)
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["backend"] == "sim"
    summary = pd.read_parquet(run / "summary.parquet")
    assert summary.equals(pd.read_csv(run / "summary.csv")[summary.columns].astype(summary.dtypes))
    for point in summary.point:
        files = sorted((run / "data").glob(f"p{point:03d}_r*.parquet"))
        assert len(files) == 5
        for f in files:
            pq_data = pd.read_parquet(f)
            csv_data = pd.read_csv(f.with_suffix(".csv"), comment="#")
            pd.testing.assert_frame_equal(pq_data, csv_data)
            assert len(pq_data) == 120 * 10  # 120 s at the balance's 10 Hz
            assert pq_data.t_s.iloc[0] == pytest.approx(0.1) and pq_data.t_s.iloc[-1] == pytest.approx(120.0)
    top = summary.loc[summary.frequency_hz.idxmax()]
    assert top.flux_kg_s == pytest.approx(physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3), rel=0.03)
    assert top.flux_std_kg_s > 0 and top.n_repeats == 5
    assert "Φ measured (g/s)" in res.stdout  # the closing table of points


def test_same_seed_same_data_other_seed_other_data(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        assert labflux_main(["run", str(proto), "--out", str(tmp_path / name), "--quiet", "--seed", str(seed)]) == 0
    a, b, c = (read_all_mt(only_run(tmp_path / n)) for n in "abc")
    assert a.keys() == b.keys() and len(a) == 9
    for key in a:
        pd.testing.assert_frame_equal(a[key], b[key])
    assert not a["p001_r00"].mass_kg.equals(c["p001_r00"].mass_kg)
    sa, sb = (_summary_data(only_run(tmp_path / n)) for n in "ab")
    pd.testing.assert_frame_equal(sa, sb)


def _journal_acquired(run: Path) -> int:
    path = run / "journal.jsonl"
    if not path.exists():
        return 0
    return sum('"kind": "acquire"' in line for line in path.read_text().splitlines())


def _sigint_ignored():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_paced(proto, out, speed, background=False):
    """The run as a user starts it: in the foreground (SIGINT at its default, whatever pytest
    itself inherited: under nohup or ``&`` SIGINT is ignored, and children inherit that), or
    as a background job (``labflux run ... &``: SIGINT ignored)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        labflux_cmd("run", proto, "--out", out, "--quiet", "--speed", speed),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
        preexec_fn=_sigint_ignored if background else sigint_default,
    )


def _wait_for_acquired(out: Path, n: int, proc, timeout_s=60.0) -> Path:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        runs = [p for p in out.iterdir() if p.is_dir()] if out.exists() else []
        if runs and _journal_acquired(runs[0]) >= n:
            return runs[0]
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    proc.kill()
    raise AssertionError("run did not progress")


@pytest.mark.timeout(120)
def test_kill_9_then_resume_gives_the_summary_of_an_uninterrupted_run(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)
    assert labflux_main(["run", str(proto), "--out", str(tmp_path / "ref"), "--quiet"]) == 0
    ref = only_run(tmp_path / "ref")

    proc = _start_paced(proto, tmp_path / "killed", 200)
    run = _wait_for_acquired(tmp_path / "killed", 4, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert json.loads((run / "manifest.json").read_text())["status"] == "running"  # it had no chance
    kept = {p.name: p.stat().st_mtime_ns for p in (run / "data").glob("*.parquet")}
    assert 4 <= len(kept) < 9

    res = run_labflux("run", proto, "--resume", run, "--quiet")
    assert res.returncode == 0, res.stderr
    assert json.loads((run / "manifest.json").read_text())["status"] == "complete"
    for name, mtime in kept.items():  # finished repeats were kept, not redone
        assert (run / "data" / name).stat().st_mtime_ns == mtime
    assert not list((run / "data").glob("*.part"))
    pd.testing.assert_frame_equal(_summary_data(run), _summary_data(ref))
    assert _summary_csv_data(run) == _summary_csv_data(ref)
    for key, frame in read_all_mt(ref).items():
        pd.testing.assert_frame_equal(read_all_mt(run)[key], frame)


def _assert_stopped_safely(run: Path, proc, err: str) -> None:
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    assert "shaker ramped down and off" in err
    assert json.loads((run / "manifest.json").read_text())["status"] == "interrupted"
    last = json.loads((run / "journal.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "interrupted" and last["shaker_off"] is True and last["shaker_state"] == "off"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_ramps_the_shaker_down_closes_files_and_marks_the_run_interrupted(tmp_path, write_protocol, sig):
    """README: Ctrl-C, or SIGTERM (``kill -TERM PID`` stops a background run), ramps the shaker
    down and switches it off, marks the run interrupted, and the run resumes."""
    proto = write_protocol(SMALL_PROTOCOL)
    proc = _start_paced(proto, tmp_path, 100)
    run = _wait_for_acquired(tmp_path, 4, proc)  # point 1 is vibrated: the shaker is driven now
    time.sleep(0.05)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=20)
    _assert_stopped_safely(run, proc, err)
    res = run_labflux("run", proto, "--resume", run, "--quiet")
    assert res.returncode == 0, res.stderr


@pytest.mark.timeout(60)
def test_a_background_run_ignores_sigint_and_stops_on_sigterm(tmp_path, write_protocol):
    """README: a run started with ``&`` ignores Ctrl-C's SIGINT, as every background job does."""
    proto = write_protocol(SMALL_PROTOCOL)
    proc = _start_paced(proto, tmp_path, 100, background=True)
    run = _wait_for_acquired(tmp_path, 4, proc)
    proc.send_signal(signal.SIGINT)
    _wait_for_acquired(tmp_path, 5, proc)  # still running: another repeat finished after SIGINT
    assert proc.poll() is None
    assert json.loads((run / "manifest.json").read_text())["status"] == "running"
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    _assert_stopped_safely(run, proc, err)


def test_interrupt_mid_acquisition_ramps_down_before_switching_off(tmp_path, write_protocol):
    protocol = load_protocol(write_protocol(SMALL_PROTOCOL))
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path, "t", new_manifest(plan, "p.toml", "x", rig, "continuum"))
    real_stream = rig.balance.stream

    def stream_then_interrupt(duration_s, chunk_s=1.0):
        for i, block in enumerate(real_stream(duration_s, chunk_s)):
            if rig.state.output_on and i == 1:
                raise KeyboardInterrupt
            yield block

    rig.balance.stream = stream_then_interrupt
    with pytest.raises(KeyboardInterrupt):
        Runner(plan, rig, store).run()
    world = rig.state
    assert not world.output_on and world.gamma_at(world.clock.now()) == 0.0
    t_off = next(t for t, what, *_ in rig.shaker.events if what == "off")
    assert t_off - world.config.sim_shaker.ramp_down_s >= max(t for t, what, *_ in rig.shaker.events if what == "drive")
    # what was measured is kept: the chunk acquired before the interrupt, though the unpaced
    # simulated rig holds its chunks until the repeat's end
    from labflux.store import read_mt_partial

    (part,) = store.data_dir.glob("*.csv.part")
    assert rig.chunk_flush_after_s > 0
    assert len(read_mt_partial(part)[0]) == round(rig.stream_chunk_s * rig.balance.rate_hz)
    assert json.loads(store.manifest_path.read_text())["status"] == "interrupted"


def test_a_fault_stops_the_shaker_and_marks_the_run_failed(tmp_path, write_protocol):
    protocol = load_protocol(write_protocol(SMALL_PROTOCOL))
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path, "t", new_manifest(plan, "p.toml", "x", rig, "continuum"))
    real_tare = rig.balance.tare
    calls = []

    def tare_then_overload():
        calls.append(1)
        if len(calls) == 5:
            raise BalanceOverload("balance overloaded")
        real_tare()

    rig.balance.tare = tare_then_overload
    with pytest.raises(BalanceOverload):
        Runner(plan, rig, store).run()
    assert not rig.shaker.driven
    manifest = json.loads(store.manifest_path.read_text())
    assert manifest["status"] == "failed" and "overloaded" in manifest["reason"]
    summary = pd.read_parquet(store.run_dir / "summary.parquet")
    assert summary.n_repeats.tolist()[:2] == [3, 1]  # what was measured is summarized


BAD_INPUTS = [
    ("missing", None, "no such protocol file"),
    ("syntax", 'name = "x"\n[[setup]\n', "not valid TOML"),
    (
        "unknown key",
        'name = "x"\nrepeat = 5\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n',
        "repeat: unknown key (allowed: name, ",
    ),
    (
        "wrong type",
        'name = "x"\nrepeats = "five"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n',
        "repeats: Input should be a valid integer",
    ),
    (
        "out of range",
        'name = "x"\n[[setup]]\nhole_diameter_mm = -6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n',
        "setup[0].hole_diameter_mm: must be a finite number from 0.1 to 500 mm (got -6.4)",
    ),
    (
        "bad kind",
        'name = "x"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "random"\n',
        "sweep[0]: kind must be one of",
    ),
    (
        "envelope",
        'name = "x"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "frequency_gamma"\ngammas = [10.0]\nfrequencies_hz = [8.0]\n',
        "exceeds the 12 mm stroke",
    ),
]


@pytest.mark.parametrize("case,text,needle", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_gives_one_clear_message_exit_2_and_writes_nothing(tmp_path, case, text, needle):
    path = tmp_path / "proto.toml"
    if text is not None:
        path.write_text(text)
    out = tmp_path / "out"
    res = run_labflux("run", path, "--out", out)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert str(path) in res.stderr or case == "envelope"
    assert needle in res.stderr, res.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--speed", "-1"], "--speed must be a positive number"),
        (["--repeats", "0"], "--repeats must be between 1 and 100"),
        (["--backend", "hardware"], "needs --rig"),
        (["--resume", "/nonexistent"], "not a labflux run folder"),
    ],
)
def test_bad_options_give_exit_2(tmp_path, args, needle, capsys):
    out = tmp_path / "out"
    assert labflux_main(["run", str(PROTOCOLS / "quickstart.toml"), "--out", str(out), *args]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_dry_run_prints_plan_and_estimate_and_writes_nothing(tmp_path):
    res = run_labflux("run", PROTOCOLS / "fig3_frequency_sweep.toml", "--dry-run", "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    assert "Estimated lab time" in res.stdout and "Refill the vessel" in res.stdout
    assert "nothing was driven" in res.stdout
    assert not (tmp_path / "o").exists()


def test_help_lists_the_commands():
    res = run_labflux("--help")
    assert res.returncode == 0 and "run" in res.stdout and "bench" in res.stdout


def test_several_problems_in_one_protocol_file_give_one_message_each(tmp_path):
    """README: one message per problem, naming the file and the field; exit 2; nothing written."""
    path = tmp_path / "proto.toml"
    path.write_text(
        'name = "x"\nrepeat = 5\nacquisition_s = -3\n[[setup]]\nhole_diameter_mm = "big"\n'
        'grain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n'
    )
    res = run_labflux("run", path, "--out", tmp_path / "out")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = [line.removeprefix("labflux: error: ") for line in res.stderr.strip().splitlines()]
    fields = ("acquisition_s:", "setup[0].hole_diameter_mm:", "repeat: unknown key")
    assert len(lines) == len(fields), res.stderr
    for field in fields:
        (line,) = [line for line in lines if line.startswith(f"{path}: {field}")]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("backend", ["sim", "hardware"])
def test_a_bad_rig_file_gives_exit_2_naming_the_file_and_field(tmp_path, backend):
    rig = tmp_path / "rig.toml"
    rig.write_text("bogus = 1\n[balance]\ncapacity_g = -5\n")
    res = run_labflux("run", "quickstart", "--backend", backend, "--rig", rig, "--out", tmp_path / "out")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert f"{rig}: balance.capacity_g: Input should be greater than 0 (got -5)" in res.stderr
    assert f"{rig}: bogus: unknown key" in res.stderr
    assert not (tmp_path / "out").exists()
    rig.write_text("[balance\n")
    res = run_labflux("run", "quickstart", "--backend", backend, "--rig", rig, "--out", tmp_path / "out")
    assert res.returncode == 2 and str(rig) in res.stderr and "Traceback" not in res.stderr


def test_every_vibrated_acquisition_is_tared_after_gamma_held_1_s_within_0_1_db(tmp_path, write_protocol):
    """README: Γ must hold within 0.1 dB on both sensors for 1 s before the balance is tared."""
    protocol = load_protocol(write_protocol(SMALL_PROTOCOL))
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path, "t", new_manifest(plan, "p.toml", "x", rig, "continuum"))
    readings, tares = [], []
    loop = rig.shaker.loop
    loop.trace = lambda t, what, vpp, r: readings.append((r, loop.state.target_gamma))
    real_tare = rig.balance.tare

    def tare():
        tares.append((rig.clock.now(), loop.state.target_gamma if rig.shaker.driven else 0.0))
        real_tare()

    rig.balance.tare = tare
    Runner(plan, rig, store).run()
    vibrated = [(t, g) for t, g in tares if g > 0]
    assert len(vibrated) == 6  # two vibrated points, three repeats each
    for t_tare, target in vibrated:
        held = [r for r, g in readings if t_tare - 1.0 <= r.t_s <= t_tare and g == target]
        assert len(held) >= 5 and min(r.t_s for r in held) <= t_tare - 0.9
        for r in held:
            assert abs(20 * math.log10(r.gamma_mean / target)) < 0.1
            assert abs(20 * math.log10(r.gamma_a / target)) < 0.15 and abs(20 * math.log10(r.gamma_b / target)) < 0.15


def test_a_paced_simulation_writes_each_chunk_as_it_arrives_an_unpaced_one_holds_them():
    """``--speed`` is for watching a run unfold (``labflux watch`` reads the ``.csv.part``); unpaced,
    a repeat takes milliseconds and its chunks are written together."""
    assert build_sim_rig(speed=20.0).chunk_flush_after_s == 0.0
    assert build_sim_rig().chunk_flush_after_s > 0.0
