"""Operator steps on a hardware rig: a prompt that waits for the person at the bench."""

from __future__ import annotations

import sys

from labflux.errors import RigFault


class ConsoleOperator:
    """Print the step and wait for Enter; the shaker is already off when this is called."""

    def __init__(self, stream_in=None, stream_out=None):
        self._in = stream_in or sys.stdin
        self._out = stream_out or sys.stderr

    def perform(self, step) -> None:
        print(f"\n>>> Operator step: {step.message}", file=self._out)
        print(">>> The shaker is off. Press Enter when done (Ctrl-C stops the run; it can be resumed).",
              file=self._out, flush=True)
        line = self._in.readline()
        if line == "":
            raise RigFault(f"operator step needs a person at the console, but input is closed: {step.message}")
