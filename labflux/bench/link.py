"""``labflux bench link``: the drivers' round trips over the emulated instruments."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from labflux.backends.hardware import build_hardware_rig
from labflux.control import GammaLoop
from labflux.sim.emulated_rig import EmulatedRig


def link(args) -> int:
    with EmulatedRig(time_scale=1.0) as emu:
        rig = build_hardware_rig(emu.write_rig(Path(tempfile.mkdtemp()) / "rig.toml"))
        try:

            def timed(fn):
                out = []
                for _ in range(args.n):
                    t0 = time.perf_counter()
                    fn()
                    out.append((time.perf_counter() - t0) * 1e3)
                return statistics.median(out), max(out)

            loop = rig.shaker  # the hardware rig's shaker is its Γ loop
            assert isinstance(loop, GammaLoop)
            bal, gen = rig.balance, loop.output
            acc = loop.sensors
            rows = [
                ("balance SI (pty)", timed(bal.read)),
                ("generator VOLT + SYST:ERR? (socket)", timed(lambda: gen.set_vpp(0.1))),
                ("digitizer 2-channel acquisition at 400 Hz, 20 ms window", timed(lambda: acc.measure(400.0))),
            ]
        finally:
            rig.close()
    for name, (med, mx) in rows:
        print(f"{name:58s} median {med:7.2f} ms   max {mx:7.2f} ms")
    return 0
