"""What a person sees at the terminal (issue 31): the resume command whenever a run stops
unfinished, with or without ``--live``; a finished run's next steps; ``protocols list`` and
``protocols copy``; where an operator step can be confirmed."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import shlex
import signal
import struct
import termios
from pathlib import Path

import pytest

from conftest import child_env, labflux_cmd, popen, stop_child

#: the terminal's command that leaves the alternate screen (rich's full-screen Live): what was
#: written before it, while the view was up, is gone from the person's screen
LEAVE_ALT_SCREEN = b"\x1b[?1049l"


def _run_in_a_terminal_and_interrupt(tmp_path: Path, *options: str) -> tuple[int, bytes]:
    """``labflux run quickstart`` on a pseudo-terminal (as a person's), Ctrl-C (SIGINT) once its
    first repeat is done; its exit status and everything the terminal got. The wait counts the
    run's progress (its journal), the hang guard is the test's timeout."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    env = child_env(TERM="xterm-256color")
    env.pop("COLUMNS", None)
    proc = popen(
        labflux_cmd("run", "quickstart", "--out", tmp_path, "--speed", "20", *options),
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=env,
    )
    os.close(slave)
    seen, sent = b"", False
    try:
        while True:
            ready, _, _ = select.select([master], [], [], 0.05)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the child closed its end
                    data = b""
                seen += data
                if not data and proc.poll() is not None:
                    break
            elif proc.poll() is not None:
                break
            runs = [p for p in tmp_path.iterdir() if p.is_dir()]
            journal = runs[0] / "journal.jsonl" if runs else None
            if not sent and journal is not None and journal.exists() and '"step_done"' in journal.read_text():
                proc.send_signal(signal.SIGINT)
                sent = True
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        os.close(master)
    assert sent, seen.decode(errors="replace")
    return proc.returncode, seen


@pytest.mark.timeout(120)
@pytest.mark.parametrize("live", [True, False], ids=["live", "progress bar"])
def test_ctrl_c_prints_the_resume_command_on_the_terminal(tmp_path, live):
    out = tmp_path / "my runs"  # a space in the folder: the resume command is quoted to be typed as shown
    out.mkdir()
    rc, seen = _run_in_a_terminal_and_interrupt(out, *(["--live"] if live else []))
    assert rc == 130
    on_screen = seen[seen.rfind(LEAVE_ALT_SCREEN) :] if live else seen  # after the live view left
    if live:
        assert LEAVE_ALT_SCREEN in seen  # the view was up
    text = on_screen.decode(errors="replace")
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    # how the shaker was left depends on where the Ctrl-C lands (driven, or between a ramp-down and
    # the next drive: "it was not being driven"); the run says which, then the command
    # (the not-driven words hold a comma of their own: "(ramped down before, or never on)"; a
    # Ctrl-C landing between two drives, which a busy machine makes likelier, failed on it)
    assert re.search(
        r"Run interrupted: shaker (ramped down and off|off: it was not being driven( \([^)]*\))?), "
        r"files closed\. Resume with:",
        text,
    ), text
    command = text.split("Resume with:")[1].strip().splitlines()[0]
    assert shlex.split(command) == ["labflux", "run", "quickstart", "--resume", str(run)]


@pytest.mark.timeout(120)
def test_a_finished_run_says_what_to_do_next(tmp_path, write_protocol):
    from conftest import SMALL_PROTOCOL, run_labflux

    out = tmp_path / "my runs"  # a folder with a space: the commands are quoted to be typed as shown
    res = run_labflux("run", write_protocol(SMALL_PROTOCOL), "--out", out, "--quiet")
    assert res.returncode == 0, res.stderr
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    lines = res.stdout.splitlines()
    assert lines[-3:] == [
        "Next:",
        f"  labflux analyze '{run}'    # fits, figures and report.md, in its analysis/",
        f"  labflux serve '{out}'    # the runs in a browser, live",
    ]


# -- where an operator step can be confirmed --------------------------------------------------------


def _prompt(run_dir: Path) -> str:
    """What the console says at an operator step of the run in ``run_dir`` (Enter pressed)."""
    import io

    from labflux.backends.operators import ConsoleOperator
    from labflux.hal import OperatorStep, SetupSI
    from labflux.store.confirm import ConfirmationDoor

    out = io.StringIO()
    step = OperatorStep(
        "refill", "Refill the vessel to 90 layers", SetupSI(0, "s", 6.4e-3, 0.91e-3, 1500.0, 2500.0), 90.0
    )
    ConsoleOperator(io.StringIO("\n"), out).perform(step, ConfirmationDoor(run_dir, 0))
    return out.getvalue()


def test_the_console_offers_the_web_page_only_when_a_server_can_confirm_the_step(tmp_path):
    import os

    from labflux.store.confirm import offer_confirmations

    run_dir = tmp_path / "runs" / "quickstart-20260101-000000"
    run_dir.mkdir(parents=True)
    alone = _prompt(run_dir)  # issue 31: it offered the page with no server to take it
    assert "web page" not in alone and "Press Enter here when done" in alone
    assert "no labflux serve --allow-operator serves this run's folder" in alone
    elsewhere = offer_confirmations(tmp_path)  # a server that confirms, but for another folder
    assert "web page" not in _prompt(run_dir)
    os.close(elsewhere)
    serving = offer_confirmations(tmp_path / "runs")  # as labflux serve --allow-operator does
    assert "or confirm it on the run's web page" in _prompt(run_dir)
    os.close(serving)
    assert "web page" not in _prompt(run_dir)


@pytest.mark.timeout(120)
def test_labflux_serve_allow_operator_says_it_confirms_while_it_serves(tmp_path):
    import subprocess

    from labflux.store.confirm import web_can_confirm

    runs = tmp_path / "runs"
    run_dir = runs / "quickstart-20260101-000000"
    run_dir.mkdir(parents=True)
    proc = popen(
        labflux_cmd("serve", runs, "--allow-operator", "--port", "0"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    try:
        assert proc.stdout.readline().startswith("labflux serve: the runs under")
        assert proc.stdout.readline().strip().startswith("http://")
        assert web_can_confirm(run_dir)
    finally:
        stop_child(proc)
    assert not web_can_confirm(run_dir)  # no longer once it stopped


# -- protocols list and copy ------------------------------------------------------------------------


@pytest.mark.timeout(120)
@pytest.mark.parametrize("columns", [80, 60, 40])
def test_protocols_list_never_cuts_a_name_one_must_type(columns):
    from conftest import run_child
    from labflux.shipped import shipped_protocols

    res = run_child(labflux_cmd("protocols", "list"), timeout=120, env=child_env(COLUMNS=str(columns)))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert all(len(line) <= columns for line in lines)
    first_cells = [line.split("│")[1].strip() for line in lines if line.startswith("│")]
    for name in shipped_protocols():  # issue 31: "fig3_frequency…" at 80 columns
        assert name in first_cells, (name, res.stdout)
    assert "…" not in "".join(first_cells)
    assert "what it measures" in res.stdout or "what it" in res.stdout  # the description stays, wrapped
    if columns >= 80:
        assert "lab time" in res.stdout  # dropped last, and only where the names need the room


def test_protocols_copy_creates_a_folder_that_is_not_there_yet(tmp_path, capsys):
    from labflux.cli import main

    folder = tmp_path / "my" / "protocols"
    assert main(["protocols", "copy", "quickstart", str(folder)]) == 0
    out = capsys.readouterr().out
    assert (folder / "quickstart.toml").is_file()
    assert out.startswith(f"Created {folder}; copied quickstart to {folder / 'quickstart.toml'}")
    assert main(["protocols", "copy", "quickstart", str(folder)]) == 2  # there now: never overwritten unasked
    assert "exists; give --force" in capsys.readouterr().err
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(["protocols", "copy", "quickstart", str(a_file)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{a_file}: not a folder" in err and a_file.read_text() == "x"
