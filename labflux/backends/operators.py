"""Operator steps on a hardware rig: a prompt for the person at the bench, or the emulated
rig's operator service (``labflux emulate``)."""

from __future__ import annotations

import json
import sys

from labflux.errors import RigFault
from labflux.hal import OperatorStep


class ConsoleOperator:
    """Print the step and wait for Enter; the shaker is already off when this is called."""

    label = "operator"
    waits_for_person = True  #: ``--notify`` is told ``waiting-for-operator``

    def __init__(self, stream_in=None, stream_out=None):
        self._in = stream_in or sys.stdin
        self._out = stream_out or sys.stderr

    def perform(self, step: OperatorStep) -> None:
        print(f"\n>>> Operator step: {step.message}", file=self._out)
        print(">>> The shaker is off. Press Enter when done (Ctrl-C stops the run; it can be resumed).",
              file=self._out, flush=True)
        line = self._in.readline()
        if line == "":
            raise RigFault(f"operator step needs a person at the console, but input is closed: {step.message}")


class EmulatorOperator:
    """Operator steps done by the emulated rig (``labflux emulate``): sent over its socket as JSON."""

    label = "operator"

    def __init__(self, transport):
        self.transport = transport

    def perform(self, step: OperatorStep) -> None:
        from labflux.drivers.errors import ProtocolError

        reply = self.transport.query(json.dumps(step.to_dict()), timeout_s=max(self.transport.timeout_s, 5.0))
        if reply.strip() != "OK":
            raise ProtocolError(f"emulated operator refused the step: {reply!r}")
