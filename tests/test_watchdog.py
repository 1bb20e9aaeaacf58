"""The watchdog: a run that stops making progress (a hung driver or instrument) has its output
switched off over a path that does not wait on the stalled one, and the stall recorded with
the output state as confirmed: "off" only when the instrument answered so."""

from __future__ import annotations

import json
import threading
import time

import pytest

from conftest import SMALL_PROTOCOL
from labflux.safety.watchdog import Watchdog, stop_stalled_run


class _Clock:
    """The watchdog's clock as the test moves it; counts its reads (the watching thread's polls)."""

    def __init__(self):
        self.t_s, self.reads = 0.0, 0

    def __call__(self) -> float:
        self.reads += 1
        return self.t_s


def _polled(clock: _Clock, times: int = 3) -> None:
    """Until the watching thread has read the clock ``times`` more times (progress, not wall
    time: a sleep-then-assert raced a busy machine, where 50 ms between beats ran past 0.3 s)."""
    start = clock.reads
    for _ in range(6000):  # a hang guard in rounds
        if clock.reads >= start + times:
            return
        time.sleep(0.01)
    raise AssertionError("the watchdog's thread did not look at its clock")


def test_it_fires_only_without_beats_and_not_while_paused():
    fired, clock = [], _Clock()
    dog = Watchdog(0.3, lambda phase, s: fired.append((phase, s)), clock=clock).start()
    try:
        for _ in range(10):
            clock.t_s += 0.05
            dog.beat("acquiring")
            _polled(clock, 1)
        assert not fired
        dog.pause("waiting for the operator")
        clock.t_s += 0.6
        _polled(clock)
        assert not fired  # a person may take an hour
        dog.beat("acquiring point 1 repeat 0")
        clock.t_s += 0.31
        for _ in range(6000):  # a hang guard in rounds
            if fired:
                break
            time.sleep(0.01)
        assert fired and fired[0][0] == "acquiring point 1 repeat 0" and fired[0][1] > 0.3
    finally:
        dog.stop()


@pytest.mark.timeout(60)
def test_a_run_stalled_inside_the_balance_is_stopped_with_the_output_off(tmp_path):
    import tomllib

    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import ProtocolSpec
    from labflux.running.manifest import new_manifest
    from labflux.running.runner import Runner
    from labflux.sim.rig import build_sim_rig
    from labflux.store import RunStore

    protocol = ProtocolSpec.model_validate(tomllib.loads(SMALL_PROTOCOL))
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path, protocol.name, new_manifest(plan, "small", "x", rig, "continuum"))
    stream, release, stalled_at = rig.balance.stream, threading.Event(), []

    def hanging_stream(duration_s, chunk_s=1.0):  # the second vibrated repeat hangs mid-stream
        for n, block in enumerate(stream(duration_s, chunk_s)):
            yield block
            if rig.shaker.driven and len(stalled_at) == 0 and n == 0 and rig.clock.now() > 100:
                stalled_at.append(rig.clock.now())
                release.wait(30)  # a driver stuck in a blocking call
                raise RuntimeError("the stalled call gave up")

    rig.balance.stream = hanging_stream
    outcome = {}

    def on_stall(phase, stalled_s):
        assert rig.shaker.driven  # the output was on when it stalled
        outcome["state"] = stop_stalled_run(rig, store.run_dir, phase, stalled_s, exit_process=False)
        outcome["phase"] = phase
        release.set()

    class HungClock:
        """The watchdog's clock: still while the run makes progress (however slow a busy machine
        makes a step), 0.1 s a look of the watchdog's once the stream hangs: it fires after its
        looks at a hung run, never at a slow one (0.5 wall seconds fired in a settle under load)."""

        t_s = 0.0

        def __call__(self) -> float:
            if stalled_at:
                self.t_s += 0.1
            return self.t_s

    runner = Runner(plan, rig, store, watchdog=Watchdog(0.5, on_stall, clock=HungClock()))
    worker = threading.Thread(target=lambda: pytest.raises(Exception, runner.run), daemon=True)  # noqa: B017
    worker.start()
    worker.join(timeout=40)
    assert stalled_at and outcome["state"] == "off" and not rig.shaker.driven
    assert outcome["phase"].startswith("acquiring point")
    records = [json.loads(line) for line in store.journal_path.read_text().splitlines() if line.strip()]
    stalls = [r for r in records if r["event"] == "failed" and r["reason"].startswith("watchdog")]
    assert stalls and stalls[0]["shaker_state"] == "off" and "no progress for" in stalls[0]["reason"]


@pytest.mark.timeout(60)
def test_the_generator_is_said_off_only_once_it_answers_so():
    from labflux.drivers.emulators.base import TcpServer
    from labflux.drivers.emulators.generator import GeneratorEmulator
    from labflux.drivers.generator import ScpiGenerator
    from labflux.drivers.transport import open_transport

    emulator = GeneratorEmulator(model="33522B")
    server = TcpServer(emulator)
    server.start()
    try:
        gen = ScpiGenerator(open_transport(server.url, timeout_s=2.0), channel=1)
        gen.identify()
        gen.prepare(50.0, 1.0)
        gen.output(True)
        assert emulator.state.output
        held = threading.Event()
        done = threading.Event()

        def stalled_exchange():  # another thread holds the link, as a hung query would
            with gen.transport.exchange():
                held.set()
                done.wait(10)

        threading.Thread(target=stalled_exchange, daemon=True).start()
        held.wait(5)
        assert gen.emergency_off(confirm_wait_s=0.5) == "unknown"  # sent, but not confirmed
        for _ in range(6000):  # until the emulator has handled them (was a 0.2 s sleep, then the assert)
            if not emulator.state.output:
                break
            time.sleep(0.01)
        assert not emulator.state.output  # the bytes did reach the generator
        done.set()
        assert gen.emergency_off(confirm_wait_s=2.0) == "off"  # now confirmed by OUTP?
        gen.transport.close()
    finally:
        server.close()
