"""A discrete-element model of the grains near the hole (issue 4).

``scene`` (TOML scene files), ``contact`` (Hertz–Mindlin closed forms and the dt rule),
``kernels`` (numba), ``engine`` (state and time stepping), ``fill`` (the grains before the
settle), ``cache`` (settled beds and scene results on disk), ``observe`` (what a scene records),
``steady_flux`` (the flux estimate and clog detection), ``runner`` (settle, flow, stopping
rule), ``parameters`` (``DemParameters``, the ``[dem]`` rig section), ``state_scene`` (the scene
of a FlowState), ``progress`` (the progress line), ``model`` (the ``dem`` flux model), ``gas``
(the energy checks' gas), ``liggghts`` (LIGGGHTS side by side) and ``cli`` (``labflux
simulate``). The benches (``labflux bench dem``) are in ``labflux.bench``.
"""

import os as _os
import sys as _sys

# numba's TBB pool stalls badly when the cores are shared with other work (measured here:
# 7x slower on 2 threads than on 1 under a load of 3 on 2 cores); GNU OpenMP does not.
# Set without importing numba, so that reading a rig file's [dem] section stays cheap.
if "NUMBA_THREADING_LAYER" not in _os.environ:
    if "numba" in _sys.modules:
        _sys.modules["numba"].config.THREADING_LAYER = "omp"
    else:
        _os.environ["NUMBA_THREADING_LAYER"] = "omp"
