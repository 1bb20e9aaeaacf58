"""The benches behind ``labflux bench ...``: one module a bench, each printing its figures
(timing is never a test). Their parsers are in ``labflux.cli.bench``.

``campaign``, ``estimator``, ``design``, ``references``, ``gamma_loop``, ``link``, ``faults``,
``night``, ``timescale``, ``serve``, and the DEM's: ``dem_throughput``, ``dem_error``, ``dem_stress``, ``dem_sweep`` and
``dem_beverloo`` (beverloo and calibrate, which share the result cache and the fit). ``children`` is no
bench: the processes a bench starts beside itself (``--busy N``), SIGINT at its default.
"""
