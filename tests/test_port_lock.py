"""One instrument, one owner: a port open in one labflux process is refused to another, with
one line naming the holder; a crashed holder never leaves the port locked."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT, run_labflux, sigint_default
from labflux.drivers.errors import PortInUse
from labflux.drivers.locks import PortLock

HOLD = """import sys, time
from labflux.drivers.locks import PortLock
lock = PortLock(sys.argv[1])  # held while the object lives
lock.acquire()
print("held", flush=True)
time.sleep(60)
"""


@pytest.fixture
def locks(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    return tmp_path / "locks"


def test_a_second_owner_in_the_same_process_is_refused_until_the_first_lets_go(locks):
    first, second = PortLock("socket://127.0.0.1:5025"), PortLock("socket://127.0.0.1:5025")
    first.acquire()
    with pytest.raises(PortInUse, match=rf"in use by labflux process {os.getpid()} "):
        second.acquire()
    PortLock("socket://127.0.0.1:5026").acquire()  # another port is another instrument
    first.release()
    second.acquire()
    second.release()


@pytest.mark.timeout(60)
def test_another_process_is_named_and_a_killed_one_frees_the_port(locks):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", HOLD, "/dev/ttyUSB7"], env=env, stdout=subprocess.PIPE, text=True,
                              preexec_fn=sigint_default)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(PortInUse, match=rf"/dev/ttyUSB7: in use by labflux process {holder.pid} "):
            PortLock("/dev/ttyUSB7").acquire()
        res = run_labflux("instrument", "balance", "read", "--port", "/dev/ttyUSB7", timeout=30)
        assert res.returncode == 2 and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and f"process {holder.pid}" in res.stderr
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=10)
    deadline = time.monotonic() + 30  # a hang guard: the kernel frees the lock as the holder dies
    lock = PortLock("/dev/ttyUSB7")
    while True:
        try:
            lock.acquire()
            break
        except PortInUse:
            assert time.monotonic() < deadline, "a killed holder left the port locked"
            time.sleep(0.05)
    lock.release()


@pytest.mark.timeout(60)
def test_a_link_holds_its_port_while_open_and_through_a_reconnect(locks):
    from labflux.drivers.emulators.base import TcpServer
    from labflux.drivers.emulators.generator import GeneratorEmulator
    from labflux.drivers.transport import open_transport

    server = TcpServer(GeneratorEmulator(model="33522B"))
    server.start()
    try:
        link = open_transport(server.url, timeout_s=2.0)
        assert "33522B" in link.query("*IDN?")
        with pytest.raises(PortInUse):
            open_transport(server.url, timeout_s=2.0)
        link.reconnect()
        with pytest.raises(PortInUse):  # still this link's during and after the reconnect
            open_transport(server.url, timeout_s=2.0)
        link.close()
        other = open_transport(server.url, timeout_s=2.0)
        other.close()
    finally:
        server.close()
