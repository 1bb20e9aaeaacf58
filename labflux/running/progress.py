"""Progress of a run: point, repeat, ETA and the latest Φ, on the terminal (stderr).

The bar counts lab time (``labflux.protocol.labtime``: acquiring + settling + taring +
operator steps) against the plan's estimate, as ``labflux watch`` does, and reaches 100 % when
the run is complete; its ETA is ``labtime.eta``'s, the one ``labflux watch`` and the web show
(operator steps count only where a person does them).
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, Progress, ProgressColumn, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Column
from rich.text import Text

from labflux.protocol import labtime
from labflux.protocol.plan import Plan


class NullProgress:
    def start(
        self,
        plan: Plan,
        done_lab_s: float = 0.0,
        done: labtime.Done | None = None,
        operator_spends_rig_time: bool = True,
    ) -> None: ...
    def repeat_started(self, point, repeat: int) -> None: ...
    def advance(self, lab_s: float) -> None: ...
    def step_finished(self, record) -> None:
        """A repeat's step journaled (``RepeatRecord``, or ``SkippedRepeat``): what the plan
        counted for it is no longer left (its lab time came with ``advance``)."""

    def operator_step_done(self, kind: str) -> None:
        """An operator step of the plan done: its lab time, as ``labtime`` counts it."""
        self.advance(labtime.operator_step_s(kind))

    def repeat_done(self, point, repeat: int, flux_kg_s: float) -> None: ...
    def plan_extended(self, plan: Plan) -> None: ...
    def run_complete(self) -> None: ...
    def note(self, message: str) -> None: ...
    def status(self, message: str) -> None: ...
    def stop(self) -> None: ...


class _EtaColumn(ProgressColumn):
    """``ETA h:mm:ss`` from ``labtime.eta`` (rich's own estimate would count the operator
    steps' planned minutes as time spent)."""

    def __init__(self, progress: RichProgress):
        super().__init__(table_column=Column(no_wrap=True, min_width=len("ETA 0:00:00")))
        self.shown = progress

    def render(self, task) -> Text:
        left = self.shown.eta().wall_left_s
        if left is None:
            return Text("ETA -:--:--", style="progress.remaining")
        h, rem = divmod(int(round(left)), 3600)
        m, s = divmod(rem, 60)
        return Text(f"ETA {h}:{m:02d}:{s:02d}", style="progress.remaining")


class RichProgress(NullProgress):
    """A bar over the run's lab time with ETA; the line names point, repeat and last Φ."""

    def __init__(self, console=None):
        self.console = console or Console(stderr=True)
        self._progress: Progress | None = None
        self._task: TaskID | None = None
        self._last_flux = ""
        self._where = ""
        self._status = ""
        self._done = labtime.Done()  #: the finished steps (lab time as it happened, the plan's count)
        self._start = labtime.Done()  #: as they stood when this attempt started
        self._step_s = 0.0  #: lab time of the step under way (its acquisition so far)
        self._spends = True
        self._t0 = time.monotonic()

    def start(
        self,
        plan: Plan,
        done_lab_s: float = 0.0,
        done: labtime.Done | None = None,
        operator_spends_rig_time: bool = True,
    ) -> None:
        self.plan = plan
        before = done or labtime.Done()
        self._done = labtime.Done(float(done_lab_s), before.operator_s, before.planned_s)
        self._start = labtime.Done(self._done.lab_s, self._done.operator_s, self._done.planned_s)
        self._spends = bool(operator_spends_rig_time)
        self._t0 = time.monotonic()
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f}%"),
            TimeElapsedColumn(table_column=Column(no_wrap=True, min_width=len("0:00:00"))),
            _EtaColumn(self),
            console=self.console,
            transient=False,
            refresh_per_second=4,
        )
        self._progress.start()
        # lab seconds, not a count: rich keeps ``completed`` as a float whatever its annotation says
        self._task = self._progress.add_task("starting", total=plan.duration_s, completed=self._done.lab_s)  # type: ignore[arg-type]

    def eta(self) -> labtime.Eta:
        """What is left, as ``labflux watch`` and the web count it (``labtime.eta``)."""
        spent_lab_s = self._done.lab_s - self._start.lab_s
        spent_operator_s = self._done.operator_s - self._start.operator_s
        return labtime.eta(
            estimated_s=float(getattr(self.plan, "duration_s", 0.0)),
            estimated_operator_s=float(getattr(self.plan, "operator_total_s", 0.0)),
            done=self._done,
            in_progress_s=self._step_s,
            operator_spends_rig_time=self._spends,
            spent_rig_s=labtime.rig_spent_s(spent_lab_s, spent_operator_s, self._spends),
            wall_s=time.monotonic() - self._t0,
        )

    def _describe(self) -> None:
        status = f"\n  [dim]{self._status}[/dim]" if self._status else ""
        if self._progress is None or self._task is None:
            return
        self._progress.update(self._task, description=f"{self._where}{self._last_flux}{status}")

    def repeat_started(self, point, repeat: int) -> None:
        # numbered from 0, as in the file names (p000_r00) and the summary's point column
        last_point, last_repeat = len(self.plan.points) - 1, self.plan.repeats_of(point.index) - 1
        self._where = f"point {point.index} (of 0–{last_point}) repeat {repeat} (of 0–{last_repeat})"
        self._describe()

    def advance(self, lab_s: float) -> None:
        self._done.lab_s += lab_s
        self._step_s += lab_s
        if self._progress is not None and self._task is not None:
            self._progress.advance(self._task, lab_s)

    def step_finished(self, record) -> None:
        proto = self.plan.protocol
        self._done.planned_s += labtime.planned_step_s(record, proto.acquisition_s, proto.settle.hold_s)
        self._step_s = 0.0

    def operator_step_done(self, kind: str) -> None:
        step_s = labtime.operator_step_s(kind)
        self._done.operator_s += step_s
        self._done.planned_s += step_s
        self.advance(step_s)
        self._step_s = 0.0

    def plan_extended(self, plan: Plan) -> None:
        """An adaptive design added acquisitions: the bar runs to the end of what is planned now."""
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, total=plan.duration_s)

    def run_complete(self) -> None:
        """The run is complete: the bar stands at 100 % (its lab time is what happened, which
        the plan's estimate of each settle overstates)."""
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, total=self._done.lab_s, completed=self._done.lab_s)
            self._progress.refresh()

    def repeat_done(self, point, repeat: int, flux_kg_s: float) -> None:
        self._last_flux = f"  Φ = {flux_kg_s * 1e3:.3f} g/s"
        self._describe()

    def note(self, message: str) -> None:
        if self._progress is not None:
            self._progress.console.print(f"[dim]{message}[/dim]")

    def status(self, message: str) -> None:
        """A second line under the bar for work the bar does not measure (a DEM scene computing);
        an empty message clears it."""
        self._status = message
        if self._progress is not None:
            self._describe()

    def stop(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
