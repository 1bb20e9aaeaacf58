"""The emulated rig's clock, served (``CLOCK?``) and read by the run; the emulators' time scale
said to hold or not; the runner plans a repeat as long as the last ones took on that clock."""

import time

import numpy as np
import pytest

from labflux.drivers.clock import ServedClock
from labflux.drivers.emulators.base import TcpServer
from labflux.drivers.emulators.rigclock import ClockService, ScaleMonitor
from labflux.drivers.errors import ProtocolError
from labflux.drivers.transport import open_transport


class FrozenClock:
    """A rig clock that stands at ``t_s`` (the world held up): a served clock must follow it,
    not the wall clock times the scale."""

    def __init__(self, t_s: float, time_scale: float = 25.0):
        self.t_s = t_s
        self.time_scale = time_scale

    def now(self) -> float:
        return self.t_s


@pytest.fixture
def served():
    made = []

    def serve(clock, monitor=None):
        monitor = monitor or ScaleMonitor(clock)
        server = TcpServer(ClockService(clock, monitor))
        server.start()
        link = open_transport(server.url, timeout_s=2.0)
        made.append((server, link))
        return link, monitor

    yield serve
    for server, link in made:
        link.close()
        server.close()


def test_the_run_reads_the_worlds_time_not_the_wall_clock_times_the_scale(served):
    world = FrozenClock(1000.0)
    link, _ = served(world)
    clock = ServedClock(link, time_scale=25.0, resync_s=3600.0)  # reads by hand below
    try:
        assert 1000.0 <= clock.now() < 5000.0  # from the world's 1000 s, not from 0
        world.t_s = 5000.0  # the world jumped: the next read follows it
        clock._sync()
        assert clock.now() >= 5000.0
        world.t_s = 10.0  # and the clock never goes back
        seen = clock.now()
        clock._sync()
        assert clock.now() >= seen
    finally:
        clock.close()


def test_an_emulator_held_up_past_its_tolerance_says_it_is_behind_in_what_it_serves(served):
    world = FrozenClock(50.0)
    monitor = ScaleMonitor(world)
    link, _ = served(world, monitor)
    assert link.query("CLOCK?").split()[2] == "HOLDING"
    monitor._late.append((time.monotonic(), 3.0))  # a 120 ms hold-up at × 25: three rig seconds
    t_s, scale, state, late = link.query("CLOCK?").split()
    assert (float(t_s), float(scale), state, float(late)) == (50.0, 25.0, "BEHIND", 3.0)
    clock = ServedClock(link, time_scale=25.0)
    try:
        assert not clock.holding and clock.late_rig_s == 3.0
    finally:
        clock.close()
    assert "cannot keep time × 25" in monitor.describe() and "smaller --time-scale" in monitor.describe()


def test_a_clock_port_that_answers_something_else_is_refused(served):
    class Garbled(ClockService):
        def handle(self, raw):
            return b"hello\r\n"

    world = FrozenClock(1.0)
    server = TcpServer(Garbled(world, ScaleMonitor(world)))
    server.start()
    link = open_transport(server.url, timeout_s=2.0)
    try:
        with pytest.raises(ProtocolError, match="CLOCK?"):
            ServedClock(link)
    finally:
        link.close()
        server.close()


def test_the_emulated_rigs_rig_file_names_its_clock_and_the_hardware_rig_reads_it(tmp_path):
    """A run in another process reads the clock over its port (here: the emulators withdrawn
    from this process's table, as another process sees them); a run in the same process reads
    the emulators' clock object itself."""
    from labflux.backends.hardware import build_hardware_rig
    from labflux.drivers.clock import in_process_clock, withdraw_in_process
    from labflux.sim.emulated_rig import EmulatedRig

    with EmulatedRig(time_scale=10.0) as emu:
        assert f'port = "{emu.urls["clock"]}"' in emu.rig_toml()
        assert in_process_clock(emu.urls["clock"]) is emu.clock
        rig = build_hardware_rig(emu.write_rig(tmp_path / "rig.toml"))
        try:
            assert rig.clock is emu.clock
        finally:
            rig.close()
        withdraw_in_process(emu.urls["clock"])
        rig = build_hardware_rig(emu.write_rig(tmp_path / "rig.toml"))
        try:
            assert isinstance(rig.clock, ServedClock) and rig.clock.time_scale == 10.0
            emu.clock.epoch -= 3600.0  # the world an hour further on: the rig's next read sees it
            rig.clock._sync()
            assert rig.clock.now() >= 10.0 * 3600.0
        finally:
            rig.close()
    assert in_process_clock(emu.urls["clock"]) is None


