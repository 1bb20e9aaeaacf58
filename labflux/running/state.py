"""The run's mutable state, in one place: what the handlers of a run share (``RunState``), and
the attempt of a repeat being acquired (``Attempt``). Handlers take it as an argument; none
reads another handler's attributes."""

from __future__ import annotations

from dataclasses import dataclass, field

from labflux.protocol import labtime
from labflux.running.bed import BedDepth
from labflux.store.records import RepeatRecord
from labflux.store.writer import RepeatWriter


@dataclass
class Attempt:
    """A repeat's acquisition in progress: its m(t) being written, counted from ``t0_s`` (rig s)."""

    writer: RepeatWriter
    t0_s: float


@dataclass
class RunState:
    bed: BedDepth  #: the bed's depth as the run goes
    #: the finished repeats by (point, repeat): the summary, the design and the gates read these
    repeats: dict[tuple[int, int], RepeatRecord] = field(default_factory=dict)
    segment: int = 0  #: resumes before this attempt of the run
    first_new_step: int = 0  #: the first step this attempt does (0, or where a resume goes on)
    lab_done_s: float = 0.0  #: lab time of the steps finished before this attempt (resume)
    #: the steps finished before this attempt, as the ETA counts them (``labtime.Done``)
    done_before: labtime.Done = field(default_factory=labtime.Done)
    #: point → (step, repeats still to redo) of a point being redone whole after a resume
    pending_redos: dict[int, tuple[int, list[int]]] = field(default_factory=dict)
    skipped_points: dict[int, str] = field(default_factory=dict)  #: point → why its repeats are skipped
    #: (point, repeat) → how many times it failed a hard quality gate
    quality_failures: dict[tuple[int, int], int] = field(default_factory=dict)
    #: point → repeats the scatter gate set aside and acquired again (the journal's count, resumes included)
    scatter_redos: dict[int, int] = field(default_factory=dict)
    #: rig seconds the last repeats took, drive to last reading (the top-up plans with the longest)
    repeat_rig_s: list[float] = field(default_factory=list)
    #: the runner's last word to the shaker was drive (not stop): were it found off, something
    #: switched it off at once, without the ramp down (the Γ loop on a fault, or a recovery)
    commanded_on: bool = False
    attempt: Attempt | None = None  #: the repeat being acquired (None between repeats)
    #: how the shutdown left the output: "off" (confirmed) or "unknown"; None before one
    shutdown_state: str | None = None
    #: how the rig was left when the run stopped early, in words (only what was confirmed)
    shutdown_summary: str = ""
    #: why the shutdown could not confirm the output off ("" when it did, or said nothing)
    shutdown_error: str = ""
    #: the run's quality warnings at its end (flagged repeats and points, then the count)
    warnings: list[str] = field(default_factory=list)

    def finished_repeats_of(self, point: int) -> list[tuple[tuple[int, int], RepeatRecord]]:
        """The point's finished repeats, in repeat order."""
        return [(k, self.repeats[k]) for k in sorted(k for k in self.repeats if k[0] == point)]
