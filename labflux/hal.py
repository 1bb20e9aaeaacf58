"""The roles the planner and runner know: Balance, Shaker, Accelerometers, Clock, Operator,
Rig, and the operator steps a plan hands to the Operator.

Nothing above this module imports a driver or the simulator. Readings are frozen
dataclasses in SI units; times are seconds on the rig's own clock (virtual on the simulated
rig, monotonic on hardware).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class MassReading:
    """One balance reading: rig time, mass on the pan (after tare), stability flag."""

    t_s: float
    mass_kg: float
    stable: bool


@dataclass(frozen=True)
class MassBlock:
    """Consecutive balance readings, as arrays of equal length (a chunk of a stream)."""

    t_s: np.ndarray
    mass_kg: np.ndarray
    stable: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(frozen=True)
class StreamTiming:
    """How a balance stream's lines came, against the balance's own cadence (a hardware
    balance: ``drivers.cadence``): each line is dated by its slot on the balance's line grid,
    so late or bursting arrivals do not bend m(t); this says what was seen, for the timing
    gate (``labflux.analysis.quality.timing_findings``)."""

    rate_hz: float  #: the configured output rate (the rig file's ``rate_hz``)
    measured_rate_hz: float  #: the rate the earliest arrivals show (the grid's, drift corrected)
    n_lines: int  #: lines received
    n_lost: int  #: slots of the grid with no line (lost, or merged into another)
    n_late: int  #: lines that arrived more than a line period after their slot (in bursts)
    longest_gap_periods: float  #: the longest silence between two arrivals, in line periods
    latest_periods: float  #: how late the latest line came after its slot, in line periods
    #: how far the grid had to move lines already dated (the arrivals came earlier than the
    #: grid allowed: a rate or a burst the dating window could not see), in line periods
    regrid_periods: float = 0.0
    #: the measured rate was outside what the dating follows: the grid kept the nearest it may
    rate_clamped: bool = False

    @property
    def n_slots(self) -> int:
        return self.n_lines + self.n_lost

    @property
    def lost_fraction(self) -> float:
        return self.n_lost / self.n_slots if self.n_slots else 0.0

    @property
    def drift_fraction(self) -> float:
        return self.measured_rate_hz / self.rate_hz - 1.0 if self.rate_hz > 0 else 0.0


@dataclass(frozen=True)
class VibrationReading:
    """The vessel's vibration as the two rim accelerometers see it.

    ``gamma_a``/``gamma_b``: peak acceleration of the fundamental over g on each sensor;
    ``phase_deg_b``: phase of sensor b relative to sensor a.
    """

    t_s: float
    frequency_hz: float
    gamma_a: float
    gamma_b: float
    phase_deg_b: float = 0.0

    @property
    def gamma_mean(self) -> float:
        return 0.5 * (self.gamma_a + self.gamma_b)


@dataclass(frozen=True)
class SettleCriteria:
    """When Γ counts as settled: both sensors within ``tolerance_db`` for ``hold_s``; not
    settled after ``timeout_s`` of rig time and at least ``min_updates`` loop updates (a client
    starved of the CPU, as over emulators sped up on a busy machine, looks that often first)."""

    tolerance_db: float = 0.1
    hold_s: float = 1.0
    timeout_s: float = 30.0
    poll_s: float = 0.2
    min_updates: int = 0


#: loop updates a settle makes over emulators before its timeout may fail it (``SettleCriteria``)
SERVED_CLOCK_SETTLE_UPDATES = 40


def settle_update_floor(clock) -> int:
    """``SettleCriteria.min_updates`` for a loop on ``clock``: over emulators sped up on a busy
    machine a timeout's rig seconds pass in a few loop updates, so the loop looks
    ``SERVED_CLOCK_SETTLE_UPDATES`` times first; on a real rig's clock, 0. An emulated world's
    clock says so with ``emulated_world``: the served one (a run in another process) and the
    governed one a run in the emulators' own process reads (which stands still only while the
    whole process is held up, not while its threads share the CPU, so each of the loop's
    exchanges still costs rig time). The run's settles and ``instrument shaker set`` take it."""
    return SERVED_CLOCK_SETTLE_UPDATES if getattr(clock, "emulated_world", False) else 0


@dataclass(frozen=True)
class SettleReport:
    """How the shaker reached its set-point."""

    settled: bool
    elapsed_s: float
    gamma_a: float
    gamma_b: float


@dataclass(frozen=True)
class SetupSI:
    """A setup (hole plate and grains) in SI units, as the rig and the data files see it."""

    index: int
    name: str
    hole_diameter_m: float
    grain_diameter_m: float
    bulk_density_kg_m3: float
    particle_density_kg_m3: float


