"""The emergency stop of a run by its folder (``labflux stop RUN_DIR``): the manifest names the
process that runs it, which is asked to stop (``labflux.safety.stop_request``), and the state
the run recorded when it shut down is reported: "off" only as the run (or its record) confirmed.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass

from labflux.safety.stop_request import ANSWER_S, FINISH_S, ask_to_stop, process_alive


@dataclass
class RunStopReport:
    """What ``stop_run`` found and did: ``state`` "off" only as the run (or its record) confirmed."""

    state: str
    lines: list[str]
    #: the run's rig file's ``[generator]`` (a hardware run whose state is not confirmed: the
    #: caller may send the off over that port itself)
    generator: dict | None = None
    #: the run's process was asked and did not answer (asking it again is no use)
    unanswered: bool = False


def stop_run(run_dir, answer_s: float = ANSWER_S, finish_s: float = FINISH_S) -> RunStopReport:
    """Ask the process running ``run_dir`` to stop (the manifest names it) and report the state
    the run recorded when it shut down. A folder that is not a run: ``UserError``."""
    from labflux.store.reader import read_manifest  # pandas: only when a run is stopped, not for every run

    manifest = read_manifest(run_dir)
    status = manifest.get("status")
    config = (manifest.get("rig") or {}).get("config") if manifest.get("backend") == "hardware" else None
    generator = (config or {}).get("generator") if isinstance(config, dict) else None
    if status != "running":
        state = "off" if status == "complete" else manifest.get("shaker_state") or "unknown"
        line = f"{run_dir}: not running (status {status}): nothing to stop; its record says the output is {state}"
        return RunStopReport(state, [line], generator if state != "off" else None)
    pid, host = manifest.get("pid"), manifest.get("host")
    if not isinstance(pid, int):
        return RunStopReport("unknown", [f"{run_dir}: running, but its manifest does not say which process runs it "
                                         "(a labflux before the emergency stop): the output state is UNKNOWN"], generator)
    if host and host != socket.gethostname():
        return RunStopReport("unknown", [f"{run_dir}: runs on {host}, not on this machine: run labflux stop there; "
                                         "the output state is UNKNOWN here"])
    outcome = ask_to_stop(pid, f"labflux stop (process {os.getpid()})", answer_s=answer_s, finish_s=finish_s)
    if not outcome.alive:
        return RunStopReport("unknown", [f"{run_dir}: its process {pid} is gone but the manifest says running (killed?): "
                                         "the output state is UNKNOWN"], generator)
    if not outcome.answered:
        return RunStopReport("unknown", [
            f"{run_dir}: asked process {pid} to stop; it did not answer within {answer_s:g} s (stopped, hung, or busy): "
            f"the run's state and the output are UNKNOWN; the request stays ({outcome.request_path}): it stops when it "
            "runs again"], generator, unanswered=True)
    if outcome.state is None:
        return RunStopReport("unknown", [f"{run_dir}: process {pid} said it was stopping but gave no final state within "
                                         f"{finish_s:g} s: the output state is UNKNOWN"], generator)
    lines = [f"{run_dir}: process {pid} answered: {outcome.detail}"]
    recorded = _recorded_end(run_dir, pid, finish_s)
    if recorded is not None:
        lines.append(f"its manifest: status {recorded.get('status')}, output {recorded.get('shaker_state', 'off')}"
                     + (f" ({recorded.get('reason')})" if recorded.get("reason") else ""))
        state = "off" if outcome.state == "off" and recorded.get("shaker_state", "off") == "off" else "unknown"
    else:
        state = outcome.state
    return RunStopReport(state, lines, generator if state != "off" else None)


def _recorded_end(run_dir, pid: int, wait_s: float) -> dict | None:
    """The manifest once the run recorded how it ended (None: it still says running)."""
    from labflux.store.reader import read_manifest  # as in stop_run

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
