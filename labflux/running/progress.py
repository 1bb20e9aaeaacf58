"""Progress of a run: point, repeat, ETA and the latest Φ, on the terminal (stderr).

The bar counts lab time (``labflux.protocol.labtime``: acquiring + settling + taring +
operator steps) against the plan's estimate, as ``labflux watch`` does.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from labflux.protocol.plan import Plan


class NullProgress:
    def start(self, plan: Plan, done_lab_s: float = 0.0) -> None: ...
    def repeat_started(self, point, repeat: int) -> None: ...
    def advance(self, lab_s: float) -> None: ...
    def repeat_done(self, point, repeat: int, flux_kg_s: float) -> None: ...
    def plan_extended(self, plan: Plan) -> None: ...
    def note(self, message: str) -> None: ...
    def status(self, message: str) -> None: ...
    def stop(self) -> None: ...


class RichProgress(NullProgress):
    """A bar over the run's lab time with ETA; the line names point, repeat and last Φ."""

    def __init__(self, console=None):
        self.console = console or Console(stderr=True)
        self._progress: Progress | None = None
        self._task: TaskID | None = None
        self._last_flux = ""
        self._where = ""
        self._status = ""

    def start(self, plan: Plan, done_lab_s: float = 0.0) -> None:
        self.plan = plan
        total, done = plan.duration_s, done_lab_s
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f}%"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=self.console,
            transient=False,
            refresh_per_second=4,
        )
        self._progress.start()
        # lab seconds, not a count: rich keeps ``completed`` as a float whatever its annotation says
        self._task = self._progress.add_task("starting", total=total, completed=done)  # type: ignore[arg-type]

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
        if self._progress is not None and self._task is not None:
            self._progress.advance(self._task, lab_s)

    def plan_extended(self, plan: Plan) -> None:
        """An adaptive design added acquisitions: the bar runs to the end of what is planned now."""
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, total=plan.duration_s)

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