#: What an operator step can be: the first setup, a change of plate or grains, a refill of the
#: vessel, emptying the collector, looking at the rig after a repeat failed a quality gate; and
#: the calibration checks before a hardware run (``labflux.backends.calibration_checks``): the
#: check weight put on the balance and taken off, the accelerometers mounted on the reference
#: exciter and back on the rim.
OPERATOR_STEP_KINDS = (
    "prepare",
    "change_setup",
    "refill",
    "empty_collector",
    "inspect",
    "check_weight_on",
    "check_weight_off",
    "back_to_back_on",
    "back_to_back_off",
)


@dataclass(frozen=True)
class OperatorStep:
    """Something a person does with the shaker off (done at once by a simulated rig).

    ``setup`` is the setup fitted after the step; ``fill_to_layers`` (when set) is the bed
    depth to fill the vessel to; ``empty_collector`` says the collector is emptied too;
    ``check`` is what a calibration check's step puts in place.
    """

    kind: str  #: one of ``OPERATOR_STEP_KINDS``
    message: str
    setup: SetupSI
    fill_to_layers: float | None = None
    empty_collector: bool = False
    #: a calibration check's parameters (SI): ``{"mass_kg": ...}`` for the check weight,
    #: ``{"frequency_hz": ..., "gamma": ...}`` for the reference exciter
    check: dict | None = None

    def __post_init__(self):
        if self.kind not in OPERATOR_STEP_KINDS:
            raise ValueError(f"operator step kind {self.kind!r} is not one of {OPERATOR_STEP_KINDS}")

    @property
    def fits_setup(self) -> bool:
        """Whether the step fits a (new) hole plate or grains."""
        return self.kind in ("prepare", "change_setup")

    @property
    def empties_collector(self) -> bool:
        return self.kind == "empty_collector" or self.empty_collector

    def to_dict(self) -> dict:
        """JSON-ready (the emulated rig receives steps over a socket)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> OperatorStep:
        """From ``to_dict``'s form; a setup's ``index`` and ``name`` and the ``message`` may be
        left out (they are for people, not for what the step does)."""
        fields = {"message": "", **data}
        fields["setup"] = SetupSI(**{"index": 0, "name": "", **fields["setup"]})
        return cls(**fields)


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds on the rig's clock."""

    def sleep(self, duration_s: float) -> None:
        """Let ``duration_s`` of rig time pass."""


@runtime_checkable
class Balance(Protocol):
    rate_hz: float
    capacity_kg: float
    readability_kg: float

    def read(self) -> MassReading:
        """The current reading, stable or not."""

    def tare(self) -> None:
        """Tare now (not waiting for stability: grains keep landing)."""

    def stream(self, duration_s: float, chunk_s: float = 1.0) -> Iterator[MassBlock]:
        """Readings at ``rate_hz`` for ``duration_s``, yielded in chunks of about ``chunk_s``.

        Raises ``BalanceOverload``/``BalanceUnderload`` or another ``RigFault``.
        """

    # optional: ``tare_weight_kg() -> float``, the tare weight the balance holds now (MT-SICS
    # ``TA``): a resume's world check then compares the raw reading with the run's raw reading
    # optional: ``stream_timing: StreamTiming | None``, how the last stream's lines came against
    # the balance's cadence (hardware balances); the timing gate reads it after each repeat


@runtime_checkable
class Accelerometers(Protocol):
    def read(self) -> VibrationReading:
        """Γ of the fundamental on both sensors now."""


@runtime_checkable
class Shaker(Protocol):
    def drive(self, frequency_hz: float, gamma: float) -> None:
        """Start (or retarget) closed-loop drive towards Γ at f; checks the envelope first."""

    def wait_settled(self, criteria: SettleCriteria) -> SettleReport:
        """Block until Γ is settled on both sensors; raises ``ShakerFault`` on timeout."""

    def stop(self) -> None:
        """Ramp the drive down to zero and switch the output off. Safe to call at any time."""

    @property
    def driven(self) -> bool:
        """Whether the output is on."""


@runtime_checkable
class Operator(Protocol):
    #: how the run's progress names who does the steps ("operator", or "operator (done by
    #: the simulated rig)")
    label: str
    #: a person must act (a console prompt): the run tells ``--notify`` it is waiting.
    #: Operators that act at once (simulated, emulated) say False.
    waits_for_person: bool

    def perform(self, step: OperatorStep) -> None:
        """Carry out an operator step (refill, empty the collector, change plate or grains).

        On hardware: a prompt that waits for the person. On the simulated rig: done at once.
        An operator that ``waits_for_person`` is called ``perform(step, door)``: the run's
        ``labflux.store.confirm.ConfirmationDoor``, through which the step may be confirmed
        elsewhere (the run's web page); whichever confirmation comes first counts.
        """


