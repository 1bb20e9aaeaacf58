"""labflux: instrument control, simulation and analysis for granular flux from a shaken vessel.

From Python: ``labflux.run``, ``labflux.open_run``, ``labflux.runs``, ``labflux.load_protocol``
(``labflux.api``); bad input raises ``labflux.UserError``. They are imported on first use, so
``import labflux`` and the ``labflux`` command stay fast.
"""

from labflux.version import __version__

_API = ("run", "open_run", "runs", "load_protocol", "Run")
__all__ = ["UserError", "RigFault", "LabfluxError", *_API, "__version__"]


def __getattr__(name):
    if name in _API:
        from labflux import api

        return getattr(api, name)
    if name in ("UserError", "RigFault", "LabfluxError"):
        from labflux import errors

        return getattr(errors, name)
    raise AttributeError(f"module 'labflux' has no attribute {name!r}")
