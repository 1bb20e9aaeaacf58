"""The live view of a run (``labflux watch``, ``labflux run --live``), from the run folder alone:
``frame`` reads what to show, ``render`` draws it (text or matplotlib), ``live`` refreshes it."""

import importlib

#: name → the module that defines it; imported on first use, so ``labflux --help`` stays fast
_WHERE = {
    "CurrentRepeat": "frame",
    "Frame": "frame",
    "PointFlux": "frame",
    "read_frame": "frame",
    "LiveView": "live",
    "live_view": "live",
    "start_live_view": "live",
    "render_text": "render",
}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f"labflux.watch.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'labflux.watch' has no attribute {name!r}")
