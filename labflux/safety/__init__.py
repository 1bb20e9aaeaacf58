"""What stops the shaker, whoever asks: ``stop_request`` (a stop asked from another process: the
request and answer files, the holder's ``StopListener``, ``ask_to_stop``, ``StopRequested``),
``stop_run`` (a run by its folder, ``labflux stop RUN_DIR``), ``emergency`` (the generator
switched off over its port, ``labflux instrument shaker off``), ``watchdog`` (a stalled run
stopped from outside its loop), ``guardian`` (a process of its own beside every hardware run
and ``shaker set``: the output off when the run is gone with it on) and ``pulse`` (the run's
heartbeat as a file the guardian reads).

The CLI, the Python API and the runner reach the same code here. Safety knows the store, the
TOML checks, the roles, the errors and the drivers (``emergency`` only); never running,
planning, a backend or the simulator. Nothing is imported here, so the runner's
``stop_request`` and ``watchdog`` do not load the drivers.
"""
