"""How a plan is executed: ``prepare`` (a protocol checked and planned, all a dry run needs),
``session`` (one run from start to end, for ``labflux run`` and ``labflux.run``), ``runner``
(the executor: a handler for each kind of plan step, the run's state in one ``RunState``) and
its handlers (``acquisition``, ``recovery``, ``point_redo``, ``scatter_gate``, ``operator_steps``,
``world_check``, ``resume``, ``shutdown``, ``quality``, ``heartbeat``), ``bed`` (the bed's
depth as the run goes), ``progress`` (the terminal's bar, in lab time) and ``runlog`` (run.log,
``--notify``). The stop request, the emergency off and the watchdog are ``labflux.safety``'s.

Running knows the roles (``labflux.hal``), the backend interface (``labflux.backends``), the
plan (``labflux.protocol``), safety and the store; never a driver nor the simulator.
"""
