"""The hardware backend: a rig file → a ``Rig`` of real drivers, with the closed Γ loop making
the generator and the accelerometers a shaker (the rig file: ``hardware_config``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from pathlib import Path

from labflux.backends import calibration_checks
from labflux.backends.calibration_config import records as calibration_records
from labflux.backends.calibration_config import refuse_expired, sensor_roles, today_utc
from labflux.backends.hardware_config import HardwareRigConfig, SerialFields, load_hardware_config
from labflux.backends.operators import ConsoleOperator, EmulatorOperator
from labflux.backends.recovery import HardwareRecovery
from labflux.calibration import CalibrationRecords
from labflux.control import GammaLoop
from labflux.drivers import registry
from labflux.drivers.clock import MonotonicClock, ServedClock, in_process_clock
from labflux.drivers.digitizer import DigitizerAccelerometers, SensorCalibration
from labflux.drivers.errors import DriverError
from labflux.drivers.transport import open_transport
from labflux.errors import UserError
from labflux.flux_model import ContinuumFluxModel, FluxModel
from labflux.hal import Operator, Rig, SetupSI


class Links:
    """The links a session opened, closed together; ``open(section_name, fields)`` opens one
    through ``open_transport`` (a port that cannot be opened is a ``UserError`` naming it)."""

    def __init__(self, traffic_log: str | None = None):
        self.log = open(traffic_log, "a", encoding="utf-8") if traffic_log else None
        self.opened: list = []

    def open(self, section: str, c: SerialFields):
        try:
            t = open_transport(
                c.port, c.settings(), timeout_s=c.timeout_s, traffic_log=self.log, name=f"{section} {c.port}"
            )
        except DriverError as exc:
            raise UserError(f"[{section}] port = {c.port!r}: {exc}") from None
        self.opened.append(t)
        return t

    def close(self) -> None:
        for t in self.opened:
            t.close()
        if self.log is not None:
            self.log.close()
            self.log = None


def open_instrument(kind: str, section, links: Links, clock, identify: bool = True):
    """The ``kind`` driver the rig file's section names, on its link, identified (an
    instrument that is silent or not what the section says is a ``UserError`` naming it)."""
    inst = registry.get(kind, section.driver).open(links.open(kind, section), section, clock)
    if identify:
        try:
            inst.identify()
        except DriverError as exc:
            raise UserError(f"[{kind}] port = {section.port!r}: {exc}") from None
    return inst


def make_sensors(config: HardwareRigConfig, digitizer, clock):
    """The two accelerometers of the rig file on its digitizer (certificates, conditioner gain)."""
    d = config.digitizer
    a, b = (SensorCalibration(s.sensitivity_mv_per_g, s.serial_number, s.calibrated) for s in config.sensors)
    return DigitizerAccelerometers(
        digitizer,
        (a, b),
        clock=clock,
        cycles=d.cycles,
        min_window_s=d.min_window_s,
        conditioner_gain=d.conditioner_gain,
    )


def make_loop(config: HardwareRigConfig, generator, digitizer, clock):
    """The closed Γ loop over the rig file's generator, digitizer and sensors."""
    return GammaLoop(
        generator,
        make_sensors(config, digitizer, clock),
        clock,
        config.envelope,
        nominal_gain=config.generator.nominal_gain_gamma_per_vpp,
        settings=config.loop.settings(),
    )


def rig_clock(config: HardwareRigConfig, links: Links | None = None):
    """The rig's clock: the emulated world's, read from its ``[clock] port`` when the rig file
    names one (``labflux emulate``), so that the run counts the world's time and not the wall
    clock times the scale; else monotonic seconds at ``time_scale``."""
    if config.clock.port and (here := in_process_clock(config.clock.port)) is not None:
        return here  # emulators in this very process (a test, a bench): their clock itself
    if config.clock.port and links is not None:
        link = links.open("clock", SerialFields(port=config.clock.port, timeout_s=config.clock.timeout_s))
        try:
            return ServedClock(link, config.clock.time_scale)
        except DriverError as exc:
            raise UserError(f"[clock] port = {config.clock.port!r}: {exc}") from None
    return MonotonicClock(config.clock.time_scale)


