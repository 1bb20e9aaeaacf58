"""The emergency stop of a run by its folder (``labflux stop RUN_DIR``, ``labflux.stop``): the
manifest names the process that runs it, which is asked to stop (``labflux.safety.stop_request``),
and the state the run recorded when it shut down is reported: "off" only as the run (or its
record) confirmed. A hardware run left unconfirmed (it did not answer, its process is gone)
gets the off over its generator's port (``labflux.safety.emergency``, the path of ``instrument
shaker off``) when the caller gives the model its rig file's ``[generator]`` is checked with
(safety does not import the backends).

The lines tell one story: what the run was asked, what it (and its record) answered, then the
final state, last: the generator's answer when it was asked over the port; else "UNKNOWN",
said once, there, when nothing confirmed the output off. What the run could not confirm is
"not confirmed" on the way, never UNKNOWN before a confirmation.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass

from labflux.safety.emergency import OffReport, generator_off
from labflux.safety.stop_request import ANSWER_S, FINISH_S, ask_to_stop, process_alive
from labflux.store.reader import read_manifest
from labflux.tomlfile import validate_model


@dataclass
class RunStopReport:
    """What ``stop_run`` found and did: ``state`` "off" only as the run (or its record) confirmed,
    or the generator itself when the off went over its port; ``lines`` say it, in order."""

    state: str
    lines: list[str]
    #: the run's rig file's ``[generator]`` (a hardware run whose state is not confirmed: the off
    #: goes over that port when ``stop_run`` is given its model, else the caller may send it)
    generator: dict | None = None
    #: the run's process was asked and did not answer (asking it again is no use)
    unanswered: bool = False
    #: the off sent over the run's generator port (None: none was sent)
    off: OffReport | None = None
    #: the run's process answered (a final state, or at least "stopping"): it is not asked again
    answered: bool = False
    #: the last line when nothing confirmed the output off and no off goes over the port
    unknown_line: str = "the output state is UNKNOWN: switch the amplifier off by hand"

    @property
    def exit_status(self) -> int:
        """``labflux stop``'s: 0 when the output is confirmed off, 3 when it is not."""
        return 0 if self.state == "off" else 3


def stop_run(
    run_dir, answer_s: float = ANSWER_S, finish_s: float = FINISH_S, generator_model=None, reason: str = "labflux stop"
) -> RunStopReport:
    """Ask the process running ``run_dir`` to stop (the manifest names it) and report the state
    the run recorded when it shut down. With ``generator_model`` (the hardware rig file's
    ``GeneratorConfig``), a hardware run whose state is not confirmed off gets the off over its
    generator's port, and the report's state is then the generator's. ``reason`` names the
    asker to the run (its manifest keeps it). A folder that is not a run, or a manifest whose
    ``[generator]`` is not one: ``UserError``."""
    report = _ask_the_run(run_dir, answer_s, finish_s, reason)
    if report.state != "off":
        _stop_the_guardian(run_dir, report, answer_s, reason)
    if report.state == "off":
        return report
    if generator_model is None or report.generator is None:
        report.lines.append(report.unknown_line)
        return report
    section = validate_model(report.generator, generator_model, f"{run_dir}: the manifest's [generator]")
    report.lines.append(f"sending the off over the run's generator port {section.port}")
    report.off = generator_off(
        section,
        answer_s=answer_s,
        finish_s=finish_s,
        reason=reason,
        ask_holder=not report.unanswered,
        holder_answered=report.answered,
    )
    report.state = report.off.state
    report.lines += report.off.lines
    return report


def _stop_the_guardian(run_dir, report: RunStopReport, answer_s: float, reason: str) -> None:
    """A person's stop ends the run's guardian (``labflux.safety.guardian``) too: from here on the
    person, not the guardian, switches the output off (``stop_run`` sends the off itself)."""
    try:
        pid = read_manifest(run_dir).get("guardian_pid")
    except Exception:  # noqa: BLE001 - read above already; being replaced: no guardian named
        return
    if not isinstance(pid, int) or not process_alive(pid):
        return
    outcome = ask_to_stop(pid, f"{reason} (process {os.getpid()})", answer_s=answer_s, finish_s=answer_s)
    if outcome.answered:
        report.lines.append(f"its guardian (process {pid}) stopped: {outcome.detail}")
    else:
        report.lines.append(f"its guardian (process {pid}) did not answer within {answer_s:g} s")


