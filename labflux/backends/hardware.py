"""The hardware backend: a rig file → a ``Rig`` of real drivers, with the closed Γ loop making
the generator and the accelerometers a shaker (the rig file: ``hardware_config``).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Callable

from labflux.backends.operators import ConsoleOperator, EmulatorOperator
from labflux.backends.hardware_config import HardwareRigConfig, SerialFields, load_hardware_config
from labflux.errors import UserError
from labflux.flux_model import ContinuumFluxModel, FluxModel
from labflux.hal import Rig


def build_hardware_rig(config: HardwareRigConfig | str | Path) -> Rig:
    """Open every instrument of the rig file, identify it, and bundle them as a ``Rig``.

    ``config`` is a loaded ``HardwareRigConfig`` or the path of a rig file. An instrument
    that is silent or is not what the file says raises ``UserError`` naming the port, with
    everything opened so far closed again.
    """
    if not isinstance(config, HardwareRigConfig):
        config = load_hardware_config(config)
    from labflux.drivers.clock import MonotonicClock
    from labflux.drivers.digitizer import DigitizerAccelerometers, SensorCalibration
    from labflux.drivers.errors import DriverError
    from labflux.drivers import registry
    from labflux.drivers.transport import LineTransport, open_transport
    from labflux.control import GammaLoop

    clock = MonotonicClock(config.clock.time_scale)
    log = open(config.traffic_log, "a", encoding="utf-8") if config.traffic_log else None
    opened: list = []

    def open_link(section: str, c: SerialFields) -> LineTransport:
        try:
            t = open_transport(c.port, c.settings(), timeout_s=c.timeout_s, traffic_log=log, name=f"{section} {c.port}")
        except DriverError as exc:
            raise UserError(f"[{section}] port = {c.port!r}: {exc}") from None
        opened.append(t)
        return t

    try:
        b, g, d = config.balance, config.generator, config.digitizer
        balance = registry.get("balance", b.driver).open(open_link("balance", b), b, clock)
        generator = registry.get("generator", g.driver).open(open_link("generator", g), g, clock)
        digitizer = registry.get("digitizer", d.driver).open(open_link("digitizer", d), d, clock)
        for section, inst in (("balance", balance), ("generator", generator), ("digitizer", digitizer)):
            try:
                inst.identify()
            except DriverError as exc:
                raise UserError(f"[{section}] port = {inst.transport.url!r}: {exc}") from None
        generator.ramp_off_if_on()  # left driven by an earlier session: down and off first
        sensors = DigitizerAccelerometers(
            digitizer,
            tuple(SensorCalibration(s.sensitivity_mv_per_g, s.serial_number, s.calibrated) for s in config.sensors),
            clock=clock, cycles=d.cycles, min_window_s=d.min_window_s, conditioner_gain=d.conditioner_gain,
        )
        loop = GammaLoop(generator, sensors, clock, config.envelope, nominal_gain=g.nominal_gain_gamma_per_vpp,
                         settings=config.loop.settings())
        if config.operator.mode == "emulator":
            operator = EmulatorOperator(open_link("operator", SerialFields(port=config.operator.port)))
        else:
            operator = ConsoleOperator()
    except BaseException:
        for t in opened:
            t.close()
        raise

    def close_all():
        for t in opened:
            t.close()
        if log is not None:
            log.close()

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
        balance=balance,
        shaker=loop,
        accelerometers=loop,  # while driven, each reading is a loop update (Γ held, abort checks armed)
        clock=clock,
        operator=operator,
        backend="hardware",
        description=description,
        closers=[close_all],
    )


class HardwareBackend:
    """The lab's instruments, from the rig file given with ``--rig``."""

    name = "hardware"
    flux_model_name = "hardware"

    def __init__(self, rig_path: Path | None = None, speed: float | None = None):
        if speed is not None:
            raise UserError("--speed applies to the simulated rig only")
        if rig_path is None:
            raise UserError("--backend hardware needs --rig RIG.toml (the ports and limits of your instruments)")
        self.rig_path = rig_path
        self.config = load_hardware_config(rig_path)
        self.spec = self.config

    def planning_flux_model(self) -> FluxModel:
        return ContinuumFluxModel()  # the paper's laws: the inventory of real grains

    def build_rig(self, status: Callable[[str], None] | None = None) -> Rig:
        return build_hardware_rig(self.config)

    def record_run(self, rig: Rig, store) -> None:
        """Nothing beyond the protocol: the instruments' identities are in the manifest's rig."""

    def command_options(self) -> list[str]:
        return ["--backend", "hardware", "--rig", str(self.rig_path)]
