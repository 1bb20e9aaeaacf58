"""The emulated rig's operator: steps as JSON lines on a loopback socket, answered ``OK``.

The service knows nothing of what a step does: ``perform`` (given by whoever couples the
emulators to a simulated world) carries it out; an exception is answered ``ERR ...``.
"""

from __future__ import annotations

import json

from labflux.drivers.emulators.base import Device, Faults


class OperatorService(Device):
    """Operator steps as JSON lines (``{"kind": ..., "setup": {...}, ...}``) → ``OK``."""

    def __init__(self, perform):
        self.faults = Faults()
        self.perform = perform
        self.steps: list[dict] = []

    def handle(self, raw: bytes) -> bytes:
        try:
            step = json.loads(raw.decode())
            self.perform(step)
        except Exception as exc:  # noqa: BLE001 - reported to the client
            return f"ERR {type(exc).__name__}: {exc}\r\n".encode()
        self.steps.append(step)
        return b"OK\r\n"