class SteppedWall:
    """time.monotonic() as a test moves it."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_governed_clock_stands_still_while_its_process_is_held_up(monkeypatch):
    from labflux.drivers.emulators import rigclock

    wall = SteppedWall()
    monkeypatch.setattr(rigclock.time, "monotonic", wall)
    clock = rigclock.GovernedClock(time_scale=25.0, hold_up_wall_s=0.010)
    readings = []
    for _ in range(100):  # read every 5 ms (the monitor's pace): the wall times 25
        wall.t += 0.005
        readings.append(clock.now())
    assert readings[-1] == pytest.approx(25.0 * 0.5)
    wall.t += 0.200  # the process descheduled for 200 ms: no reader ran
    after = clock.now()
    assert after == pytest.approx(readings[-1] + 25.0 * 0.010)  # the world moved on by the tolerance only
    assert clock.held_wall_s == pytest.approx(0.190)
    wall.t += 0.005
    assert clock.now() == pytest.approx(after + 25.0 * 0.005)  # and goes on at its scale
    assert readings == sorted(readings)


def test_a_balance_stream_on_a_governed_clock_sends_no_burst_after_a_hold_up(monkeypatch):
    """Lines are due in rig time: a world that stood still owes none; on the plain sped-up clock
    the same hold-up is made up in a burst of lines (what went wrong at x 25 on a busy machine)."""
    from labflux.drivers.clock import MonotonicClock
    from labflux.drivers.emulators.mtsics import MtSicsEmulator
    from labflux.drivers.emulators.rigclock import GovernedClock

    wall = SteppedWall()
    monkeypatch.setattr(time, "monotonic", wall)

    def lines_due_after_a_hold_up(clock) -> int:
        scale = MtSicsEmulator(clock=clock, mass_source=lambda: 0.0)
        scale.start_stream()
        scale.tick()  # the first line, at once
        wall.t += 0.005
        clock.now()
        wall.t += 0.500  # no thread read the clock for half a second: held up
        due = 0
        while scale.next_tick_s() <= 0 and due < 1000:
            scale.tick()
            due += 1
        return due

    assert lines_due_after_a_hold_up(GovernedClock(time_scale=25.0, hold_up_wall_s=0.010)) == 3  # (5 + 10) ms x 25
    assert lines_due_after_a_hold_up(MonotonicClock(25.0)) == 126  # 0.505 s x 25 = 12.6 rig s at 10 Hz


def test_a_late_stream_thread_sends_the_lines_it_owes_with_the_masses_they_had_when_due(monkeypatch):
    """Issue 34: a held-up emulator thread catches up with the lines it owes at the balance's
    cadence, each reporting the pan at its due time (the world's past state), not the mass now;
    and the emulated rig's pan answers for a past time from the world's states around it."""
    from labflux.drivers.clock import MonotonicClock
    from labflux.drivers.emulators.mtsics import MtSicsEmulator
    from labflux.drivers.mtsics import parse_weight
    from labflux.sim.emulated_rig import EmulatedRig

    wall = SteppedWall()
    monkeypatch.setattr(time, "monotonic", wall)
    clock = MonotonicClock(10.0)
    flux_kg_s = 5e-3

    def pan_at(t_s):
        return flux_kg_s * t_s

    balance = MtSicsEmulator(
        clock=clock, mass_source=lambda: pan_at(clock.now()), mass_at=pan_at, noise_kg=0.0, container_kg=0.0
    )
    balance.start_stream()
    balance.tick()
    wall.t += 0.3  # held up 3 rig s: 30 lines owed
    dues, masses = [], []
    while balance.next_tick_s() <= 0:
        dues.append(balance._next_line_at)
        masses.append(parse_weight(balance.tick().decode().strip()).mass_kg)
    assert len(dues) >= 29 and dues == pytest.approx(0.1 * np.arange(1, len(dues) + 1))  # owed, none skipped
    assert masses == pytest.approx([pan_at(t) for t in dues], abs=1e-5)  # each the pan when due
    assert masses[0] < pan_at(clock.now()) - 0.9 * flux_kg_s * 3  # not the mass now
    with EmulatedRig(time_scale=1.0) as emu:
        world = emu.world

        def advance_to(t_s):  # grains at a steady flux
            if t_s > world.t_s:
                world.collected_kg += flux_kg_s * (t_s - world.t_s)
                world.t_s = t_s

        monkeypatch.setattr(world, "advance_to", advance_to)
        t0 = world.t_s
        before = emu._pan_mass_at(t0 + 1.0)
        after = emu._pan_mass_at(t0 + 3.0)
        between = emu._pan_mass_at(t0 + 2.0)  # the world is at t0 + 3 now: the state then, interpolated
        assert before < between < after and between == pytest.approx(0.5 * (before + after))


def test_a_governed_world_waits_for_a_balance_stream_that_falls_behind(monkeypatch):
    """A stream thread that cannot keep its line rate (the CPU shared) holds the world to a
    couple of line periods past its next line; a stream nobody reads (its thread blocked for
    longer than PACE_STALL_WALL_S) does not stop the world."""
    from labflux.drivers.emulators import scale as scale_module
    from labflux.drivers.emulators.mtsics import MtSicsEmulator
    from labflux.drivers.emulators.rigclock import GovernedClock

    wall = SteppedWall()
    monkeypatch.setattr(time, "monotonic", wall)
    clock = GovernedClock(time_scale=50.0, hold_up_wall_s=1.0)
    balance = MtSicsEmulator(clock=clock, mass_source=lambda: 0.0)
    clock.add_pacer(balance.paced_until_rig_s)
    balance.start_stream()
    balance.tick()
    wall.t += 0.1  # 5 rig s later by the wall, but the stream sent no line since: 0.2 rig s past the next
    assert clock.now() == pytest.approx(0.1 + scale_module.PACE_LINES / balance.rate_hz)
    held = clock.now()
    balance.tick()
    wall.t += 0.001  # the world goes on from where it waited, at its scale (no jump to the new limit)
    assert clock.now() == pytest.approx(held + 0.05)
    wall.t += scale_module.PACE_STALL_WALL_S + 0.01  # no line for longer: a blocked port, not a slow thread
    assert clock.now() > 5.0


def test_governed_rigs_shorten_the_switch_interval_until_the_last_is_closed():
    import sys

    from labflux.sim.emulated_rig import GOVERNED_SWITCH_INTERVAL_S, EmulatedRig

    before = sys.getswitchinterval()
    first, second = EmulatedRig(time_scale=25.0), EmulatedRig(time_scale=25.0)
    try:
        assert sys.getswitchinterval() == min(before, GOVERNED_SWITCH_INTERVAL_S)
        first.close()
        assert sys.getswitchinterval() == min(before, GOVERNED_SWITCH_INTERVAL_S)  # the second still serves
    finally:
        first.close()  # twice: no effect
        second.close()
    assert sys.getswitchinterval() == before
    with EmulatedRig(time_scale=25.0, governed=False):
        assert sys.getswitchinterval() == before  # labflux emulate's rig leaves it alone


def _read_held_up(monkeypatch, transport, every: int, hold_wall_s: float) -> list[int]:
    """The transport's stream reader sleeps ``hold_wall_s`` of wall time before every
    ``every``-th line (a run's reader thread starved of the CPU while the world's other
    threads run on); returns the count of its reads so far, in a list."""
    reads = [0]
    read_line = transport.read_line_unlocked

    def held_up(timeout_s=None):
        reads[0] += 1
        if reads[0] % every == 0:
            time.sleep(hold_wall_s)
        return read_line(timeout_s)

    monkeypatch.setattr(transport, "read_line_unlocked", held_up)
    return reads


@pytest.mark.timeout(60)
def test_a_governed_world_waits_for_the_reader_of_its_balance_stream(monkeypatch):
    """Issues 34/35: a run's reader thread starved of the CPU for 40 ms of wall time (2 rig s at
    x 50) while the world's other threads run on read the lines sent meanwhile late and in a
    burst, and the timing gate flagged the repeat (the suite beside four busy processes). A
    governed world waits for the stream's reader as for its sender: the lines arrive on the
    balance's cadence, none of the gaps the gate flags."""
    from labflux.analysis.quality import QualitySpec, timing_findings
    from labflux.drivers.emulators.scale import PACE_LINES
    from labflux.drivers.link import SerialSettings
    from labflux.drivers.mtsics import MtSicsBalance
    from labflux.drivers.transport import open_transport
    from labflux.sim.emulated_rig import EmulatedRig

    with EmulatedRig(time_scale=50.0, seed=3) as emu:
        settings = SerialSettings(baudrate=emu.balance_line.baudrate, xonxoff=True)
        with open_transport(emu.urls["balance"], settings, timeout_s=2.0) as transport:
            balance = MtSicsBalance(transport, clock=emu.clock, rate_hz=10.0)
            reads = _read_held_up(monkeypatch, transport, every=8, hold_wall_s=0.040)
            t_s = np.concatenate([block.t_s for block in balance.stream(6.0)])
            timing = balance.stream_timing
    assert reads[0] >= 50 and timing is not None and timing.n_lines >= 50  # 6 rig s at 10 lines a second
    # held up 6 times for 20 line periods each (before: the world ran on, a gap of 20 periods, or
    # the dating took the burst for a silence); the world waits PACE_LINES past the oldest unread
    # line, and the reader's own scheduling under load adds a few periods (5.7 at a load of 14),
    # not the gate's ten
    spec = QualitySpec()
    assert PACE_LINES < spec.timing_gap_periods / 2
    assert timing.longest_gap_periods < spec.timing_gap_periods, timing
    assert timing.n_lost == 0 and timing_findings(timing, spec) == []
    assert np.diff(t_s) == pytest.approx(0.1, abs=1e-6)  # dated on the cadence, every slot kept


