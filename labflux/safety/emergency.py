"""The emergency off of the shaker's generator (``labflux instrument shaker off``,
``labflux.shaker_off``, and ``labflux stop`` for a run that does not answer): never refused.

When the port is free, the output is ramped down and switched off and "off" is said only once
the generator answers ``OUTP?`` 0. When another labflux process holds the port (a run, ``shaker
set``), that process is asked to stop (``labflux.safety.stop_request``: it ramps down, switches off
and answers with the state it confirmed); once it lets go of the port the generator is asked again
here. A holder that does not answer within ``answer_s`` (stopped, hung, an older labflux) is
said so, and the off is sent past its lock over the port: "off" if the generator answers so,
else the state is UNKNOWN and the person is told to switch the amplifier off by hand.

The lines tell one story, in order: what was asked (of the holder, of the generator), what each
answered, and the final state last, which is the generator's own answer whenever it was asked.
A holder that could not confirm its output off is "not confirmed" there, never "UNKNOWN" (the
generator is asked next): UNKNOWN is said once, last, and only when nothing confirmed the state.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

from labflux.drivers import registry
from labflux.drivers.errors import DriverError, PortInUse
from labflux.drivers.transport import open_transport
from labflux.safety.stop_request import ANSWER_S, FINISH_S, ask_to_stop


@dataclass
class OffReport:
    """What an emergency off did: ``state`` "off" only when the generator answered so."""

    state: str = "unknown"
    lines: list[str] = field(default_factory=list)  #: what was done, in order, for the person
    holder_pid: int | None = None
    #: the port was held by this labflux process and left to it (``leave_holder``; -1: unnamed)
    held_by: int | None = None

    @property
    def exit_status(self) -> int:
        return 0 if self.state == "off" else 3


def generator_off(
    section,
    answer_s: float = ANSWER_S,
    finish_s: float = FINISH_S,
    reason: str = "labflux instrument shaker off",
    ask_holder: bool = True,
    holder_answered: bool = False,
    leave_holder: bool = False,
) -> OffReport:
    """Switch the generator of ``section`` (a rig file's ``[generator]``) off, asking the labflux
    process that holds its port to stop first (``ask_holder`` False: it was asked already and
    did not answer; the off goes past its lock at once; ``holder_answered``: it was asked
    already and answered, so it is only given ``answer_s`` to let go of the port).
    ``leave_holder``: a port another labflux process holds is left to it (the guardian: that
    process is in charge of the generator now); the report names it (``held_by``) and the state
    stays unknown."""
    report = OffReport()
    port = section.port
    try:
        transport = _open(section)
    except PortInUse as busy:
        if leave_holder:
            holder = busy.holder or {}
            pid = holder.get("pid")
            report.held_by = pid if isinstance(pid, int) else -1
            report.lines.append(f"{port}: held by labflux process {pid} ({holder.get('command', '?')})")
            return report
        transport = _past_the_holder(section, busy, report, answer_s, finish_s, reason, ask_holder, holder_answered)
    except DriverError as exc:
        report.lines.append(
            f"{port}: could not open the port ({_first_line(exc)}): the output state is UNKNOWN; "
            "switch the amplifier off by hand"
        )
        return report
    if transport is None:
        return report
    try:
        _off_and_confirm(section, transport, report)
    finally:
        transport.close()
    return report


def _open(section, take_lock: bool = True):
    return open_transport(section.port, section.settings(), timeout_s=section.timeout_s, take_lock=take_lock)


def _past_the_holder(
    section,
    busy: PortInUse,
    report: OffReport,
    answer_s: float,
    finish_s: float,
    reason: str,
    ask_holder: bool = True,
    holder_answered: bool = False,
):
    """Ask the holder to stop and take the port it lets go of; or, when it does not answer, open
    the port past its lock. None: the port cannot be opened at all (said in ``report``)."""
    port = section.port
    holder = busy.holder or {}
    pid = holder.get("pid")
    if holder_answered and isinstance(pid, int):
        report.holder_pid = pid
        report.lines.append(f"{port}: still held by labflux process {pid}, which answered: waiting for it to let go")
        answered = True
    elif not ask_holder:
        report.lines.append(f"{port}: still held by labflux process {pid}: sending the off over the port past its lock")
        answered = False
    elif not isinstance(pid, int):
        report.lines.append(
            f"{port}: held by a labflux process the lock file does not name; sending the off "
            "over the port past its lock"
        )
        answered = False
    else:
        report.holder_pid = pid
        report.lines.append(f"{port}: held by labflux process {pid} ({holder.get('command', '?')}); asking it to stop")
        outcome = ask_to_stop(pid, f"{reason} (process {os.getpid()})", answer_s=answer_s, finish_s=finish_s)
        answered = outcome.answered
        where = f" ({outcome.run_dir})" if outcome.run_dir else ""
        if outcome.answered and outcome.state == "off":
            report.lines.append(f"process {pid} answered{where}: {outcome.detail} (its output state: off)")
        elif outcome.answered and outcome.state is not None:
            report.lines.append(
                f"process {pid} answered{where}: {outcome.detail} (its output state: not confirmed); "
                "asking the generator itself"
            )
        elif outcome.answered:
            report.lines.append(
                f"process {pid} said it was stopping ({outcome.detail}) but gave no final state within "
                f"{finish_s:g} s; asking the generator itself"
            )
        elif not outcome.alive:
            report.lines.append(f"process {pid} is gone")
        else:
            report.lines.append(
                f"process {pid} did not answer within {answer_s:g} s (stopped, hung, or a labflux "
                f"that does not listen); the request stays ({outcome.request_path}): it stops "
                "when it runs again"
            )
    if answered:
        deadline = time.monotonic() + answer_s  # a holder that stopped lets go of the port as it ends
        while True:
            try:
                return _open(section)
            except PortInUse:
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.05)
            except DriverError as exc:
                report.lines.append(
                    f"{port}: could not open the port ({_first_line(exc)}): the output state is UNKNOWN; "
                    "switch the amplifier off by hand"
                )
                return None
    if answered or report.holder_pid is not None:  # asked, or it answered: the lock is passed now
        report.lines.append(f"process {pid} still holds {port}: sending the off over the port past its lock")
    try:
        return _open(section, take_lock=False)
    except DriverError as exc:
        report.lines.append(
            f"{port}: could not open the port ({_first_line(exc)}): the output state is UNKNOWN; "
            "switch the amplifier off by hand"
        )
        return None


def _off_and_confirm(section, transport, report: OffReport) -> None:
    """Ramp down (if on) and off; ``report.state`` "off" only when ``OUTP?`` answers 0. The line
    says what the generator answered: off, still on (``OUTP?`` 1), or nothing."""
    gen = None
    try:
        gen = registry.get("generator", section.driver).open(transport, section, None)
        ident = gen.identify()
        was_vpp = gen.ramp_off_if_on()
        if was_vpp is None:
            gen.output(False)
        if gen.read_output():
            report.lines.append(
                f"{section.port}: the generator still answers that its output is ON: switch the amplifier off by hand"
            )
            return
    except DriverError as exc:
        answered_on = gen is not None and getattr(gen, "output_state", None) == "on"
        try:
            transport.write_line(f"OUTP{section.channel or ''} OFF")
            sent = "sent OUTP OFF once more, unconfirmed" if answered_on else "sent OUTP OFF; "
        except DriverError:
            sent = "" if not answered_on else "could not send OUTP OFF once more"
        if answered_on:  # OUTP? answered 1: an answer, and a bad one, never "did not answer"
            report.lines.append(
                f"{section.port}: the generator answered that its output is still ON ({_first_line(exc)}); "
                f"{sent}: switch the amplifier off by hand"
            )
        else:
            report.lines.append(
                f"{section.port}: the generator did not answer ({_first_line(exc)}); {sent}the output "
                "state is UNKNOWN: switch the amplifier off by hand"
            )
        return
    report.state = "off"
    if was_vpp is not None:
        report.lines.append(f"output ramped down from {was_vpp:.3g} Vpp and switched off (confirmed) [{ident.model}]")
    elif report.holder_pid is not None:  # the holder switched it off; the generator says so itself
        report.lines.append(
            f"output off, as process {report.holder_pid} left it; sent OUTP OFF again (confirmed) [{ident.model}]"
        )
    else:
        report.lines.append(f"output was already off; sent OUTP OFF again (confirmed) [{ident.model}]")


def _first_line(exc) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
