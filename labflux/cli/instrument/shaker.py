"""``labflux instrument shaker off|set`` and ``accelerometers read``.

``shaker set`` brings the shaker up by hand through the closed Γ loop of the rig file
(envelope checked first), holds it for ``--seconds`` (or until Ctrl-C) and then ramps it down
and switches it off; whatever ends the hold (the time, Ctrl-C, SIGTERM, a fault), the output
is ramped down and off, and "off" is printed only when the generator answers that it is.
"""

from __future__ import annotations

import math
import sys

from labflux.backends.hardware import Links, guardian_of, make_loop, make_sensors, open_instrument, rig_clock
from labflux.cli.instrument.common import first_line, load_rig, section
from labflux.drivers.errors import DriverError
from labflux.errors import LabfluxError, UserError
from labflux.hal import SettleCriteria, VibrationReading, settle_update_floor
from labflux.running.shutdown import sigterm_as_interrupt
from labflux.safety.emergency import generator_off
from labflux.safety.stop_request import StopListener


def off_command(args) -> int:
    """The emergency off (``emergency.generator_off``): never refused; a port held by a run asks
    the run to stop. Exit 0 only when the generator answered that its output is off."""
    sec = section(args, "generator")
    if args.channel is not None:
        sec = sec.model_copy(update={"channel": args.channel})
    if not (math.isfinite(args.wait_s) and 0 < args.wait_s <= 600):
        raise UserError(f"--wait-s must be in (0, 600] s (got {args.wait_s:g})")
    report = generator_off(sec, answer_s=args.wait_s)
    for line in report.lines[:-1]:
        print(line, flush=True)
    print(report.lines[-1], file=sys.stdout if report.state == "off" else sys.stderr, flush=True)
    return report.exit_status


def _need_rig(args, what: str):
    rig = load_rig(args)
    if rig is None:
        raise UserError(
            f"{what} needs the rig file (generator, digitizer, sensors, envelope): "
            f"labflux instrument --rig RIG.toml {what} ..."
        )
    return rig


def _open_loop(rig):
    links = Links(rig.traffic_log)
    clock = None
    try:
        # the emulated world's clock when the rig file names one ([clock] port), as a run reads
        # it: a settle's rig seconds are the world's, not the wall clock times the scale, which
        # a busy machine's starved process saw pass in a few loop updates ("not settled")
        clock = rig_clock(rig, links)
        generator = open_instrument("generator", rig.generator, links, clock)
        digitizer = open_instrument("digitizer", rig.digitizer, links, clock)
        return links, generator, make_loop(rig, generator, digitizer, clock), clock
    except BaseException:
        getattr(clock, "close", lambda: None)()
        links.close()
        raise


def _describe(reading, sensors) -> str:
    a, b = sensors
    mean = 0.5 * (reading.gamma_a + reading.gamma_b)
    agree = abs(reading.gamma_a - reading.gamma_b) / mean * 100 if mean > 0 else math.nan
    return (
        f"Γ_a = {reading.gamma_a:.3f} ({a.serial_number or 'sensor a'}), Γ_b = {reading.gamma_b:.3f} "
        f"({b.serial_number or 'sensor b'}), phase b−a = {reading.phase_deg_b:+.1f}°, agree within {agree:.1f} %"
    )


