"""The hardware rig's recovery policy (the rig file's ``[recovery]``, docs/hardware.md):
what ``Rig.recover(fault)`` does on a hardware rig.

1. The generator first, whatever the fault: its output is switched off and confirmed off by
   ``OUTP?``. A generator that does not answer is reconnected with the policy's back-off and
   switched off on the first reconnect that answers; the run then stops (the dangerous case:
   nothing else is touched). Never reached: the output state is "unknown".
2. A lost link (``LinkLost``: dropped, silent, garbage) of the balance or the digitizer:
   both are reconnected (each with the back-off), reset and identified again; the runner then
   redoes the repeat (the loop brings the shaker back to its set-point and settles it).
3. A sensor fault (``SensorFault``): the point stops with the output off; the run goes on to
   the next point only with ``skip_point_on_sensor_fault``.
4. Anything else, or a spent budget (``max_redos_per_repeat``, ``max_recoveries_per_run``):
   stop. Times are rig seconds (the rig clock's ``sleep``).
"""

from __future__ import annotations

import logging

from labflux.errors import LinkLost, RigFault, SensorFault
from labflux.hal import Recovery

log = logging.getLogger("labflux.recovery")


class HardwareRecovery:
    """``recoverer`` of a hardware ``Rig``: ``(fault, attempt) -> Recovery``."""

    def __init__(self, policy, clock, generator, balance, digitizer):
        self.policy = policy
        self.clock = clock
        self.generator = generator
        self.balance = balance
        self.digitizer = digitizer
        self.recoveries = 0

    def __call__(self, fault: BaseException, attempt: int = 1) -> Recovery:
        p = self.policy
        output_state, reconnected = self._output_off()
        if output_state != "off":
            return Recovery(Recovery.STOP, self._unconfirmed_detail(output_state), output_state)
        if reconnected:
            return Recovery(
                Recovery.STOP,
                "the generator's link was lost; it answered again after a reconnect and "
                "its output is confirmed off (OUTP? 0); the run stops: check the generator and resume",
                "off",
            )
        if isinstance(fault, SensorFault):
            if p.skip_point_on_sensor_fault:
                return Recovery(
                    Recovery.SKIP_POINT,
                    f"sensor fault, output confirmed off; skipping the point "
                    f"([recovery] skip_point_on_sensor_fault): {fault}",
                    "off",
                )
            # the fault's own message comes before this detail (the runner joins them): not again here
            return Recovery(
                Recovery.STOP,
                "sensor fault, output confirmed off; the run stops ([recovery] skip_point_on_sensor_fault = false)",
                "off",
            )
        if not isinstance(fault, LinkLost):
            return Recovery(Recovery.STOP, "a fault the run cannot go on after; output confirmed off", "off")
        if attempt > p.max_redos_per_repeat:
            return Recovery(
                Recovery.STOP,
                f"this repeat was abandoned {attempt - 1} times "
                f"([recovery] max_redos_per_repeat = {p.max_redos_per_repeat}); output confirmed off",
                "off",
            )
        if self.recoveries >= p.max_recoveries_per_run:
            return Recovery(
                Recovery.STOP,
                f"{self.recoveries} recoveries in this run "
                f"([recovery] max_recoveries_per_run = {p.max_recoveries_per_run}); output confirmed off",
                "off",
            )
        self.recoveries += 1
        for role, inst in (("balance", self.balance), ("digitizer", self.digitizer)):
            tries, last = self._with_backoff(lambda inst=inst: self._reconnect(inst))
            if last is not None:
                return Recovery(
                    Recovery.STOP,
                    f"the {role} did not come back after {tries} reconnect tries within "
                    f"{p.reconnect_window_s:g} s ({last}); output confirmed off",
                    "off",
                )
            if tries > 1:
                log.warning("%s reconnected after %d tries", role, tries)
        return Recovery(
            Recovery.REDO,
            f"links reconnected after {type(fault).__name__}: {fault}; output confirmed off; redoing the repeat",
            "off",
        )

    # -- pieces -----------------------------------------------------------------------------------

    def _with_backoff(self, attempt) -> tuple[int, Exception | None]:
        """Call ``attempt()`` until it returns, the waits between tries doubling over the
        policy's window. Returns (tries, the last error or None)."""
        delays = [0.0] + self.policy.backoff_delays_s()
        last: Exception | None = None
        for i, wait_s in enumerate(delays, start=1):
            self.clock.sleep(wait_s)
            try:
                attempt()
                return i, None
            except RigFault as exc:
                last = exc
                log.warning("reconnect try %d of %d failed: %s", i, len(delays), exc)
        return len(delays), last

    @staticmethod
    def _reconnect(inst) -> None:
        t = inst.transport
        t.reconnect(attempts=1, delay_s=0.0)
        reset = getattr(inst, "reset", None) if hasattr(inst, "lines") else None  # a balance: cancel a stream
        if reset is not None:
            reset()
        t.discard_input()
        inst.identify()
        set_up = getattr(inst, "set_up", None)
        if set_up is not None:
            set_up()

    def _output_off(self) -> tuple[str, bool]:
        """Switch the generator's output off and confirm it (``OUTP?``), reconnecting it with the
        back-off when it does not answer. Returns (output state, whether it needed a reconnect)."""
        gen = self.generator
        try:
            if gen.read_output():
                gen.output_off_now()
            return gen.output_state, False
        except RigFault as exc:
            log.error("the generator does not answer (%s): its output state is UNKNOWN; reconnecting", exc)

        def off_on_reconnect():
            gen.transport.reconnect(attempts=1, delay_s=0.0)
            gen.output_off_now()  # first thing on the new link, then OUTP?
            if gen.output_state != "off":
                raise LinkLost(f"{gen.transport.name}: no OUTP? 0 after OUTP OFF")

        tries, last = self._with_backoff(off_on_reconnect)
        if last is not None:  # an "off" here is the state before the link was lost, not confirmed since
            return ("unknown" if gen.output_state == "off" else gen.output_state), True
        log.warning("generator reconnected after %d tries; output confirmed off", tries)
        return "off", True

    @staticmethod
    def _unconfirmed_detail(state: str) -> str:
        return (
            f"the generator could not be reached: its output state is {state.upper()} — switch the amplifier "
            "off by hand; the run stops"
        )
