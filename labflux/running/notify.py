"""Telling people what a run needs: the next operator step due, a wait for a person, how it ended.

Two ways out, both optional and both never able to change the run: ``--notify CMD`` (a local
command, ``runlog.Notifier``: ``CMD RUN_DIR STATUS``) and the rig file's ``[notify] urls``,
channels a lab already reads (mail, Matrix, Slack, ntfy, an HTTP endpoint), sent through apprise
(an extra) on a thread of their own, so a slow or dead channel never holds the run. Each notice
is journaled (``notified``) with the rig time it went out; a channel that fails is a warning in
run.log and the journal.

``StepDueNotices`` sends "operator step due in N min" when the plan says the next operator step
is ``[notify] step_due_min`` minutes of rig time away, counting from the rig's clock at the step
the run is at (the plan's lab time between the two, less what the current step has taken).
"""

from __future__ import annotations

import bisect
import logging
import math
import queue
import threading
from collections.abc import Callable
from pathlib import Path

from labflux.errors import UserError
from labflux.hal import OperatorStep
from labflux.rigspec import NotifySpec
from labflux.running.runlog import Notifier, notify_log
from labflux.store.records import Notified


class Channels:
    """The ``[notify] urls``, each message sent on a background thread (one at a time, in order)."""

    SEND_TIMEOUT_S = 10.0

    def __init__(self, urls: list[str]):
        self.urls = list(urls)
        self._queue: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._apprise = None
        if not self.urls:
            return
        try:
            import apprise  # the channels' library: an extra, only when a rig file names channels
        except ImportError:
            raise UserError("[notify] urls need apprise: pip install 'labflux[notify]'") from None
        self._apprise = apprise.Apprise()
        for url in self.urls:
            if not self._apprise.add(url):
                raise UserError(f"[notify] urls: {url!r} is not a notification URL apprise knows")

    def send(self, title: str, body: str) -> None:
        if self._apprise is None:
            return
        if self._thread is None:  # started with the first notice: a run that tells nothing holds no thread
            self._thread = threading.Thread(target=self._work, name="labflux-notify", daemon=True)
            self._thread.start()
        self._queue.put((title, body))

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            title, body = item
            try:
                ok = self._apprise.notify(title=title, body=body)  # type: ignore[union-attr]
            except Exception as exc:  # noqa: BLE001 - a channel never stops the run
                ok = False
                notify_log.warning("[notify] %s: %s: %s", title, type(exc).__name__, exc)
            if not ok:
                notify_log.warning("[notify] %s: not delivered by every channel (%d configured)", title, len(self.urls))

    def close(self, wait_s: float = SEND_TIMEOUT_S) -> None:
        """The notices queued so far sent (waiting at most ``wait_s``), then the thread ends."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(wait_s)
            self._thread = None


class Notifications:
    """What a run tells people. Called as ``notify(status)`` (``waiting-for-operator``,
    ``complete``, ``failed``, ``interrupted``), as the runner always has; ``step_due`` for the
    next operator step; both journaled through ``journal`` once the run has a folder."""

    def __init__(self, command: str | None, spec: NotifySpec | None = None):
        self.spec = spec or NotifySpec()
        self.command = Notifier(command)
        self.channels = Channels(self.spec.urls)
        self.run_dir: Path | None = None
        self.journal: Callable[..., None] | None = None  #: the store's journal, once the run has one
        self.clock_now: Callable[[], float] | None = None
        self._log_handler: logging.Handler | None = None

    def attach(self, run_dir: Path, journal: Callable[..., None], clock_now: Callable[[], float]) -> None:
        self.run_dir = Path(run_dir)
        self.command.run_dir = self.run_dir
        self.journal, self.clock_now = journal, clock_now

    @property
    def step_due_s(self) -> float:
        return self.spec.step_due_min * 60.0

    def _page(self) -> str:
        if not self.spec.page_url or self.run_dir is None:
            return ""
        return f"\nPage: {self.spec.page_url.rstrip('/')}/runs/{self.run_dir.name}"

    def _send(self, kind: str, title: str, body: str, journaled: bool = True, **fields) -> None:
        run = self.run_dir.name if self.run_dir is not None else "labflux"
        self.channels.send(f"labflux {run}: {title}", body + self._page())
        if journaled and self.journal is not None:
            now = self.clock_now() if self.clock_now is not None else None
            record = Notified(kind, f"{title}: {body}", rig_t_s=now, **fields)
            try:
                self.journal(record.EVENT, **record.fields())
            except Exception as exc:  # noqa: BLE001 - a notice never stops the run
                notify_log.warning("notice not journaled: %s", exc)

    def __call__(self, status: str, detail: str = "") -> None:
        self.command(status)
        words = {
            "waiting-for-operator": "waits for a person",
            "complete": "complete",
            "failed": "stopped by a fault",
            "interrupted": "stopped",
        }.get(status, status)
        # the run's end is told, not journaled: the journal's last word is how the run ended
        during = status == "waiting-for-operator"
        if self.channels.urls or (during and self.journal is not None):
            self._send(status, f"the run {words}", detail or f"run folder {self.run_dir}", journaled=during)

    def tell(self, title: str, body: str) -> None:
        """A notice of something beside a run's own story (a campaign's end), to the channels only."""
        self._send("told", title, body, journaled=False)

    def step_due(self, index: int, step: OperatorStep, due_in_s: float) -> None:
        minutes = max(due_in_s, 0.0) / 60.0
        self._send(
            "step_due",
            f"operator step due in {minutes:.0f} min",
            f"{step.message} (step {index}, in about {minutes:.1f} min of rig time)",
            step=index,
            due_in_s=round(due_in_s, 3),
        )

    def close(self) -> None:
        if self._log_handler is not None:
            logging.getLogger("labflux").removeHandler(self._log_handler)
            self._log_handler = None
        self.channels.close()

    def watch_logs(self) -> None:
        """The run's warnings of a quality flag, a recovered fault or a safety action, sent to the
        channels as they are logged (run.log and the journal have them already)."""
        if self.channels.urls and self._log_handler is None:
            self._log_handler = _WarningsToChannels(self)
            logging.getLogger("labflux").addHandler(self._log_handler)


class _WarningsToChannels(logging.Handler):
    LOGGERS = ("labflux.quality", "labflux.recovery", "labflux.safety", "labflux.watchdog")

    def __init__(self, notifications: Notifications):
        super().__init__(logging.WARNING)
        self.notifications = notifications

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith(self.LOGGERS):
            what = "a quality flag" if record.name == "labflux.quality" else "a fault or a safety action"
            self.notifications._send(record.levelname.lower(), what, record.getMessage(), journaled=False)


class NullNotifications(Notifications):
    def __init__(self) -> None:
        super().__init__(None, None)

    def __call__(self, status: str, detail: str = "") -> None:
        pass

    def step_due(self, index: int, step: OperatorStep, due_in_s: float) -> None:
        pass


class StepDueNotices:
    """The notice of each operator step ``lead_s`` of rig time before the plan reaches it: checked
    at every step and every chunk of readings (``tick``, a heartbeat listener)."""

    def __init__(self, plan, clock_now: Callable[[], float], notify: Notifications):
        self.plan, self.clock_now, self.notify = plan, clock_now, notify
        self.lead_s = notify.step_due_s
        self.notified: set[int] = set()
        self._step: int | None = None
        self._step_rig_s = 0.0
        self._operator_at: list[int] = []
        self._seen_steps = -1

    def _operator_steps(self) -> list[int]:
        if len(self.plan.steps) != self._seen_steps:  # an adaptive plan grows
            self._seen_steps = len(self.plan.steps)
            self._operator_at = [i for i, s in enumerate(self.plan.steps) if isinstance(s, OperatorStep)]
        return self._operator_at

    def at_step(self, index: int) -> None:
        self._step, self._step_rig_s = index, self.clock_now()
        self.tick()

    def tick(self) -> None:
        i = self._step
        starts = self.plan.step_start_s
        if i is None or self.lead_s <= 0 or len(starts) != len(self.plan.steps):
            return
        ops = self._operator_steps()
        k = bisect.bisect_right(ops, i)
        if k == len(ops) or ops[k] in self.notified:
            return
        j = ops[k]
        due_in_s = (starts[j] - starts[i]) - (self.clock_now() - self._step_rig_s)
        if math.isfinite(due_in_s) and due_in_s <= self.lead_s:
            self.notified.add(j)
            self.notify.step_due(j, self.plan.steps[j], due_in_s)