@pytest.mark.timeout(60)
def test_a_balance_port_nobody_reads_does_not_hold_a_governed_world():
    """SBI's autoprint sends whether or not the host reads: a governed world waits a little for
    lines not yet read (``PACE_STALL_WALL_S``), then goes on without a reader."""
    from labflux.drivers.emulators.scale import PACE_STALL_WALL_S
    from labflux.drivers.link import SerialSettings
    from labflux.drivers.sbi import PRINT
    from labflux.drivers.transport import open_transport
    from labflux.sim.emulated_rig import EmulatedRig

    with EmulatedRig(time_scale=50.0, balance="sbi", sbi_print="auto") as emu:
        line = emu.balance_line
        settings = SerialSettings(baudrate=line.baudrate, bytesize=8, rtscts=True)
        with open_transport(emu.urls["balance"], settings, timeout_s=2.0) as transport:
            transport.write_line(PRINT)  # autoprint on, as the print key
            transport.read_line()  # it streams; from now on nobody reads the port
            t0 = emu.clock.now()
            while emu.clock.now() < t0 + 15.0:  # 150 lines, within the 4 kB a pty holds
                time.sleep(0.01)
            assert emu.balance._stream_sent >= 140  # they were sent, not read, and the world went on
            oldest = emu.servers[0].unread.oldest()  # (due rig s, wall s nobody read) of the oldest unread line
            assert oldest is not None and oldest[1] > PACE_STALL_WALL_S and oldest[0] < emu.clock.now() - 10.0