class RigState(Protocol):
    """What a backend keeps between repeats beyond the instruments (the SimWorld)."""

    def seed_repeat(self, key: tuple[int, ...]) -> None: ...

    def snapshot(self) -> dict: ...

    def restore(self, state: dict) -> None: ...


@dataclass(frozen=True)
class Recovery:
    """What a rig did about a fault (``Rig.recover``) and what the run should do next.

    ``action``: "redo" (the links are back and the output confirmed off: redo the repeat),
    "skip_point" (the point's sensors failed; go on with the next point), or "stop".
    ``output_state``: the generator's output as confirmed: "off", "on" or "unknown".
    """

    action: str
    detail: str
    output_state: str = "unknown"

    REDO = "redo"
    SKIP_POINT = "skip_point"
    STOP = "stop"


@dataclass
class Rig:
    """The instruments of one rig, bundled; ``backend`` is "sim" or "hardware".

    ``state`` is the simulated world (reseeded per repeat, snapshotted for resume); hardware
    rigs have none. ``closers`` are called by ``close`` after the shaker is stopped.
    """

    balance: Balance
    shaker: Shaker
    accelerometers: Accelerometers
    clock: Clock
    operator: Operator
    backend: str
    description: dict = field(default_factory=dict)
    state: RigState | None = None
    closers: list = field(default_factory=list)
    #: Seconds of rig time per balance chunk: each chunk is written and flushed as it arrives.
    stream_chunk_s: float = 1.0
    #: Wall seconds a chunk may wait before it is written to the ``.csv.part`` (``RepeatWriter``):
    #: 0 writes and flushes each as it arrives (hardware: the live view reads it; a crash keeps
    #: it); the unpaced simulated rig holds them (a repeat takes milliseconds there).
    chunk_flush_after_s: float = 0.0
    #: fsync each finished repeat (hardware: data that cannot be taken again).
    durable: bool = True
    #: Output off over a path that does not wait on a stalled exchange (the watchdog's):
    #: returns "off" only when the instrument confirmed it, else "unknown".
    emergency_off: Callable[[], str] | None = None
    #: Wall seconds without progress after which the watchdog stops the run (None: no watchdog,
    #: as on the simulated rig, where a DEM scene may compute for minutes).
    watchdog_s: float | None = None
    #: ``fault -> Recovery``: the backend's recovery policy (hardware: reconnect with back-off);
    #: None (the simulated rig): every fault stops the run.
    recoverer: Callable[[BaseException, int], Recovery] | None = None
    #: The manifest's ``calibrations`` block: the certificates in force and the checks made
    #: before the run (``labflux.calibration``); None on a rig with nothing calibrated (simulated).
    calibrations: dict | None = None
    #: ``(run_dir, at_least_s) -> handle``: starts the shaker's guardian (``labflux.safety.guardian``),
    #: a process that switches the output off when this one dies with it on (its heartbeat stale
    #: after at least ``at_least_s``); the handle has ``pid``, ``beat(phase)``, ``pause(phase)`` and
    #: ``end(output)``. None: no guardian (the simulated rig).
    start_guardian: Callable[[Any, float], Any] | None = None

    def recover(self, fault: BaseException, attempt: int = 1) -> Recovery:
        """Try to recover from ``fault``, the ``attempt``-th abandoned try of the repeat in
        progress (the runner has set it aside)."""
        if self.recoverer is None:
            return Recovery(Recovery.STOP, "this rig has no recovery policy")
        return self.recoverer(fault, attempt)

    def seed_repeat(self, key: tuple[int, ...]) -> None:
        """Simulated rig: reseed all noise from ``key`` (seed, point, repeat). Hardware: no-op."""
        if self.state is not None:
            self.state.seed_repeat(key)

    def snapshot(self) -> dict:
        """State to restore on resume (simulated rig: the SimWorld). Hardware: empty."""
        return self.state.snapshot() if self.state is not None else {}

    def restore(self, state: dict) -> None:
        if self.state is not None and state:
            self.state.restore(state)

    def close(self) -> None:
        """Leave the rig safe: shaker stopped (ramped down, output off), then ports closed."""
        try:
            self.shaker.stop()
        finally:
            for close in self.closers:
                close()
