"""Faults injected into the emulated rig at set times of rig time (``labflux emulate --fault``,
``EmulatedRig(..., faults=...)``): what each kind does to which emulator, and its text form.

``KIND@T[:DURATION]``: at ``T`` seconds of rig time (counted from the emulators' start) the
fault begins; after ``DURATION`` seconds it ends (a dropped port comes back, a silent
instrument answers again). A kind without a natural end (a burst of garbage, an error in
the queue) ignores DURATION; one left without DURATION where it has an end uses its default
(``None``: it lasts until the emulators stop). Each kind acts through the emulators' own
``Faults`` flags, their servers' ``drop`` and the devices' fault fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from labflux.errors import UserError


@dataclass(frozen=True)
class FaultKind:
    name: str
    what: str
    default_duration_s: float | None  #: None: until the emulators stop
    has_duration: bool = True


KINDS = {
    k.name: k
    for k in (
        FaultKind("balance-drop", "the balance's port goes away, back after DURATION", 5.0),
        FaultKind("balance-silence", "the balance answers nothing (and stops streaming) for DURATION", 10.0),
        FaultKind("balance-garbage", "a burst of 64 noise bytes on the balance's line", None, has_duration=False),
        FaultKind("balance-overload", "the balance reads overload for DURATION", 10.0),
        FaultKind("generator-drop", "the generator's socket goes away, back after DURATION", 5.0),
        FaultKind("generator-hang", "the generator accepts bytes and never replies, for DURATION", 10.0),
        FaultKind(
            "generator-error",
            "an entry (-222, Data out of range) in the generator's error queue",
            None,
            has_duration=False,
        ),
        FaultKind("scope-drop", "the digitizer's socket goes away, back after DURATION", 5.0),
        FaultKind("sensor-dead", "sensor a's channel flat (an unplugged sensor) for DURATION", None),
        FaultKind("sensor-drift", "sensor b's sensitivity falls 20 % for DURATION", None),
        FaultKind("operator-absent", "the emulated operator does not answer for DURATION", 60.0),
        FaultKind(
            "balance-stuck", "the balance's reading freezes, still marked stable (a jammed pan), for DURATION", 30.0
        ),
        FaultKind(
            "collector-miss", "a fraction (MISS_FRACTION) of the falling grains miss the collector, for DURATION", 30.0
        ),
        FaultKind("vessel-empty", "the vessel is emptied (as a forgotten refill leaves it)", None, has_duration=False),
    )
}

#: sensor b's sensitivity during ``sensor-drift`` (fraction of its certificate's)
DRIFT_GAIN = 0.8
#: the fraction of the falling grains that miss the collector during ``collector-miss``
MISS_FRACTION = 0.6
#: bytes in a ``balance-garbage`` burst
GARBAGE_BYTES = 64


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    at_s: float
    duration_s: float | None = None  #: None: the kind's default

    @property
    def end_s(self) -> float:
        """Rig time the fault ends at (inf: never)."""
        k = KINDS[self.kind]
        if not k.has_duration:
            return self.at_s
        d = self.duration_s if self.duration_s is not None else k.default_duration_s
        return math.inf if d is None else self.at_s + d

    def __str__(self) -> str:
        return f"{self.kind}@{self.at_s:g}" + (f":{self.duration_s:g}" if self.duration_s is not None else "")


def _seconds(text: str, what: str, item: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise UserError(f"--fault {item!r}: {what} must be a number of seconds >= 0, not {text!r}")
    return v


def parse_faults(text: str) -> list[FaultSpec]:
    """``KIND@T[:DURATION][,KIND@T...]`` → fault specs (bad text: one ``UserError``)."""
    out = []
    for item in (p.strip() for p in text.split(",")):
        if not item:
            continue
        kind, at, rest = item.partition("@")
        kind = kind.strip()
        if kind not in KINDS:
            raise UserError(f"--fault {item!r}: unknown fault {kind!r}; one of: {', '.join(KINDS)}")
        if not at:
            raise UserError(f"--fault {item!r}: give the time as {kind}@T[:DURATION] (seconds of rig time)")
        t_text, _, d_text = rest.partition(":")
        at_s = _seconds(t_text, "T", item)
        duration = None
        if d_text:
            if not KINDS[kind].has_duration:
                raise UserError(f"--fault {item!r}: {kind} has no duration ({KINDS[kind].what})")
            duration = _seconds(d_text, "DURATION", item)
        out.append(FaultSpec(kind, at_s, duration))
    if not out:
        raise UserError(f"--fault {text!r}: no fault given; KIND@T[:DURATION], KIND one of: {', '.join(KINDS)}")
    return out


def fault_help() -> str:
    return "; ".join(f"{k.name}: {k.what}" for k in KINDS.values())


def describe_event(kind: str, phase: str, duration_s: float | None = None) -> str:
    """A fault's start (lasting ``duration_s`` rig seconds; None: until the emulators stop) or
    end in words, for the console of ``labflux emulate``."""
    k = KINDS[kind]
    if phase == "start" and not k.has_duration:
        return f"fault {kind}: {k.what} (no duration)"
    if phase == "start":
        lasts = f"for {duration_s:g} rig s" if duration_s is not None else "until the emulators stop"
        return f"fault {kind} starts ({k.what}; {lasts})"
    back = " (the port comes back)" if kind.endswith("-drop") else ""
    return f"fault {kind} ends{back}"
