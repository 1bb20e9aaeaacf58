"""Operator steps on a hardware rig: a prompt for the person at the bench, or the emulated
rig's operator service (``labflux emulate``)."""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading

from labflux.drivers.clock import or_wall
from labflux.drivers.errors import LinkTimeout, ProtocolError
from labflux.errors import RigFault
from labflux.hal import OperatorStep

log = logging.getLogger("labflux.recovery")


class ConsoleOperator:
    """Print the step and wait for Enter; the shaker is already off when this is called.

    Given the run's ``door`` (``labflux.store.confirm.ConfirmationDoor``), the step may also be
    confirmed from the run's web page (``labflux serve --allow-operator``): whichever comes
    first, Enter or the page, counts. The page is offered only while such a server serves the
    run's folder (said when one starts during the wait).
    """

    label = "operator"
    waits_for_person = True  #: ``--notify`` is told ``waiting-for-operator``
    #: How often a prompt looks whether the step was confirmed elsewhere [s].
    poll_s = 0.25

    def __init__(self, stream_in=None, stream_out=None):
        self._in = stream_in or sys.stdin
        self._out = stream_out or sys.stderr
        self._lines: queue.Queue | None = None  #: lines read from the input, "" at its end
        self._stale = False  #: the last step was confirmed elsewhere: an Enter typed since is not for the next

    def perform(self, step: OperatorStep, door=None) -> None:
        print(f"\n>>> Operator step: {step.message}", file=self._out)
        offered = door is not None and door.web_can_confirm()  # only where a server can take it
        if offered:
            how = "Press Enter when done, or confirm it on the run's web page"
        elif door is not None:
            how = "Press Enter here when done (no labflux serve --allow-operator serves this run's folder)"
        else:
            how = "Press Enter when done"
        print(
            f">>> The shaker is off. {how}. Ctrl-C stops the run; it can be resumed.",
            file=self._out,
            flush=True,
        )
        if door is None:
            line = self._lines.get() if self._lines is not None else self._in.readline()
            if line == "":
                raise self._input_closed(step)
            return
        self._wait(step, door, offered)

    def _wait(self, step: OperatorStep, door, offered: bool = True) -> None:
        lines = self._reader()
        if self._stale:
            self._stale = False
            self._drain(lines)
        while True:
            try:
                line = lines.get(timeout=self.poll_s)
            except queue.Empty:
                confirmed = door.confirmation()
                if confirmed is not None:
                    self._said_elsewhere(confirmed)
                    return
                if not offered and door.web_can_confirm():  # a server that can take it started since
                    offered = True
                    print(">>> It can now also be confirmed on the run's web page.", file=self._out, flush=True)
                continue
            if line == "":
                confirmed = door.confirmation()
                if confirmed is not None:
                    self._said_elsewhere(confirmed)
                    return
                raise self._input_closed(step)
            if not door.claim("console"):  # the page came first: it counts
                self._said_elsewhere(door.confirmation() or {})
            return

    def _said_elsewhere(self, confirmed: dict) -> None:
        if confirmed.get("by") == "console":
            return
        where = f" from {confirmed['address']}" if confirmed.get("address") else ""
        print(f">>> Confirmed on the {confirmed.get('by', 'web')} page{where}: going on.", file=self._out, flush=True)
        self._stale = True

    def _drain(self, lines: queue.Queue) -> None:
        while True:
            try:
                line = lines.get_nowait()
            except queue.Empty:
                return
            if line == "":
                lines.put(line)  # the end of the input stays said
                return

    def _reader(self) -> queue.Queue:
        """The input's lines, read in a daemon thread so a prompt can also watch its door."""
        if self._lines is None:
            self._lines = queue.Queue()
            threading.Thread(
                target=self._read_lines, args=(self._lines,), name="labflux-console-operator", daemon=True
            ).start()
        return self._lines

    def _read_lines(self, lines: queue.Queue) -> None:
        while True:
            try:
                line = self._in.readline()
            except (OSError, ValueError):
                line = ""
            lines.put(line)
            if line == "":
                return

    @staticmethod
    def _input_closed(step: OperatorStep) -> RigFault:
        return RigFault(f"operator step needs a person at the console, but input is closed: {step.message}")

    def confirm(self, message: str) -> bool:
        """Ask the person to confirm (``yes``); anything else, or closed input, is a no."""
        print(f"\n>>> {message}", file=self._out)
        print(
            ">>> The shaker is off. Type yes and Enter if the rig is as described (anything else stops the run; "
            "it can be resumed).",
            file=self._out,
            flush=True,
        )
        return self._in.readline().strip().lower() in ("y", "yes")


class EmulatorOperator:
    """Operator steps done by the emulated rig (``labflux emulate``): sent over its socket as JSON.

    An operator that does not answer is waited for (the runner switched the shaker off before
    the step), said so every ``reminder_s`` and the step sent again, up to ``wait_s`` (rig
    seconds, the rig file's ``[recovery] operator_wait_s``); then the run stops.
    """

    label = "operator"
    waits_for_person = False  #: the emulated rig acts at once (its socket's other end is no person)

    def __init__(self, transport, clock=None, wait_s: float = 3600.0, reminder_s: float = 60.0):
        self.transport = transport
        self.clock = or_wall(clock)
        self.wait_s = wait_s
        self.reminder_s = reminder_s
        #: how many times a step had to be waited for (for tests and the run's messages)
        self.waits = 0

    def _real_s(self, rig_s: float) -> float:
        return self.clock.real_s(rig_s)

    def _now(self) -> float:
        return self.clock.now()

    def perform(self, step: OperatorStep) -> None:
        started = self._now()
        message = json.dumps(step.to_dict())
        while True:
            try:
                reply = self.transport.query(
                    message, timeout_s=max(self.transport.timeout_s, self._real_s(self.reminder_s))
                )
                break
            except LinkTimeout:
                waited_s = self._now() - started
                if waited_s >= self.wait_s:
                    raise RigFault(
                        f"the operator did not answer the step within {self.wait_s:g} s "
                        f"([recovery] operator_wait_s); the shaker was switched off before it: {step.message}"
                    ) from None
                self.waits += 1
                log.warning(
                    "the operator has not answered for %.0f s (step: %s); the shaker was switched off "
                    "before the step; waiting (up to %g s)",
                    waited_s,
                    step.message,
                    self.wait_s,
                )
                self.transport.discard_input()
        if reply.strip() != "OK":
            raise ProtocolError(f"emulated operator refused the step: {reply!r}")
