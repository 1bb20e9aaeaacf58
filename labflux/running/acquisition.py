"""One repeat's acquisition, the handler of an ``AcquireStep``: settle and tare, stream, then fit,
gate and record, each a method returning what the next needs.

A repeat's m(t) is written beside its place, journaled, then put in place: a file in place is a
journaled repeat, which ``--resume`` never acquires again. A hard quality gate raises
``QualityFault`` before anything is journaled (``recovery`` sets the attempt aside).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labflux import physics
from labflux.analysis.flux import FluxFit, fit_flux
from labflux.hal import Rig, SettleCriteria, SettleReport, StreamTiming, settle_update_floor
from labflux.protocol import labtime
from labflux.protocol.plan import AcquireStep, Plan
from labflux.protocol.points import Point
from labflux.running.heartbeat import Heartbeat
from labflux.running.quality import QualityGates
from labflux.running.runlog import log
from labflux.running.state import Attempt, RunState
from labflux.running.world_check import tare_weight_kg
from labflux.store import RunStore, utc_now
from labflux.store.records import Event, RepeatRecord, finite_or_none
from labflux.store.writer import RepeatWriter


def settle_criteria(plan: Plan, rig: Rig) -> SettleCriteria:
    """The protocol's settle criteria for this rig."""
    settle = plan.protocol.settle
    return SettleCriteria(
        tolerance_db=settle.tolerance_db,
        hold_s=settle.hold_s,
        timeout_s=settle.timeout_s,
        # over emulators (a served rig clock) sped up on a busy machine, the timeout's rig
        # seconds passed in a few loop updates: the loop looks this often first
        min_updates=settle_update_floor(rig.clock),
    )


@dataclass(frozen=True)
class Settled:
    """The rig driven (or at rest) and the balance tared, ready to stream."""

    started_s: float  #: rig time the repeat began (before the drive)
    settle: SettleReport | None  #: None: the point is not vibrated
    start_utc: str  #: when acquiring began
    tare_kg: float | None = None  #: the balance's tare weight (None: it does not say its tare)


@dataclass(frozen=True)
class Streamed:
    """A repeat's m(t) as written, and what the stream measured on the way."""

    data: dict[str, np.ndarray]
    t0_s: float  #: the rig time m(t) counts from
    gamma_measured: float  #: the mean of the sensors' readings over the repeat (0.0: none taken)
    shown_s: float  #: lab time the progress display was told of while streaming
    #: how the balance's lines came against its cadence (a hardware balance's; None: not known)
    timing: StreamTiming | None = None


