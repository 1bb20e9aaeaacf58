"""``labflux bench campaign``: the fig3 campaign on the simulated rig, wall and CPU time against lab time.

The in-process runs come after one that is not counted (it pays the imports a run makes on
its first repeat, scipy.special's among them); the whole ``labflux run`` command is then timed
once as a child process, its CPU seconds (user + system) from the operating system's own
accounting of the finished child.
"""

from __future__ import annotations

import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from labflux.errors import UserError
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.running.manifest import new_manifest
from labflux.running.runner import Runner
from labflux.sim.rig import build_sim_rig
from labflux.sim.world import SimWorld
from labflux.store import RunStore


def _run_once(protocol_path: str, out: Path) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds of this process, lab seconds simulated) of one run in process."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    protocol = load_protocol(protocol_path)
    rig = build_sim_rig()
    assert isinstance(rig.state, SimWorld)
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(out, protocol.name, new_manifest(plan, protocol_path, "bench", rig, "continuum"))
    Runner(plan, rig, store).run()
    return time.perf_counter() - t0, time.process_time() - cpu0, rig.clock.now()


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def campaign(args) -> int:
    if args.runs < 1:
        raise UserError("--runs must be at least 1")
    walls, cpus, lab_s = [], [], 0.0
    with tempfile.TemporaryDirectory() as tmp:
        _run_once(args.protocol, Path(tmp) / "warm-up")  # not counted: the first repeat's imports
        for i in range(args.runs):
            wall, cpu, lab_s = _run_once(args.protocol, Path(tmp) / f"run{i}")
            walls.append(wall)
            cpus.append(cpu)
            print(f"run {i + 1}: {wall:.2f} s wall, {cpu:.2f} s CPU (in process, logs included)")
        t0, cpu0 = time.perf_counter(), _children_cpu_s()
        subprocess.run(
            [sys.executable, "-m", "labflux.cli", "run", args.protocol, "--out", str(Path(tmp) / "cli"), "--quiet"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        command_s, command_cpu_s = time.perf_counter() - t0, _children_cpu_s() - cpu0
    med = statistics.median(walls)
    print(f"protocol: {args.protocol}")
    print(f"median wall time: {med:.2f} s over {args.runs} runs (min {min(walls):.2f}, max {max(walls):.2f})")
    print(f"median CPU time: {statistics.median(cpus):.2f} s (min {min(cpus):.2f}, max {max(cpus):.2f})")
    print(
        f"whole 'labflux run' command, start-up and closing fits included: {command_s:.2f} s wall, "
        f"{command_cpu_s:.2f} s CPU"
    )
    print(f"simulated lab time: {lab_s:.0f} s ({lab_s / 3600:.2f} h)")
    print(f"speed-up over real time: {lab_s / med:,.0f}×")
    return 0
