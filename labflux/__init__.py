"""labflux: instrument control, simulation and analysis for granular flux from a shaken vessel."""

__version__ = "0.1.0"