class Acquisition:
    """Acquires one repeat: ``acquire(i, step)`` → its ``RepeatRecord`` (journaled, files in place)."""

    def __init__(
        self,
        plan: Plan,
        rig: Rig,
        store: RunStore,
        state: RunState,
        gates: QualityGates,
        progress,
        heartbeat: Heartbeat,
    ):
        self.plan, self.rig, self.store, self.state = plan, rig, store, state
        self.gates, self.progress, self.heartbeat = gates, progress, heartbeat
        self.settle_criteria = settle_criteria(plan, rig)

    def acquire(self, i: int, step: AcquireStep, event: Event = Event.STEP_DONE) -> RepeatRecord:
        """Settle, tare, stream, fit, gate, store; journaled as ``event`` (``repeat_redone`` for a
        repeat of a point redone whole after a resume)."""
        point = self.plan.points[step.point]
        settled = self.settle_and_tare(point, step.repeat)
        writer, metadata = self.open_writer(point, step.repeat, settled.start_utc)
        streamed = self.stream(point, step.repeat, writer)
        record = self.fit_gate_record(i, point, step.repeat, settled, streamed, writer, metadata, event)
        log.info(
            "point %d repeat %d: Φ = %.4f ± %.4f g/s (%s)",
            point.index,
            step.repeat,
            record.flux_kg_s * 1e3,
            record.flux_stderr_kg_s * 1e3,
            writer.stem,
        )
        return record

    def settle_and_tare(self, point: Point, repeat: int) -> Settled:
        """The repeat's noise seeded, Γ driven to the point and settled (or the shaker stopped for
        a point at rest), the balance tared."""
        rig, state = self.rig, self.state
        rig.seed_repeat((self.plan.protocol.seed, point.index, repeat))
        started_s = rig.clock.now()
        self.progress.repeat_started(point, repeat)
        self.heartbeat.beat(f"settling point {point.index} repeat {repeat}")
        settle = None
        if point.vibrated:
            state.commanded_on = True
            rig.shaker.drive(point.frequency_hz, point.gamma)
            settle = rig.shaker.wait_settled(self.settle_criteria)
            log.info(
                "point %d repeat %d: Γ settled at %g in %.2f s (sensors %.4g, %.4g)",
                point.index,
                repeat,
                point.gamma,
                settle.elapsed_s,
                settle.gamma_a,
                settle.gamma_b,
            )
        else:
            if rig.shaker.driven:
                rig.shaker.stop()
            state.commanded_on = False
        rig.balance.tare()
        return Settled(started_s, settle, utc_now(), tare_weight_kg(rig.balance))

    def open_writer(self, point: Point, repeat: int, start_utc: str) -> tuple[RepeatWriter, dict]:
        """The repeat's m(t) writer, with the point's parameters and the bed's depth at its start
        as the files' metadata (returned too)."""
        rig, proto, bed = self.rig, self.plan.protocol, self.state.bed
        layer_kg = bed.layer_kg(point.setup)
        bed_start_kg = bed.now_kg()
        metadata = {
            **point.parameters(),
            "repeat": repeat,
            "seed": proto.seed,
            "start_utc": start_utc,
            "acquisition_s": proto.acquisition_s,
            "transient_s": proto.transient_s,
            "rate_hz": rig.balance.rate_hz,
            "backend": rig.backend,
            "bed_start_kg": finite_or_none(bed_start_kg),
            "bed_start_layers": finite_or_none(bed_start_kg / layer_kg),
            **self.store.mt_metadata(),  # the run's identity and the units: a copied file names its run
        }
        writer = self.store.repeat_writer(
            point.index, repeat, metadata, flush_after_s=getattr(rig, "chunk_flush_after_s", 0.0)
        )
        return writer, metadata

    def stream(self, point: Point, repeat: int, writer: RepeatWriter) -> Streamed:
        """The balance streamed for the protocol's acquisition into ``writer``; Γ read once a chunk
        and held over the chunk's samples (``gamma_t_s`` says when)."""
        rig, proto = self.rig, self.plan.protocol
        t0 = rig.clock.now()
        self.state.attempt = Attempt(writer, t0)
        gamma_sum, gamma_n, shown_s = 0.0, 0, 0.0
        phase = f"acquiring point {point.index} repeat {repeat}"
        vibrated, period_s = point.vibrated, 1.0 / rig.balance.rate_hz
        self.heartbeat.beat(phase)
        for block in rig.balance.stream(proto.acquisition_s, rig.stream_chunk_s):
            self.heartbeat.beat(phase)
            if vibrated:
                vib = rig.accelerometers.read()
                ga, gb, gt = vib.gamma_a, vib.gamma_b, vib.t_s - t0
                gamma_sum += vib.gamma_mean
                gamma_n += 1
            else:  # no reading is taken of a vessel at rest
                ga = gb = gt = float("nan")
            writer.append((block.t_s - t0).round(6), block.mass_kg, block.stable, ga, gb, round(gt, 6))
            chunk_s = float(block.t_s[-1] - block.t_s[0]) + period_s
            self.progress.advance(chunk_s)
            shown_s += chunk_s
        timing = getattr(rig.balance, "stream_timing", None)
        return Streamed(writer.arrays(), t0, gamma_sum / gamma_n if gamma_n else 0.0, shown_s, timing)

    def fit(self, point: Point, streamed: Streamed) -> FluxFit:
        setup = point.setup
        return fit_flux(
            streamed.data["t_s"],
            streamed.data["mass_kg"],
            self.plan.protocol.transient_s,
            grain_kg=physics.grain_mass_kg(setup.grain_diameter_m, setup.particle_density_kg_m3),
        )

    def fit_gate_record(
        self,
        i: int,
        point: Point,
        repeat: int,
        settled: Settled,
        streamed: Streamed,
        writer: RepeatWriter,
        metadata: dict,
        event: Event,
    ) -> RepeatRecord:
        """Fit Φ, apply the quality gates (a hard failure raises ``QualityFault``), count the grains
        out of the bed, then record: prepared beside its place, journaled, put in place."""
        state, bed, data = self.state, self.state.bed, streamed.data
        fit = self.fit(point, streamed)
        layer_kg = bed.layer_kg(point.setup)
        collected_kg = float(data["mass_kg"][-1]) if len(data["mass_kg"]) else 0.0
        ended_s = streamed.t0_s + float(data["t_s"][-1]) if len(data["t_s"]) else None
        findings = self.gates.gate_repeat(
            point, repeat, data, fit, bed.vessel_kg - collected_kg, bed.known_kg(), layer_kg, streamed.timing
        )
        bed_end_kg = bed.acquisition_done(collected_kg, fit.flux_kg_s, ended_s)
        if ended_s is not None:  # drive to the last reading (not the fit after it: wall time, scaled over emulators)
            state.repeat_rig_s = [*state.repeat_rig_s[-4:], ended_s - settled.started_s]
        record = RepeatRecord(
            step=i,
            point=point.index,
            repeat=repeat,
            flux_kg_s=fit.flux_kg_s,
            flux_stderr_kg_s=fit.stderr_kg_s,
            flux_random_walk_kg2_s=fit.random_walk_kg2_s,
            flux_white_noise_kg=fit.white_noise_kg,
            flux_outliers=fit.n_outliers,
            gamma_measured=streamed.gamma_measured if point.vibrated else None,
            settle_s=settled.settle.elapsed_s if settled.settle else None,
            n_samples=int(len(data["t_s"])),
            file=writer.stem,
            start_utc=settled.start_utc,
            bed_start_kg=metadata["bed_start_kg"],
            bed_end_kg=finite_or_none(bed_end_kg),
            bed_start_layers=metadata["bed_start_layers"],
            bed_end_layers=finite_or_none(bed_end_kg / layer_kg),
            quality="flagged" if findings else "ok",
            quality_notes=[f.text for f in findings],
            quality_gates=[f.gate for f in findings],
            collector_reading_kg=collected_kg,
            collector_raw_kg=collected_kg + settled.tare_kg if settled.tare_kg is not None else None,
            segment=state.segment,
        )
        self.keep(record, writer, streamed, event)
        self.gates.warn_findings(point.index, repeat, findings)
        self.progress.repeat_done(point, repeat, fit.flux_kg_s)
        return record

    def keep(self, record: RepeatRecord, writer: RepeatWriter, streamed: Streamed, event: Event) -> None:
        """The repeat's files prepared (the fit and the gates' verdict in their metadata), the
        record journaled with the bed's estimate and the rig's state, the files put in place."""
        rig, state = self.rig, self.state
        fields = record.fields()
        writer.prepare(
            durable=rig.durable,
            extra_metadata={
                **{k: fields[k] for k in _FIT_FIELDS},
                "gamma_measured": streamed.gamma_measured,
                **{k: fields[k] for k in _BED_FIELDS},
                **{k: fields[k] for k in _QUALITY_FIELDS},
            },
        )
        state.repeats[record.key] = record
        self.store.journal(event, sync=rig.durable, **fields, **state.bed.estimate().fields(), rig_state=rig.snapshot())
        writer.commit()
        state.attempt = None
        # the rest of the repeat's lab time (settle, tare), as ``labflux watch`` counts it from the record
        lab_s = labtime.repeat_s(self.plan.protocol.acquisition_s, float(record.settle_s or 0.0))
        self.progress.advance(lab_s - streamed.shown_s)
        self.progress.step_finished(record)


#: the record's fields an m(t) file's metadata carries, in this order, after the point's
_FIT_FIELDS = ("flux_kg_s", "flux_stderr_kg_s", "flux_random_walk_kg2_s", "flux_white_noise_kg", "flux_outliers")
_BED_FIELDS = ("bed_start_kg", "bed_end_kg", "bed_start_layers", "bed_end_layers")
_QUALITY_FIELDS = ("quality", "quality_notes", "quality_gates")
