"""The live view of a run (``labflux watch``, ``labflux run --live``), from the run folder alone:
``frame`` reads what to show, ``render`` draws it (text or matplotlib), ``live`` refreshes it."""

from labflux.watch.frame import CurrentRepeat, Frame, PointFlux, read_frame
from labflux.watch.live import LiveView, live_view, start_live_view
from labflux.watch.render import render_text

__all__ = ["CurrentRepeat", "Frame", "LiveView", "PointFlux", "live_view", "read_frame", "render_text",
           "start_live_view"]