def _ask_the_run(run_dir, answer_s: float, finish_s: float, reason: str) -> RunStopReport:
    """The run's process asked to stop, and the state it (or its record) confirmed."""

    manifest = read_manifest(run_dir)
    status = manifest.get("status")
    config = (manifest.get("rig") or {}).get("config") if manifest.get("backend") == "hardware" else None
    generator = (config or {}).get("generator") if isinstance(config, dict) else None
    if status != "running":
        state = "off" if status == "complete" else manifest.get("shaker_state") or "unknown"
        recorded_as = "off" if state == "off" else "not confirmed off"
        line = f"{run_dir}: not running (status {status}): nothing to stop; its record says the output is {recorded_as}"
        return RunStopReport(state, [line], generator if state != "off" else None)
    pid, host = manifest.get("pid"), manifest.get("host")
    if not isinstance(pid, int):
        return RunStopReport(
            "unknown",
            [
                f"{run_dir}: running, but its manifest does not say which process runs it "
                "(a labflux before the emergency stop): not asked"
            ],
            generator,
        )
    if host and host != socket.gethostname():
        return RunStopReport(
            "unknown",
            [f"{run_dir}: runs on {host}, not on this machine: not asked"],
            unknown_line=f"the output state is UNKNOWN here: run labflux stop {run_dir} on {host}",
        )
    outcome = ask_to_stop(pid, f"{reason} (process {os.getpid()})", answer_s=answer_s, finish_s=finish_s)
    if not outcome.alive:
        return RunStopReport(
            "unknown",
            [
                f"{run_dir}: its process {pid} is gone but the manifest says running (killed?): "
                "the output was not confirmed off"
            ],
            generator,
        )
    if not outcome.answered:
        return RunStopReport(
            "unknown",
            [
                f"{run_dir}: asked process {pid} to stop; it did not answer within {answer_s:g} s (stopped, hung, or busy): "
                f"the run's state and the output are not confirmed; the request stays ({outcome.request_path}): it stops "
                "when it runs again"
            ],
            generator,
            unanswered=True,
        )
    if outcome.state is None:
        return RunStopReport(
            "unknown",
            [
                f"{run_dir}: process {pid} said it was stopping ({outcome.detail}) but gave no final state "
                f"within {finish_s:g} s: the output was not confirmed off"
            ],
            generator,
            answered=True,
        )
    lines = [f"{run_dir}: process {pid} answered: {outcome.detail}"]
    recorded = _recorded_end(run_dir, pid, finish_s)
    if recorded is not None:
        # as for a run not running: a complete run's end switched the output off; any other end is
        # off only where its record says so (a record that says nothing is no off)
        shaker_state = "off" if recorded.get("status") == "complete" else recorded.get("shaker_state") or "unknown"
        lines.append(
            f"its manifest: status {recorded.get('status')}, output "
            + ("off" if shaker_state == "off" else "not confirmed off")
            + (f" ({recorded.get('reason')})" if recorded.get("reason") else "")
        )
        state = "off" if outcome.state == "off" and shaker_state == "off" else "unknown"
    else:
        state = outcome.state
    return RunStopReport(state, lines, generator if state != "off" else None, answered=True)


def _recorded_end(run_dir, pid: int, wait_s: float) -> dict | None:
    """The manifest once the run recorded how it ended (None: it still says running)."""

    deadline = time.monotonic() + wait_s
    while True:
        try:
            manifest = read_manifest(run_dir)
        except Exception:  # noqa: BLE001 - being replaced: read again
            manifest = {}
        if manifest.get("status") not in (None, "running"):
            return manifest
        if time.monotonic() >= deadline or not process_alive(pid):
            return None
        time.sleep(0.05)
