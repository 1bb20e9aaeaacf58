"""labflux: instrument control, simulation and analysis for granular flux from a shaken vessel.

From Python: ``labflux.run``, ``labflux.campaign``, ``labflux.open_run``, ``labflux.runs``, ``labflux.load_protocol``
(``labflux.api``); bad input raises ``labflux.UserError``, a damaged run file ``labflux.DataError``;
``labflux.verify`` checks a run folder's files; ``labflux.stop`` stops a run by its folder and
``labflux.shaker_off`` switches a rig file's generator off (both say "off" only when confirmed).
They are imported on first use, so ``import labflux`` and the ``labflux`` command stay fast.
"""

from labflux.version import __version__

_API = ("run", "campaign", "open_run", "runs", "load_protocol", "verify", "stop", "shaker_off", "Run")
_ERRORS = ("UserError", "DataError", "RigFault", "LabfluxError")
__all__ = [*_ERRORS, *_API, "__version__"]


def __getattr__(name):
    if name in _API:
        from labflux import api

        return getattr(api, name)
    if name in _ERRORS:
        from labflux import errors

        return getattr(errors, name)
    raise AttributeError(f"module 'labflux' has no attribute {name!r}")
