"""``labflux bench campaign``: the fig3 campaign on the simulated rig, wall time against lab time."""

from __future__ import annotations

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


def _run_once(protocol_path: str, out: Path) -> tuple[float, float]:
    t0 = time.perf_counter()
    protocol = load_protocol(protocol_path)
    rig = build_sim_rig()
    assert isinstance(rig.state, SimWorld)
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(out, protocol.name, new_manifest(plan, protocol_path, "bench", rig, "continuum"))
    Runner(plan, rig, store).run()
    return time.perf_counter() - t0, rig.clock.now()


def campaign(args) -> int:
    if args.runs < 1:
        raise UserError("--runs must be at least 1")
    walls, lab_s = [], 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            wall, lab_s = _run_once(args.protocol, Path(tmp) / f"run{i}")
            walls.append(wall)
            print(f"run {i + 1}: {wall:.2f} s wall (in process, logs included)")
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "labflux.cli", "run", args.protocol, "--out", str(Path(tmp) / "cli"), "--quiet"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        command_s = time.perf_counter() - t0
    med = statistics.median(walls)
    print(f"protocol: {args.protocol}")
    print(f"median wall time: {med:.2f} s over {args.runs} runs (min {min(walls):.2f}, max {max(walls):.2f})")
    print(f"whole 'labflux run' command, start-up included: {command_s:.2f} s")
    print(f"simulated lab time: {lab_s:.0f} s ({lab_s / 3600:.2f} h)")
    print(f"speed-up over real time: {lab_s / med:,.0f}×")
    return 0
