"""From a protocol to a plan: points, the safety envelope, the schedule, the duration.

The planner follows the vessel's inventory and the collector's load (``inventory``) with a
flux model and inserts operator steps where an acquisition would take the bed outside its
allowed depth (20–90 layers by default) or the balance past its capacity. It refuses a point
outside the envelope, naming it, before anything is driven.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from labflux import physics
from labflux.errors import EnvelopeError, UserError
from labflux.flux_model import ContinuumFluxModel, FlowState, FluxModel
from labflux.hal import OperatorStep
from labflux.protocol import labtime
from labflux.protocol.design import AdaptiveDesign
from labflux.protocol.inventory import Inventory
from labflux.protocol.points import Point, setup_si
from labflux.protocol.spec import (
    AmplitudeSweep,
    FrequencyGammaSweep,
    ProtocolSpec,
    UnvibratedSweep,
    VmaxAdaptiveSweep,
    VmaxSweep,
    _values,
)
from labflux.rigspec import RigSpec
from labflux.store.records import RepeatRecord


@dataclass(frozen=True)
class AcquireStep:
    point: int
    repeat: int


@dataclass
class Plan:
    protocol: ProtocolSpec
    points: list[Point]
    steps: list = field(default_factory=list)
    #: each step's planned start [s of lab time from the run's start], index for index with steps
    step_start_s: list[float] = field(default_factory=list)
    duration_s: float = 0.0  #: estimated lab time (``labtime``: acquiring + settling + taring + operator steps)
    acquisition_total_s: float = 0.0
    operator_total_s: float = 0.0
    #: the vessel's inner diameter (grain layers ↔ kg for the bed's depth in the data)
    vessel_diameter_m: float = math.nan
    #: the rig's spec the plan was made for (the runner's inventory after a redone repeat)
    rig: RigSpec | None = None
    #: an adaptive sweep's design, None for a fixed plan
    design: AdaptiveDesign | None = None

    @property
    def adaptive(self) -> bool:
        return self.design is not None

    def extend(self, repeats: Mapping[tuple[int, int], RepeatRecord]) -> dict | None:
        """An adaptive plan's next acquisitions, from the repeats finished so far: appended to
        ``steps`` (and new points to ``points``); returns the decision as a journal record, or
        None when the design has finished (always None for a fixed plan)."""
        return self.design.extend(repeats) if self.design is not None else None

    def replay(self, decision: dict) -> None:
        """Apply a decision ``extend`` returned in an earlier attempt of the run (resume)."""
        if self.design is None:
            raise ValueError("a fixed plan has no decisions to replay")
        self.design.replay(decision)

    def repeats_of(self, point: int) -> int:
        """How many acquisitions of ``point`` the plan holds."""
        return sum(1 for s in self.steps if isinstance(s, AcquireStep) and s.point == point)

    @property
    def n_acquisitions(self) -> int:
        return sum(isinstance(s, AcquireStep) for s in self.steps)

    @property
    def operator_steps(self) -> list[OperatorStep]:
        return [s for s in self.steps if isinstance(s, OperatorStep)]


def expand_points(protocol: ProtocolSpec, rig: RigSpec) -> list[Point]:
    """Every (setup, drive) the protocol asks for, in order: setups outer, sweeps inner."""
    drives_by_setup: list[list[tuple[float, float]]] = [[] for _ in protocol.setups]
    for sweep in protocol.sweeps:
        targets = range(len(protocol.setups)) if sweep.setups is None else sweep.setups
        if isinstance(sweep, UnvibratedSweep):
            drives = [(0.0, 0.0)]
        elif isinstance(sweep, FrequencyGammaSweep):
            drives = []
            for gamma in sweep.gammas:
                if sweep.within_stroke and not isinstance(sweep.frequencies_hz, list):
                    freqs = sweep.frequencies_hz.values(start=rig.envelope.min_frequency_for_gamma_hz(gamma))
                else:
                    freqs = _values(sweep.frequencies_hz)
                drives += [(f, gamma) for f in freqs]
        elif isinstance(sweep, AmplitudeSweep):
            drives = [
                (physics.frequency_from_amplitude(a * 1e-3, sweep.gamma), sweep.gamma)
                for a in _values(sweep.amplitudes_mm)
            ]
        elif isinstance(sweep, VmaxSweep):
            drives = [(physics.frequency_from_vmax(v, g), g) for g in sweep.gammas for v in _values(sweep.vmax_m_s)]
        else:  # pragma: no cover - the spec's union is closed
            raise TypeError(sweep)
        for t in targets:
            drives_by_setup[t] += drives
    check_size(protocol, sum(len(d) for d in drives_by_setup))
    points: list[Point] = []
    for si, setup in enumerate(protocol.setups):
        s = setup_si(si, setup)
        for f, g in drives_by_setup[si]:
            points.append(Point(len(points), s, float(f), float(g)))
    return points


#: The most acquisitions (points × repeats) a protocol may ask for: 100,000 are 11 days of
#: 10 s acquisitions, more than any run; a larger protocol is refused before it is planned.
MAX_ACQUISITIONS = 100_000


def check_size(protocol: ProtocolSpec, n_points: int) -> None:
    """Refuse a protocol of more than ``MAX_ACQUISITIONS`` acquisitions, in one line."""
    n = n_points * protocol.repeats
    if n > MAX_ACQUISITIONS:
        raise UserError(
            f"protocol {protocol.name!r}: {n_points} points × {protocol.repeats} repeat{'s' if protocol.repeats != 1 else ''} = {n} acquisitions, "
            f"more than the {MAX_ACQUISITIONS} a protocol may hold; split it into several protocols"
        )


def check_envelope(points: list[Point], rig: RigSpec) -> None:
    """Raise ``EnvelopeError`` naming every point outside the envelope."""
    problems = []
    for p in points:
        why = rig.envelope.setup_problems(p.setup.hole_diameter_m, p.setup.grain_diameter_m)
        if p.vibrated:
            why += rig.envelope.drive_problems(p.frequency_hz, p.gamma)
        if why:
            problems.append(f"{p.describe()}: " + "; ".join(why))
    if problems:
        shown = problems[:8] + ([f"... and {len(problems) - 8} more"] if len(problems) > 8 else [])
        raise EnvelopeError(
            f"{len(problems)} point(s) outside the rig's safety envelope; nothing was driven:\n  " + "\n  ".join(shown)
        )


class Schedule:
    """Puts acquisitions into a plan in order, with the operator steps the inventory needs
    before them, and counts the lab time; ``make_plan`` fills it with a protocol's points, an
    adaptive design (``labflux.protocol.design``) adds to it as its run goes."""

    def __init__(self, plan: Plan, rig: RigSpec, flux_model: FluxModel):
        self.plan = plan
        self.flux_model = flux_model
        self.inventory = Inventory(rig)
        self.drive: tuple[float, float] | None = None  #: the (f, Γ) the shaker holds, None when off
        self._by_index: dict[int, int] = {}  #: a point's index → its position in plan.points

    @property
    def protocol(self) -> ProtocolSpec:
        return self.plan.protocol

    def _operator(self, step: OperatorStep | None) -> None:
        if step is None:
            return
        self.plan.step_start_s.append(self.plan.duration_s)
        self.plan.steps.append(step)
        dt = labtime.operator_step_s(step.kind)
        self.plan.operator_total_s += dt
        self.plan.duration_s += dt
        self.drive = None

    def flux_now(self, p: Point) -> float:
        s = p.setup
        return self.flux_model.mean_flux_kg_s(
            FlowState(
                s.hole_diameter_m,
                s.grain_diameter_m,
                s.bulk_density_kg_m3,
                p.frequency_hz,
                p.gamma,
                self.inventory.layers,
            )
        )

    def repeat_cost_s(self, p: Point) -> float:
        """Lab time of the next repeat of ``p`` from where the schedule stands (no operator step)."""
        settle_s = labtime.planned_settle_s(
            p.vibrated, (p.frequency_hz, p.gamma) != self.drive, self.protocol.settle.hold_s
        )
        return labtime.repeat_s(self.protocol.acquisition_s, settle_s)

    def add(self, p: Point, repeats: int, first_repeat: int = 0) -> Point:
        """``repeats`` acquisitions of ``p`` (numbered from ``first_repeat``), after the steps
        they need; returns the point with its predicted flux (also kept in ``plan.points``)."""
        proto, inventory = self.protocol, self.inventory
        self._operator(inventory.fit(p.setup))
        # each repeat is counted at the cost of the first (a new set-point's settle included)
        per_repeat_s = self.repeat_cost_s(p)
        self.drive = (p.frequency_hz, p.gamma) if p.vibrated else None
        flux = self.flux_now(p) if repeats <= 0 else math.nan  # else each repeat's, below
        for r in range(first_repeat, first_repeat + repeats):
            flux = self.flux_now(p)
            inventory.check_acquisition(p.describe(), flux, per_repeat_s, proto.acquisition_s)
            step = inventory.before_acquisition(flux, per_repeat_s)
            if step is not None:
                self._operator(step)
                flux = self.flux_now(p)
            self.plan.step_start_s.append(self.plan.duration_s)
            self.plan.steps.append(AcquireStep(p.index, r))
            inventory.drain(flux * per_repeat_s)
            self.plan.acquisition_total_s += proto.acquisition_s
            self.plan.duration_s += per_repeat_s
        placed = Point(p.index, p.setup, p.frequency_hz, p.gamma, predicted_flux_kg_s=flux)
        if p.index in self._by_index:  # the position in plan.points, not a search of it
            self.plan.points[self._by_index[p.index]] = placed
        else:
            self._by_index[p.index] = len(self.plan.points)
            self.plan.points.append(placed)
        return placed


def make_plan(protocol: ProtocolSpec, rig: RigSpec, flux_model: FluxModel | None = None) -> Plan:
    """Expand, check and schedule a protocol. Raises ``UserError`` when it cannot be run.

    ``flux_model`` (default: the continuum model, the paper's laws) predicts each point's flux,
    which the inventory follows and the lab-time estimate uses. A protocol with an adaptive
    sweep gets the design's first acquisitions; the design adds the rest as the run goes
    (``Plan.extend``).
    """
    flux_model = flux_model or ContinuumFluxModel()
    plan = Plan(protocol, [], vessel_diameter_m=rig.vessel.diameter_mm * 1e-3, rig=rig)
    schedule = Schedule(plan, rig, flux_model)
    if any(isinstance(s, VmaxAdaptiveSweep) for s in protocol.sweeps):
        plan.design = AdaptiveDesign(protocol, rig, schedule)
        plan.design.begin()
        return plan
    points = expand_points(protocol, rig)
    if not points:
        raise UserError(f"protocol {protocol.name!r} expands to no points")
    check_envelope(points, rig)
    for p in points:
        schedule.add(p, protocol.repeats)
    return plan
