"""A run's log, in its folder, and the command that is told when it needs someone.

``run.log`` has every message of the run (settle reports, repeats, operator steps, warnings of
the Γ loop, faults, how it ended), each with its UTC time and the rig clock's; its level is
``--log-level``. Warnings and errors also go into the journal as ``log`` records, so the
journal (the run's record) carries the same events. ``--notify CMD`` runs ``CMD RUN_DIR STATUS``
when the run finishes, stops, or waits for the operator.
"""

from __future__ import annotations

import datetime as _dt
import logging
import shlex
import subprocess
from pathlib import Path

from labflux.store.contract import RUN_LOG_NAME
from labflux.store.records import Event

LEVELS = ("debug", "info", "warning", "error")
log = logging.getLogger("labflux.run")
notify_log = logging.getLogger("labflux.notify")


class _RigTime(logging.Filter):
    """Adds the UTC time and the rig clock's time to every record."""

    def __init__(self, clock):
        super().__init__()
        self.clock = clock

    def filter(self, record: logging.LogRecord) -> bool:
        record.utc = _dt.datetime.fromtimestamp(record.created, _dt.timezone.utc).isoformat(timespec="milliseconds")
        try:
            record.rig_t_s = float(self.clock.now())
        except Exception:  # noqa: BLE001 - a clock that cannot be read must not stop the log
            record.rig_t_s = float("nan")
        return True


class _JournalHandler(logging.Handler):
    """Warnings and errors as journal records (``event: "log"``), except the run's own
    narrative (``labflux.run``), whose facts the journal has as events already."""

    def __init__(self, store):
        super().__init__(logging.WARNING)
        self.store = store
        self._inside = False

    def emit(self, record: logging.LogRecord) -> None:
        # no record of a failing journal write, nor of the run's story, nor of a notice's channel
        # (run.log has those; a channel's answer may come after the journal's last word)
        if self._inside or record.name in (log.name, notify_log.name):
            return
        self._inside = True
        try:
            self.store.journal(
                Event.LOG,
                level=record.levelname.lower(),
                logger=record.name,
                message=record.getMessage(),
                rig_t_s=getattr(record, "rig_t_s", None),
            )
        except Exception:  # noqa: BLE001 - the run's own handling reports storage faults
            pass
        finally:
            self._inside = False


class RunLog:
    """Attach ``run.log`` (and the journal's log records) to the ``labflux`` loggers for one run."""

    def __init__(self, store, clock, level: str = "info"):
        if level not in LEVELS:
            raise ValueError(f"log level {level!r} is not one of {', '.join(LEVELS)}")
        self.logger = logging.getLogger("labflux")
        self._old_level = self.logger.level
        self.logger.setLevel(min(self.logger.getEffectiveLevel(), getattr(logging, level.upper())))
        self.file = logging.FileHandler(Path(store.run_dir) / RUN_LOG_NAME, encoding="utf-8")
        self.file.setLevel(getattr(logging, level.upper()))
        self.file.setFormatter(
            logging.Formatter("%(utc)s  rig %(rig_t_s)10.2f s  %(levelname)-7s %(name)s: %(message)s")
        )
        self.journal = _JournalHandler(store)
        self._filter = _RigTime(clock)
        for handler in (self.file, self.journal):
            handler.addFilter(self._filter)
            self.logger.addHandler(handler)

    def close(self) -> None:
        for handler in (self.file, self.journal):
            self.logger.removeHandler(handler)
        self.file.close()
        self.logger.setLevel(self._old_level)


class Notifier:
    """``--notify CMD``: runs ``CMD RUN_DIR STATUS`` (a local command: a mail, a chat message, a
    lamp) when the run finishes, stops on a fault, is interrupted, or waits for the operator.
    A command that fails or hangs (30 s) is logged as a warning and never changes the run."""

    TIMEOUT_S = 30.0

    def __init__(self, command: str | None):
        self.argv = shlex.split(command) if command else []
        self.run_dir: Path | None = None

    def __call__(self, status: str) -> None:
        if not self.argv or self.run_dir is None:
            return
        try:
            done = subprocess.run(
                [*self.argv, str(self.run_dir), status],
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                timeout=self.TIMEOUT_S,
            )
        except (OSError, subprocess.SubprocessError) as exc:
            notify_log.warning("--notify %s %s: could not run it: %s", shlex.join(self.argv), status, exc)
            return
        if done.returncode != 0:
            notify_log.warning(
                "--notify %s %s: exit status %d%s",
                shlex.join(self.argv),
                status,
                done.returncode,
                f" ({done.stderr.strip().splitlines()[-1]})" if done.stderr.strip() else "",
            )
