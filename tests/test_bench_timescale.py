"""``labflux bench timescale``: it serves the emulators in a process of their own, streams the
balance through the hardware drivers, prints its table, and leaves no process behind, Ctrl-C
included. Whether a scale holds is the machine's business, never asserted here
(docs/hardware.md has the figures)."""

import os
import re
import signal
import time
from pathlib import Path

import pytest

from conftest import popen_labflux, run_labflux
from labflux.cli import main


@pytest.mark.timeout(120)
def test_the_bench_serves_streams_and_prints_its_table():
    r = run_labflux("bench", "timescale", "--scales", "5", "--seconds", "3", timeout=110)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"load average \d+\.\d\d .* at start", out) and re.search(r"load average \d+\.\d\d .* at end", out)
    row = re.search(r"× 5\s+(yes|no)\s+.*rig s.*?\s(\d+) / (\d+)\s+(\d+)\s+(\d+)$", out, re.M)
    assert row, out
    received, expected = int(row[2]), int(row[3])
    assert received > 0 and expected > 0  # the balance streamed over the emulators' pty
    assert re.search(r"largest time scale that held: (× 5|none)$", out, re.M)
    assert "Traceback" not in r.stderr


def _children(pid: int) -> set[int]:
    kids = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids |= {int(k) for k in (task / "children").read_text().split()}
    return kids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.timeout(120)
def test_ctrl_c_stops_the_emulators_and_the_busy_processes():
    bench = popen_labflux("bench", "timescale", "--scales", "5", "--seconds", "60", "--busy", "1")
    try:
        kids: set[int] = set()
        for _ in range(600):  # the busy process and labflux emulate both started
            kids = _children(bench.pid)
            if len(kids) >= 2 or bench.poll() is not None:
                break
            time.sleep(0.1)
        assert len(kids) >= 2
        time.sleep(1.0)
        bench.send_signal(signal.SIGINT)  # the bench alone: it must stop what it started itself
        assert bench.wait(timeout=60) == 130
        for _ in range(100):
            if not any(_alive(k) for k in kids):
                break
            time.sleep(0.1)
        assert not [k for k in kids if _alive(k)]
    finally:
        if bench.poll() is None:
            bench.kill()
            bench.wait()


def test_bad_arguments_are_one_line_and_exit_2(capsys):
    assert main(["bench", "timescale", "--scales", "5,0"]) == 2
    assert main(["bench", "timescale", "--scales", "five"]) == 2
    assert main(["bench", "timescale", "--busy", "-1"]) == 2
    assert main(["bench", "timescale", "--seconds", "1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 4 and "Traceback" not in "".join(err)
    assert "--scales" in err[0] and "--scales" in err[1] and "--busy" in err[2] and "--seconds" in err[3]
