"""A discrete-element model of the grains near the hole (issue 4).

``scene`` (TOML scene files), ``contact`` (Hertz–Mindlin closed forms and the dt rule),
``kernels`` (numba), ``engine`` (state and time stepping), ``analysis`` (steady flux),
``runner`` (settle, flow, stopping rule), ``model`` (the ``dem`` flux model), ``cli``
(``labflux simulate``) and ``bench`` (``labflux bench dem``).
"""

import os as _os

# numba's TBB pool stalls badly when the cores are shared with other work (measured here:
# 7x slower on 2 threads than on 1 under a load of 3 on 2 cores); GNU OpenMP does not.
if "NUMBA_THREADING_LAYER" not in _os.environ:
    import numba as _numba

    _numba.config.THREADING_LAYER = "omp"