def test_a_pty_server_knows_which_stream_lines_its_client_has_not_read(monkeypatch):
    """What the governed world waits for: the due time of the oldest stream line written to the
    pty and not read yet, bytes still in flight to the tty counted as unread (FIONREAD alone
    does not count them: 1994 of 2000 lines looked read as soon as written on a quiet machine,
    4 of 2000 on a busy one; the kernel's worker decides), and how long the
    client has read nothing while lines waited (``PACE_STALL_WALL_S``: nobody reads)."""
    import fcntl
    import os
    import pty
    import select
    import struct
    import termios
    import tty

    from labflux.drivers.emulators import unread as unread_module

    wall = SteppedWall()
    monkeypatch.setattr(unread_module.time, "monotonic", wall)
    master, slave = pty.openpty()
    tty.setraw(slave)
    client = os.open(os.ttyname(slave), os.O_RDWR | os.O_NOCTTY)
    tty.setraw(client)
    unread = unread_module.UnreadLines()
    unread.attach(slave)
    line = b"S S      1.00 g\r\n"

    def read_all(n_bytes: int) -> None:
        got = 0
        while got < n_bytes and select.select([client], [], [], 5.0)[0]:
            got += len(os.read(client, 4096))
        assert got == n_bytes

    try:
        assert unread.oldest() is None
        for k in range(200):  # each line asked about as soon as written, in flight or not
            os.write(master, line)
            unread.wrote(len(line), due_s=0.1 * k)
            assert unread.oldest() == (pytest.approx(0.1 * k), 0.0), k
            read_all(len(line))
            assert unread.oldest() is None, k
        for k in range(3):
            os.write(master, line)
            unread.wrote(len(line), due_s=30.0 + k)
        os.write(master, b"A\r\n")  # a reply: bytes, no line due
        unread.wrote(3)
        while struct.unpack("i", fcntl.ioctl(client, termios.FIONREAD, b"\0\0\0\0"))[0] < 3 * len(line) + 3:
            select.select([client], [], [], 0.01)  # all in the tty's queue
        assert unread.oldest() == (30.0, 0.0)
        wall.t += 0.3  # the client reads nothing
        assert unread.oldest() == (30.0, pytest.approx(0.3))
        read_all(3 * len(line) + 3)
        assert unread.oldest() is None  # all read
        os.write(master, line)
        unread.wrote(len(line), due_s=40.0)
        unread.detach()  # the pty closes: nothing to wait for
        assert unread.oldest() is None
    finally:
        for fd in (client, master, slave):
            os.close(fd)


