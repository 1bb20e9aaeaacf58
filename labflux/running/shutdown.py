"""Safe shutdown: whatever ends a run early (Ctrl-C, SIGTERM, a fault, any exception) the shaker
is ramped down and switched off first, then the files are closed, and the journal, manifest and
summary say how the run ended (only what was confirmed)."""

from __future__ import annotations

import signal
from contextlib import contextmanager

from labflux.errors import LabfluxError
from labflux.protocol.summary import summary_rows
from labflux.running.heartbeat import Heartbeat
from labflux.running.state import RunState
from labflux.store import utc_now
from labflux.store.records import RunStopped


class Shutdown:
    """Stops a run early (``__call__(exc)``): on a fault, Ctrl-C, or a stop asked from another
    process (the heartbeat's stop request)."""

    def __init__(self, plan, rig, store, state: RunState, heartbeat: Heartbeat):
        self.plan, self.rig, self.store, self.state, self.heartbeat = plan, rig, store, state, heartbeat

    def __call__(self, exc: BaseException) -> None:
        """Shaker down and off first, then files; record how the run ended."""
        was_driven, shaker_error = self._stop_shaker()
        if self.state.attempt is not None:
            self.state.attempt.writer.abort()
        interrupted = isinstance(exc, KeyboardInterrupt)
        reason = "interrupted by the user" if interrupted else f"{type(exc).__name__}: {exc}"
        request = self.heartbeat.stop_request
        if interrupted and request is not None:
            reason = (
                f"stopped on request ({request.get('reason') or 'labflux stop'}, process {request.get('from_pid')})"
            )
        elif request is not None:  # a stop was asked, and the run ended on something else: who asked is kept
            reason += f" (after a stop requested by {request.get('reason') or 'labflux stop'}, process {request.get('from_pid')})"
        # "off" only when stopping raised nothing and the shaker says it is not driven
        shaker_off = shaker_error is None and not self.rig.shaker.driven
        self._say_how(shaker_off, was_driven, shaker_error)
        stopped = RunStopped(
            reason,
            shaker_off if shaker_off else None,
            "off" if shaker_off else "unknown",
            repr(shaker_error) if shaker_error else None,
            interrupted=interrupted,
        )
        unrecorded = self._record_end(stopped)
        if unrecorded:
            self.state.shutdown_summary += "; could not record the end in " + ", ".join(unrecorded)
        self.store.close()
        try:
            self.rig.close()
        except BaseException:
            pass

    def _stop_shaker(self) -> tuple[bool, BaseException | None]:
        """Ramp down and off: (was it driven, what stopping raised)."""
        was_driven = False
        try:
            was_driven = bool(self.rig.shaker.driven)
            self.rig.shaker.stop()
        except BaseException as stop_exc:  # keep going: the files must still be closed
            return was_driven, stop_exc
        return was_driven, None

    def _say_how(self, shaker_off: bool, was_driven: bool, shaker_error: BaseException | None) -> None:
        state = self.state
        state.shutdown_state = "off" if shaker_off else "unknown"
        if shaker_off:
            state.shutdown_summary = _how_it_went_off(was_driven, state.commanded_on) + ", files closed"
        else:
            why = f" ({type(shaker_error).__name__}: {shaker_error})" if shaker_error else ""
            state.shutdown_error = why.strip(" ()")
            state.shutdown_summary = (
                f"the shaker's output state is UNKNOWN{why}: switch the amplifier off by hand; files closed"
            )

    def _record_end(self, stopped: RunStopped) -> list[str]:
        """The summary of what was measured, the manifest, then the journal's last word; what a
        full disk refused is returned (the run's end is then only in the message)."""
        store, state, plan = self.store, self.state, self.plan
        unrecorded: list[str] = []

        def record(what, write):
            try:
                write()
            except (LabfluxError, OSError) as record_exc:
                unrecorded.append(f"{what} ({record_exc})")

        if state.repeats:  # what was measured is summarized, even for a run that stopped early
            record(
                "the summary",
                lambda: store.write_summary(
                    summary_rows(plan, state.repeats, getattr(self.rig, "calibrations", None)),
                    tuple(plan.protocol.metadata),
                ),
            )
        record(
            "the manifest",
            lambda: store.update_manifest(
                status=str(stopped.event),
                reason=stopped.reason,
                finished_utc=utc_now(),
                shaker_state=stopped.shaker_state,
            ),
        )
        # after the manifest's checksum: how the run ended is last
        record("the journal", lambda: store.journal(stopped.event, sync=True, **stopped.fields()))
        return unrecorded


@contextmanager
def sigterm_as_interrupt():
    """Treat SIGTERM like Ctrl-C so a killed run still ramps the shaker down."""

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _how_it_went_off(was_driven: bool, commanded_on: bool) -> str:
    """What stopping did to a shaker now confirmed off, in words (``RunState.shutdown_summary``)."""
    if was_driven:
        return "shaker ramped down and off"
    if commanded_on:
        return "shaker off: its output had been switched off at once, without a ramp down (by the Γ loop or a recovery)"
    return "shaker off: it was not being driven (ramped down before, or never on)"