def set_command(args) -> int:
    rig = _need_rig(args, "shaker set")
    for name, value, lo, hi in (
        ("--frequency-hz", args.frequency_hz, 0, math.inf),
        ("--gamma", args.gamma, 0, math.inf),
        ("--seconds", args.seconds, 0, 86_400),
    ):
        if value is not None and not (math.isfinite(value) and lo < value <= hi):
            raise UserError(
                f"{name} must be a positive number{'' if hi == math.inf else f' up to {hi:g}'} (got {value:g})"
            )
    problems = rig.envelope.drive_problems(args.frequency_hz, args.gamma)
    if problems:
        raise UserError(
            f"f = {args.frequency_hz:g} Hz, Γ = {args.gamma:g} is outside the rig file's envelope: "
            + "; ".join(problems)
        )
    links, generator, loop, clock = _open_loop(rig)
    status = 0
    # a process of its own switches the output off if this one dies with it on (kill -9, a crash)
    guardian = guardian_of(rig)
    # an emergency off from another terminal (instrument shaker off, on this generator) ends the hold
    listener = StopListener(lambda request: None, generator.emergency_off).start()
    try:
        with sigterm_as_interrupt():
            try:
                generator.ramp_off_if_on()
                loop.drive(args.frequency_hz, args.gamma)
                # over emulators on a busy machine the timeout's rig seconds passed in a few
                # updates and the hold ended "not settled" (the run's settles had the floor already)
                criteria = SettleCriteria(
                    args.tolerance_db, 1.0, args.settle_timeout_s, min_updates=settle_update_floor(clock)
                )
                report = loop.wait_settled(criteria)
                print(
                    f"settled at f = {args.frequency_hz:g} Hz in {report.elapsed_s:.1f} s: "
                    f"{_describe(loop.read(), loop.sensors.sensors)}",
                    flush=True,
                )
                t_end = clock.now() + args.seconds if args.seconds else math.inf
                next_print = clock.now() + 1.0
                while clock.now() < t_end:
                    if listener.requested:
                        print(
                            f"stop requested by process {(listener.request or {}).get('from_pid')}: ramping down",
                            file=sys.stderr,
                            flush=True,
                        )
                        status = 130
                        break
                    reading = loop.read()  # each reading is a loop update: Γ held, abort checks armed
                    guardian.beat("instrument shaker set: holding")
                    if clock.now() >= next_print:
                        print(f"  t = {clock.now():.1f} s: {_describe(reading, loop.sensors.sensors)}", flush=True)
                        next_print += 1.0
            except KeyboardInterrupt:
                print("interrupted: ramping down", file=sys.stderr, flush=True)
                status = 130
    except LabfluxError as exc:
        print(f"labflux: {type(exc).__name__}: {first_line(exc)}", file=sys.stderr, flush=True)
        status = 3
    finally:
        status = _ramp_down_and_confirm(loop, generator, rig, status)
        getattr(clock, "close", lambda: None)()
        links.close()  # first: the asker then finds the port free
        guardian.end("off" if generator.output_state == "off" else "unknown")
        listener.close(
            "off" if generator.output_state == "off" else "unknown",
            "instrument shaker set ramped down: output "
            # not UNKNOWN to the asker: it asks the generator itself next, and says its answer last
            + ("off (confirmed by the generator)" if generator.output_state == "off" else "not confirmed off"),
        )
    return status


def _ramp_down_and_confirm(loop, generator, rig, status: int) -> int:
    """Ramp down and off; print the state the generator confirms (or UNKNOWN)."""
    try:
        loop.stop()
        off = not generator.read_output()
    except (DriverError, Exception) as exc:  # noqa: BLE001 - the state is then unknown, said so
        print(
            f"the shaker's output state is UNKNOWN ({type(exc).__name__}: {first_line(exc)}): "
            "switch the amplifier off by hand",
            file=sys.stderr,
            flush=True,
        )
        return 3
    if not off:
        print(
            f"[generator] {rig.generator.port}: still reports its output on: switch the amplifier off",
            file=sys.stderr,
            flush=True,
        )
        return 3
    print("ramped down and off (confirmed by the generator)", flush=True)
    return status


def accelerometers_read_command(args) -> int:
    """Γ on both sensors at the drive frequency, their phase and agreement (nothing driven)."""
    rig = _need_rig(args, "accelerometers read")
    if not (math.isfinite(args.frequency_hz) and args.frequency_hz > 0):
        raise UserError(f"--frequency-hz must be a positive number (got {args.frequency_hz:g})")

    clock = rig_clock(rig)
    links = Links(rig.traffic_log)
    try:
        digitizer = open_instrument("digitizer", rig.digitizer, links, clock)
        sensors = make_sensors(rig, digitizer, clock)
        m = sensors.measure(args.frequency_hz)
    except DriverError as exc:
        raise UserError(f"[digitizer] {rig.digitizer.port}: {first_line(exc)}") from None
    finally:
        links.close()

    reading = VibrationReading(m.t_s, args.frequency_hz, m.gamma_a, m.gamma_b, m.phase_deg_b)
    d = m.diagnostics()
    print(
        f"at {args.frequency_hz:g} Hz: {_describe(reading, sensors.sensors)}; 2f/3f distortion "
        f"{d['a']['distortion'] * 100:.1f} % / {d['b']['distortion'] * 100:.1f} % "
        f"[{digitizer.identity.model if digitizer.identity else '?'}]"
    )
    return 0
