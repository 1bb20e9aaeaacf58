"""Mutation testing, one module at a time: ``python tests/mutation.py MODULE [MODULE ...]``.

A periodic check, not part of ``.ci/run`` (docs/testing.md). For each MODULE named below it
copies the repository's tracked files to ``build/mutation/MODULE``, points mutmut at that
module's source files and at the tests that guard them, runs ``mutmut run`` there and prints
mutants, killed, survived and the wall time (and the survivors' names, for ``mutmut show``).
``--list`` lists the modules. Needs the ``dev`` extra (``pip install -e '.[dev]'``).

This file is not a test (pytest collects ``test_*.py`` only).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: module → (source files to mutate, the tests that guard them)
MODULES: dict[str, tuple[list[str], list[str]]] = {
    "physics": (["labflux/physics.py"], ["tests/test_anchors.py", "tests/test_physics.py"]),
    "flux": (["labflux/analysis/flux.py", "labflux/analysis/repeats.py"],
             ["tests/test_flux_estimator.py", "tests/test_flux_honest.py"]),
    "envelope": (["labflux/rigspec.py"], ["tests/test_planner.py"]),
    "planner": (["labflux/protocol/plan.py", "labflux/protocol/inventory.py", "labflux/protocol/labtime.py"],
                ["tests/test_planner.py", "tests/test_labtime.py"]),
    "store": (["labflux/store/writer.py", "labflux/store/reader.py"],
              ["tests/test_store.py", "tests/test_watch.py", "tests/test_hardware_resume.py"]),
    "runner": (["labflux/running/runner.py", "labflux/running/acquisition.py", "labflux/running/resume.py",
                "labflux/running/recovery.py", "labflux/running/point_redo.py", "labflux/running/operator_steps.py",
                "labflux/running/shutdown.py"], ["tests/test_run.py"]),
    "parsers": (["drivers/mtsics.py", "drivers/scpi.py"], ["tests/test_drivers_mtsics.py", "tests/test_drivers_scpi.py"]),
    "control": (["labflux/control.py"], ["tests/test_control.py", "tests/test_safety.py"]),
    "recovery": (["labflux/backends/recovery.py"], ["tests/test_recovery_policy.py"]),
    "readings": (["drivers/sbi.py", "drivers/digitizer.py"],
                 ["tests/test_drivers_sbi.py", "tests/test_drivers_scpi.py", "tests/test_drivers_infiniivision.py",
                  "tests/test_fuzz_properties.py", "tests/test_emulator_variations.py", "tests/test_driver_readings.py",
                  # a whole quickstart over the emulators, statistical: a minute a mutant, and under load
                  # it failed mutmut's clean run once
                  "--deselect=tests/test_drivers_sbi.py::test_quickstart_over_sbi_gives_the_fluxes_of_mtsics_within_error_bars"]),
    "emulators": (["drivers/emulators/mtsics.py", "drivers/emulators/sbi.py", "drivers/emulators/scale.py",
                   "drivers/emulators/infiniivision.py", "drivers/emulators/generator.py"],
                  ["tests/test_fuzz_properties.py", "tests/test_emulator_variations.py", "tests/test_emulators.py",
                   "tests/test_drivers_mtsics.py", "tests/test_drivers_sbi.py", "tests/test_drivers_infiniivision.py"]),
    "gates": (["labflux/analysis/quality.py", "labflux/running/quality.py", "labflux/running/scatter_gate.py"],
              ["tests/test_quality.py", "tests/test_scatter_gate.py", "tests/test_running_parts.py",
               # the emulated bench at × 25 in wall time: under mutmut's tracing it fails the clean run
               "--deselect=tests/test_scatter_gate.py::test_on_the_emulated_bench_a_repeat_partly_beside_the_collector_is_not_kept"]),
    "files": (["labflux/store/integrity.py", "labflux/store/verify.py", "labflux/safefile.py"],
              ["tests/test_integrity.py", "tests/test_journal_trust.py", "tests/test_bounded_input.py",
               # whole runs and every command on a damaged manifest: 10 to 20 s a mutant each, under load
               "--deselect=tests/test_integrity.py::test_resume_on_the_sim_backend_redoes_a_damaged_repeat_and_every_step_after_it",
               "--deselect=tests/test_integrity.py::test_analyze_and_watch_refuse_a_damaged_file_in_one_line_naming_it",
               "--deselect=tests/test_integrity.py::test_a_damaged_manifest_is_one_line_and_exit_2_for_every_command",
               "--deselect=tests/test_integrity.py::test_protocols_copy_never_writes_through_a_link",
               "--deselect=tests/test_journal_trust.py::test_a_run_killed_by_sigkill_is_stopped_not_running_with_its_resume_command"]),
    "stop": (["labflux/safety/stop_request.py", "labflux/safety/stop_run.py", "labflux/safety/emergency.py"],
             ["tests/test_emergency_stop.py", "tests/test_watchdog.py", "tests/test_running_parts.py"]),
    "world": (["labflux/running/world_check.py"],
              ["tests/test_resume_world.py",
               # resumes over the emulated rig in wall time: a minute a mutant under load; the check
               # itself is tested in process over fakes in the same file
               "--deselect=tests/test_resume_world.py::test_a_resume_against_a_changed_rig_names_the_changes_and_stops_unless_confirmed",
               "--deselect=tests/test_resume_world.py::test_a_resume_against_the_same_rig_asks_the_emulated_operator_and_goes_on",
               "--deselect=tests/test_resume_world.py::test_the_raw_reading_is_journaled_with_each_repeat_over_an_mt_sics_balance"]),
    "web_guard": (["labflux/web/auth.py", "labflux/web/gate.py", "labflux/web/guard.py", "labflux/web/catalog.py"],
                  ["tests/test_web.py", "tests/test_web_holds.py",
                   # ``labflux serve`` in a subprocess: under mutmut's test statistics its trampolines
                   # fail (mutmut is not configured there: every request is 500), so the clean run fails
                   *(f"--deselect=tests/{t}" for t in (
                       "test_web.py::test_the_stream_sends_a_run_again_when_its_folder_changes",
                       "test_web.py::test_the_server_prints_one_url_and_the_token_file_keeps_it",
                       "test_web.py::test_bad_input_is_one_line_and_exit_2",
                       "test_web.py::test_without_the_web_extra_the_command_says_how_to_get_it",
                       "test_web_holds.py::test_a_token_file_with_less_than_128_bits_is_refused_in_one_line",
                       "test_web_holds.py::test_idle_connections_without_the_token_are_closed_and_do_not_block_a_token_holder",
                       "test_web_holds.py::test_a_client_holds_at_most_its_limit_of_live_streams",
                       "test_web_holds.py::test_serve_allow_operator_says_so_to_the_console_while_it_runs"))]),
    "labtime": (["labflux/protocol/labtime.py"], ["tests/test_labtime.py", "tests/test_planner.py"]),
    "chain": (["labflux/store/chain.py", "labflux/store/standing.py"], ["tests/test_journal_trust.py"]),
    # the guardian's tests over fakes and live sleepers; the five whole runs over the emulated bench
    # start the guardian in a subprocess of a subprocess: never picked for a mutant (docs/testing.md)
    "guardian": (["labflux/safety/guardian.py", "labflux/safety/pulse.py"],
                 ["tests/test_guardian.py", *(f"--deselect=tests/test_guardian.py::{t}" for t in (
                     "test_kill_9_of_a_hardware_run_leaves_the_output_confirmed_off_by_the_guardian",
                     "test_a_run_that_ends_with_the_output_off_ends_its_guardian_with_nothing_done",
                     "test_a_generator_that_comes_back_after_the_reconnect_window_is_switched_off_by_the_guardian",
                     "test_a_persons_stop_ends_the_guardian_and_it_never_says_off_unconfirmed",
                     "test_kill_9_of_instrument_shaker_set_leaves_the_output_confirmed_off_by_its_guardian"))]),
    # the in-process tests only: ``labflux campaign run`` in a subprocess records no test statistics
    # for mutmut, so those tests (whole campaigns, minutes) are never picked for a mutant
    "campaign": (["labflux/campaigns/runner.py", "labflux/campaigns/journal.py"],
                 [f"tests/test_campaign.py::{t}" for t in (
                     "test_the_python_api_runs_a_campaign",
                     "test_a_campaign_stopped_at_a_run_says_why_and_how_to_resume_and_resumes_only_what_is_left",
                     "test_a_run_that_failed_stops_the_campaign_with_its_error_and_a_run_done_before_its_start_was_journaled_is_kept",
                     "test_a_torn_last_line_of_the_campaign_journal_is_kept_aside")]),
    "roles": (["labflux/web/users.py"], ["tests/test_web_roles.py"]),
}



def _copy_tree(dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file() and not name.startswith("build/"):
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def _configure(dest: Path, sources: list[str], tests: list[str]) -> list[str]:
    """mutmut's settings in the copy's pyproject.toml; returns the paths it mutates there.

    drivers/ and protocols/ install as labflux.drivers and labflux.protocols, and mutmut names a
    mutant by its file's path: in the copy drivers/ is moved to labflux/drivers/ and protocols/
    copied to labflux/protocols/, so that path and the import name agree, and both are imported
    from the copy (the venv's editable install maps them to this tree, which ``labflux.tree``
    refuses beside the copy's ``labflux``)."""
    shutil.move(dest / "drivers", dest / "labflux" / "drivers")
    shutil.copytree(dest / "protocols", dest / "labflux" / "protocols")
    sources = [f"labflux/{s}" if s.startswith("drivers/") else s for s in sources]
    text = (dest / "pyproject.toml").read_text()
    text = re.sub(r"\n\[tool\.mutmut\][^\[]*", "\n", text)
    text += ("\n[tool.mutmut]\n"
             'source_paths = ["labflux/"]\n'
             f"only_mutate = {json.dumps(sources)}\n"
             'also_copy = ["protocols/"]\n'
             f"pytest_add_cli_args_test_selection = {json.dumps(tests)}\n"
             'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-x", "-n", "0"]\n')
    (dest / "pyproject.toml").write_text(text)
    return sources


def _refresh_tests(dest: Path) -> None:
    """The tree's tests/ copied over the copy's (mutmut copies them on into its mutants/)."""
    for src in (ROOT / "tests").rglob("*"):
        if src.is_file() and "__pycache__" not in src.parts:
            (dest / src.relative_to(ROOT)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / src.relative_to(ROOT))


def run_module(name: str, max_children: int, sample: str | None = None, again: bool = False,
               names: list[str] | None = None) -> dict:
    """One module's mutation run; ``sample``: an fnmatch pattern on the mutants' names (``*[05]``:
    those whose number ends in 0 or 5, a fifth), the others are neither run nor counted.
    ``again``: go on in the copy a run left (its results stand, mutmut's test stats are kept),
    with the tree's tests copied in; ``names``: the mutants to run again (survivors, by name)."""
    sources, tests = MODULES[name]
    dest = ROOT / "build" / "mutation" / name
    if again and (dest / "mutants").is_dir():
        _refresh_tests(dest)
    else:
        _copy_tree(dest)
        _configure(dest, sources, tests)
    env = {**os.environ, "PYTHONPATH": str(dest)}
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(max_children),
                    *(names or ([sample] if sample else []))], cwd=dest, env=env)
    return results(name, sample, time.monotonic() - t0)


