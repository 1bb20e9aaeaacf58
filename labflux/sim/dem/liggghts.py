"""LIGGGHTS side by side (comparison peer only; never needed to run labflux).

Writes the LIGGGHTS input of the settled-bed scene from the same scene file (the commands of
the reference's ``bed/settle.in`` and ``bed/time.in``), settles once into a cached restart, and
times a run on N MPI ranks from the "Loop time of ..." line.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from labflux.sim.dem.scene import Scene

_COMMON = """\
neighbor {skin} bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype {E}
fix m2 all property/global poissonsRatio peratomtype {nu}
fix m3 all property/global coefficientRestitution peratomtypepair 1 {e}
fix m4 all property/global coefficientFriction peratomtypepair 1 {mu}
pair_style gran model hertz tangential history
pair_coeff * *
timestep {dt}
fix gravi all gravity {g} vector 0.0 0.0 -1.0
fix zwall all wall/gran model hertz tangential history primitive type 1 zplane 0.0
"""

_SETTLE = """\
atom_style granular
atom_modify map array
boundary p p f
newton off
communicate single vel yes
processors * * 1
units si
region reg block 0 {L} 0 {L} 0 {ztop} units box
create_box 1 reg
{common}
lattice sc {a}
region fill block 0 {L} 0 {L} {z0} {z1} units box
create_atoms 1 region fill
displace_atoms all random {j} {j} {j} {seed} units box
set group all diameter {d} density {rho}
fix integr all nve/sphere
thermo_modify norm no lost error
run {nsettle}
write_restart {rst}
"""

_TIME = """\
atom_modify map array
newton off
communicate single vel yes
processors * * 1
read_restart {rst}
{common}
fix integr all nve/sphere
thermo 1000
thermo_modify norm no lost error
run {nsteps}
"""


def available() -> bool:
    return shutil.which("liggghts") is not None and shutil.which("mpirun") is not None


def _fmt(scene: Scene, dt: float) -> dict:
    g, c, f = scene.grains, scene.container, scene.fill
    skin = (scene.run.skin_mm or 0.2 * g.diameter_mm) * 1e-3
    common = _COMMON.format(
        skin=skin, E=g.youngs_modulus_pa, nu=g.poisson_ratio, e=g.restitution, mu=g.friction, dt=dt, g=scene.run.g_m_s2
    )
    return dict(
        common=common,
        L=c.box_x_mm * 1e-3,
        ztop=max(0.06, 1.2 * f.z_high_mm * 1e-3),
        a=scene.lattice_spacing_m(),
        z0=f.z_low_mm * 1e-3,
        z1=f.z_high_mm * 1e-3,
        j=f.jitter_mm * 1e-3,
        seed=f.seed,
        d=g.diameter_mm * 1e-3,
        rho=g.density_kg_m3,
    )


def _mpirun(ranks: int, script: Path, log: Path, cwd: Path) -> None:
    cmd = [
        "mpirun",
        "--allow-run-as-root",
        "-np",
        str(ranks),
        "liggghts",
        "-nocite",
        "-echo",
        "none",
        "-screen",
        "none",
        "-in",
        str(script),
        "-log",
        str(log),
    ]
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"LIGGGHTS failed ({r.returncode}): {r.stderr[-400:]}")


def settled_restart(scene: Scene, workdir: Path, ranks: int = 2) -> Path:
    """Settle the lattice bed in LIGGGHTS (once; the restart is kept in ``workdir``)."""
    dt = scene.resolved_dt()
    workdir.mkdir(parents=True, exist_ok=True)
    rst = workdir / f"bed-{scene.hash()}.restart"
    if rst.exists():
        return rst
    p = _fmt(scene, dt)
    script = workdir / "settle.in"
    script.write_text(_SETTLE.format(nsettle=int(round(scene.run.settle_s / dt)), rst=rst, **p))
    _mpirun(ranks, script, workdir / "settle.log", workdir)
    return rst


_LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")


def time_bed(scene: Scene, rst: Path, workdir: Path, ranks: int, nsteps: int) -> dict:
    p = _fmt(scene, scene.resolved_dt())
    script = workdir / "time.in"
    script.write_text(_TIME.format(rst=rst, nsteps=nsteps, **p))
    log = workdir / f"time_np{ranks}.log"
    _mpirun(ranks, script, log, workdir)
    matches = list(_LOOP.finditer(log.read_text()))
    if not matches:
        raise RuntimeError(f"no 'Loop time' line in {log}")
    m = matches[-1]  # the last run's
    t, procs, steps, atoms = float(m.group(1)), int(m.group(2)), int(m.group(3)), int(m.group(4))
    return dict(loop_s=t, ranks=procs, steps=steps, n_particles=atoms, particle_steps_per_s=atoms * steps / t)