def test_a_settle_over_either_emulated_worlds_clock_makes_its_loop_updates_first(served):
    """The served clock (a run in another process) and the governed one (a run in the emulators'
    own process: tests, bench night) both ask a settle for SERVED_CLOCK_SETTLE_UPDATES loop
    updates before its rig-time timeout may fail it; a real rig's clock asks none. The governed
    clock asked none before: beside busy processes bench night's 60 Hz settle failed after one
    update (``tests/test_control.py``'s starved world)."""
    from labflux.drivers.clock import MonotonicClock
    from labflux.drivers.emulators.rigclock import GovernedClock
    from labflux.hal import SERVED_CLOCK_SETTLE_UPDATES, settle_update_floor
    from labflux.sim.clock import VirtualClock

    link, _ = served(FrozenClock(10.0))
    over_port = ServedClock(link, time_scale=25.0, resync_s=3600.0)
    try:
        assert settle_update_floor(over_port) == SERVED_CLOCK_SETTLE_UPDATES
    finally:
        over_port.close()
    assert settle_update_floor(GovernedClock(time_scale=50.0)) == SERVED_CLOCK_SETTLE_UPDATES
    assert settle_update_floor(MonotonicClock(1.0)) == 0  # a real rig
    assert settle_update_floor(VirtualClock()) == 0  # the simulated rig: nothing shares its time
