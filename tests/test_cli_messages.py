"""What a person sees at the terminal (issue 31): the resume command whenever a run stops
unfinished, with or without ``--live``; a finished run's next steps; ``protocols list`` and
``protocols copy``; where an operator step can be confirmed."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import signal
import struct
import termios
from pathlib import Path

import pytest

from conftest import child_env, labflux_cmd, popen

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
    proc = popen(labflux_cmd("run", "quickstart", "--out", tmp_path, "--speed", "20", *options),
                 stdin=slave, stdout=slave, stderr=slave, env=env)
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
    rc, seen = _run_in_a_terminal_and_interrupt(tmp_path, *(["--live"] if live else []))
    assert rc == 130
    on_screen = seen[seen.rfind(LEAVE_ALT_SCREEN):] if live else seen  # after the live view left
    if live:
        assert LEAVE_ALT_SCREEN in seen  # the view was up
    text = on_screen.decode(errors="replace")
    (run,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert "Run interrupted: shaker ramped down and off, files closed. Resume with:" in text, text
    assert f"labflux run quickstart --resume {run}" in text