def build_hardware_rig(
    config: HardwareRigConfig | str | Path,
    records: CalibrationRecords | None = None,
    checks_setup: SetupSI | None = None,
) -> Rig:
    """Open every instrument of the rig file, identify it, and bundle them as a ``Rig``.

    ``config`` is a loaded ``HardwareRigConfig`` or the path of a rig file. An instrument
    that is silent or is not what the file says raises ``UserError`` naming the port, with
    everything opened so far closed again; so does an expired certificate (``[calibration]``,
    ``records``: the rig file's, read again when not given) and, given ``checks_setup`` (the
    setup the operator steps name: the plan's first), a failed calibration check.
    """
    rig_path = None
    if not isinstance(config, HardwareRigConfig):
        rig_path = Path(config)
        config = load_hardware_config(config)
    if records is None:
        records = calibration_records(config, rig_path)
    links = Links(config.traffic_log)
    clock = None
    try:
        clock = rig_clock(config, links)
        balance = open_instrument("balance", config.balance, links, clock)
        generator = open_instrument("generator", config.generator, links, clock)
        digitizer = open_instrument("digitizer", config.digitizer, links, clock)
        generator.ramp_off_if_on()  # left driven by an earlier session: down and off first
        loop = make_loop(config, generator, digitizer, clock)
        operator: Operator
        if config.operator.mode == "emulator":
            operator = EmulatorOperator(
                links.open("operator", SerialFields(port=config.operator.port)),
                clock,
                wait_s=config.recovery.operator_wait_s,
                reminder_s=config.recovery.operator_reminder_s,
            )
        else:
            operator = ConsoleOperator()
        calibrations = _calibrations(config, records, balance, rig_path)
        if checks_setup is not None:
            calibrations["checks"] = _checks(config, balance, loop.sensors, operator, clock, checks_setup)
    except BaseException:
        getattr(clock, "close", lambda: None)()
        links.close()
        raise

    description = {
        "backend": "hardware",
        "config": config.model_dump(mode="json"),
        "instruments": {
            "balance": asdict(balance.identity) if balance.identity else None,
            "generator": asdict(generator.identity) if generator.identity else None,
            "digitizer": asdict(digitizer.identity) if digitizer.identity else None,
        },
    }

    return Rig(
        recoverer=HardwareRecovery(config.recovery, clock, generator, balance, digitizer),
        balance=balance,
        shaker=loop,
        accelerometers=loop,  # while driven, each reading is a loop update (Γ held, abort checks armed)
        clock=clock,
        operator=operator,
        backend="hardware",
        description=description,
        closers=[getattr(clock, "close", lambda: None), links.close],
        emergency_off=generator.emergency_off,
        watchdog_s=config.watchdog_s,
        calibrations=calibrations,
        start_guardian=partial(guardian_of, config),
    )


def _calibrations(config: HardwareRigConfig, records: CalibrationRecords, balance, rig_path) -> dict:
    """The certificates in force for the rig's instruments (the balance by the serial number it
    reported), refused when one has expired and the rig file does not allow it."""
    day = today_utc()
    roles = sensor_roles(config)
    serial = getattr(balance.identity, "serial_number", "") if balance.identity else ""
    if serial:
        roles = {"balance": ("balance", serial), **roles}
    in_force = records.in_force(roles, day)
    refuse_expired(in_force, records.allow_expired, str(rig_path or "rig file"), day)
    found = {c.role for c in in_force}
    return {
        "checked_on": day.isoformat(),
        "allow_expired": records.allow_expired,
        "certificates": [c.to_manifest() for c in in_force],
        "without_certificate": [f"{role} {number}" for role, (_, number) in roles.items() if role not in found]
        + ([] if serial else ["balance (it reported no serial number)"]),
        "checks": [],
    }


def _checks(config: HardwareRigConfig, balance, sensors, operator, clock, setup: SetupSI) -> list[dict]:
    """The rig file's calibration checks, in order; a failed one raises (one line)."""
    section = config.calibration
    done = []
    if section.check_weight is not None:
        done.append(
            calibration_checks.check_weight(
                section.check_weight, balance, operator, clock, setup, config.balance.readability_g
            )
        )
    if section.back_to_back is not None:
        serials = (config.sensors[0].serial_number, config.sensors[1].serial_number)
        done.append(calibration_checks.back_to_back(section.back_to_back, sensors, serials, operator, setup))
    return done


def guardian_of(config: HardwareRigConfig, run_dir=None, at_least_s: float = 0.0):
    """The shaker's guardian for this process's generator (``labflux.safety.guardian``): a run's
    (``run_dir``) or ``instrument shaker set``'s (None). Its pulse is stale after the rig file's
    ``guardian_stale_s``, or ``at_least_s`` (the run's watchdog deadline and a margin) if longer."""
    from labflux.safety.guardian import start_guardian

    stale_s = max(config.guardian_stale_s, at_least_s)
    return start_guardian(config.generator.model_dump(mode="json"), run_dir, stale_s=stale_s)


class HardwareBackend:
    """The lab's instruments, from the rig file given with ``--rig``."""

    name = "hardware"
    flux_model_name = "hardware"

    def __init__(self, rig_path: Path | None = None, speed: float | None = None, scenes=None, dem_cache=None):
        if scenes is not None or dem_cache is not None:
            raise UserError("--workers, --scheduler, --cluster and --cache apply to the simulated rig's DEM only")
        if speed is not None:
            raise UserError("--speed applies to the simulated rig only")
        if rig_path is None:
            raise UserError("--backend hardware needs --rig RIG.toml (the ports and limits of your instruments)")
        self.rig_path = rig_path
        self.config = load_hardware_config(rig_path)
        self.spec = self.config
        #: the certificates, checked now (an expired accelerometer's stops the run before any port opens)
        self.records = calibration_records(self.config, rig_path)
        day = today_utc()
        refuse_expired(
            self.records.in_force(sensor_roles(self.config), day), self.records.allow_expired, str(rig_path), day
        )
        self._checks_setup: SetupSI | None = None

    def planning_flux_model(self) -> FluxModel:
        return ContinuumFluxModel()  # the paper's laws: the inventory of real grains

    def describe_plan(self, plan) -> list[str]:
        return []

    def before_run(self, plan, status: Callable[[str], None] | None = None) -> None:
        """Nothing to compute ahead (the instruments measure); the calibration checks' steps
        name the plan's first setup."""
        self._checks_setup = plan.points[0].setup if plan.points else None

    def build_rig(self, status: Callable[[str], None] | None = None) -> Rig:
        return build_hardware_rig(self.config, self.records, self._checks_setup)

    def record_run(self, rig: Rig, store) -> None:
        """Nothing beyond the protocol: the instruments' identities are in the manifest's rig."""

    def command_options(self) -> list[str]:
        return ["--backend", "hardware", "--rig", str(self.rig_path)]