def results(name: str, sample: str | None = None, wall_s: float = 0.0) -> dict:
    """What the copy of ``name`` holds (``--results``: after a run stopped part-way too)."""
    dest = ROOT / "build" / "mutation" / name
    env = {**os.environ, "PYTHONPATH": str(dest)}
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=dest, env=env,
                         capture_output=True, text=True).stdout
    status = dict(re.findall(r"^\s*(\S+): (\w[\w ]*)$", out, re.M))
    if sample:
        status = {m: s for m, s in status.items() if fnmatch.fnmatch(m, sample)}
    counts: dict[str, int] = {}
    for s in status.values():
        counts[s] = counts.get(s, 0) + 1
    survivors = sorted(m for m, s in status.items() if s in ("survived", "no tests"))
    # a run stopped part-way (Ctrl-C, a time limit) leaves mutants "not checked": not counted
    total = len(status) - counts.get("not checked", 0)
    killed = counts.get("killed", 0) + counts.get("timeout", 0)
    result = {"module": name, "sample": sample, "mutants": total, "killed": killed, "survived": len(survivors),
              "other": {k: v for k, v in counts.items() if k not in ("killed", "timeout", "survived", "no tests")},
              "wall_s": round(wall_s), "survivors": survivors}
    print(f"{name}{f' (sample {sample})' if sample else ''}: {total} mutants, {killed} killed ({100 * killed / max(total, 1):.0f} %), "
          f"{len(survivors)} survived, {wall_s:.0f} s", flush=True)
    for m in survivors:
        print(f"  survived: {m}")
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", help=f"any of {', '.join(MODULES)} (default: all)")
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--max-children", type=int, default=1,
                        help="parallel mutants (default 1: the development machine's 2 cores are shared)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--sample", metavar="GLOB",
                        help="run only the mutants whose name matches (e.g. '*[05]': about a fifth)")
    parser.add_argument("--again", action="store_true",
                        help="go on in the copy the last run of the module left (its results stand), the tree's tests copied in")
    parser.add_argument("--results", action="store_true",
                        help="only count what the copy holds (a run stopped part-way: its mutants not run are left out)")
    parser.add_argument("--mutant", action="append", metavar="NAME",
                        help="with --again and one module: run this mutant again (repeatable; survivors after new tests)")
    args = parser.parse_args()
    if args.list:
        for name, (sources, tests) in MODULES.items():
            print(f"{name:9s} {' '.join(sources)}  <- {' '.join(tests)}")
        return 0
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        print(f"unknown module(s) {', '.join(unknown)}; choose from {', '.join(MODULES)}", file=sys.stderr)
        return 2
    if args.results:
        found = [results(m, args.sample) for m in (args.modules or MODULES)]
    else:
        found = [run_module(m, args.max_children, args.sample, args.again, args.mutant) for m in (args.modules or MODULES)]
    if args.json:
        args.json.write_text(json.dumps(found, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
