"""The hardware backend: a rig file (ports, serial settings, sensors, limits) → a ``Rig`` of
real drivers, with the closed Γ loop making the generator and the accelerometers a shaker.

A rig file (TOML, lab units, every key but the ports optional)::

    [balance]                       # Mettler Toledo MT-SICS
    port = "/dev/ttyUSB0"           # or socket://HOST:PORT through a serial server
    baudrate = 9600
    xonxoff = true
    rate_hz = 10                    # the balance's configured output rate
    capacity_g = 6200
    readability_g = 0.01

    [generator]                     # Keysight 33500B/33220A driving the amplifier
    port = "socket://192.168.1.20:5025"
    channel = 1                     # 33500B: SOUR1/OUTP1; 0 for a 33220A
    max_vpp = 5.0                   # amplifier input limit
    nominal_gain_gamma_per_vpp = 2.0  # sets the loop-check level only

    [digitizer]
    port = "socket://192.168.1.21:5025"

    [[sensors]]                     # exactly two: a, then b
    serial_number = "A1234"
    sensitivity_mv_per_g = 100.3
    calibrated = "2026-03-01"
    [[sensors]]
    serial_number = "A1235"
    sensitivity_mv_per_g = 99.1

    [envelope]                      # as the simulated rig's
    max_stroke_mm = 12.0

    [loop]                          # optional: labflux.control.LoopSettings fields
    gain_k = 0.6

    [operator]
    mode = "prompt"                 # a person does the steps; "emulator" for labflux emulate

    [clock]
    time_scale = 1.0                # > 1 only with emulated instruments (labflux emulate)
"""

from __future__ import annotations

import json
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflux.errors import UserError
from labflux.hal import Rig
from labflux.rigspec import BalanceSpec, RigSpec


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SerialFields(_Model):
    port: str = Field(min_length=1, description="device path or URL (socket://HOST:PORT)")
    baudrate: int = Field(9600, ge=50, le=921600)
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    xonxoff: bool = False
    rtscts: bool = False
    line_end: Literal["CRLF", "CR", "LF"] = "CRLF"
    timeout_s: float = Field(1.0, gt=0, le=60)

    def settings(self):
        from labflux.drivers.transport import SerialSettings

        return SerialSettings(self.baudrate, self.bytesize, self.parity, self.stopbits, self.xonxoff, self.rtscts,
                              self.line_end)


class HardwareBalance(BalanceSpec, SerialFields):
    driver: Literal["mtsics"] = "mtsics"
    stable_timeout_s: float = Field(5.0, gt=0, le=120)


class GeneratorConfig(SerialFields):
    channel: int = Field(1, ge=0, le=2, description="33500B channel (SOUR<n>); 0: no prefix (33220A)")
    min_vpp: float = Field(0.01, gt=0)
    max_vpp: float = Field(5.0, gt=0, le=20, description="the amplifier's input limit")
    nominal_gain_gamma_per_vpp: float = Field(2.0, gt=0, description="sets the loop-check level only")

    @model_validator(mode="after")
    def _ordered(self):
        if self.min_vpp >= self.max_vpp:
            raise ValueError("min_vpp must be below max_vpp")
        return self


class DigitizerConfig(SerialFields):
    max_sample_rate_hz: float = Field(100_000.0, gt=0)
    cycles: int = Field(2, ge=1, le=50, description="whole cycles per measurement")
    min_window_s: float = Field(0.02, gt=0, le=10)


class SensorConfig(_Model):
    sensitivity_mv_per_g: float = Field(gt=0, le=10_000, description="from the calibration certificate")
    serial_number: str = ""
    calibrated: str = ""


class LoopConfig(_Model):
    model_config = ConfigDict(extra="forbid", frozen=True)
    gain_k: float | None = Field(None, gt=0, le=1)
    max_step_db: float | None = Field(None, gt=0, le=3)
    settled_db: float | None = Field(None, gt=0, le=1)
    settled_updates: int | None = Field(None, ge=1, le=20)
    plant_settle_s: float | None = Field(None, ge=0, le=5)
    mismatch_warn_fraction: float | None = Field(None, gt=0, le=1)
    mismatch_abort_fraction: float | None = Field(None, gt=0, le=1)
    phase_warn_deg: float | None = Field(None, gt=0, le=180)
    phase_abort_deg: float | None = Field(None, gt=0, le=180)
    abort_deviation_db: float | None = Field(None, gt=0, le=20)
    ramp_down_s: float | None = Field(None, ge=0, le=60)

    def settings(self):
        from labflux.control import LoopSettings

        return LoopSettings(**{k: v for k, v in self.model_dump().items() if v is not None})


class OperatorConfig(_Model):
    mode: Literal["prompt", "emulator"] = "prompt"
    port: str | None = Field(None, description="emulator mode: the emulator's operator socket")

    @model_validator(mode="after")
    def _port(self):
        if self.mode == "emulator" and not self.port:
            raise ValueError("mode = \"emulator\" needs port = \"socket://127.0.0.1:PORT\"")
        return self


class ClockConfig(_Model):
    time_scale: float = Field(1.0, gt=0, le=1000, description="> 1 only with emulated instruments")


class HardwareRigConfig(RigSpec):
    balance: HardwareBalance
    generator: GeneratorConfig
    digitizer: DigitizerConfig
    sensors: list[SensorConfig] = Field(min_length=2, max_length=2)
    loop: LoopConfig = LoopConfig()
    operator: OperatorConfig = OperatorConfig()
    clock: ClockConfig = ClockConfig()
    traffic_log: str | None = Field(None, description="file to log every byte on every link")


def load_hardware_config(path: str | Path) -> HardwareRigConfig:
    """Read and check a rig file; a bad one raises ``UserError`` naming the file and field."""
    from labflux.tomlfile import load_model

    return load_model(Path(path), HardwareRigConfig, what="rig file")


# --- operators -------------------------------------------------------------------------------


def _step_dict(step) -> dict:
    if is_dataclass(step):
        return json.loads(json.dumps(asdict(step), default=str))
    return dict(step) if isinstance(step, dict) else {"kind": str(step)}


class EmulatorOperator:
    """Operator steps done by the emulated rig (``labflux emulate``): sent over its socket."""

    def __init__(self, transport):
        self.transport = transport

    def perform(self, step) -> None:
        from labflux.drivers.errors import ProtocolError

        reply = self.transport.query(json.dumps(_step_dict(step)), timeout_s=max(self.transport.timeout_s, 5.0))
        if reply.strip() != "OK":
            raise ProtocolError(f"emulated operator refused the step: {reply!r}")


# --- the rig ---------------------------------------------------------------------------------


class LoopAccelerometers:
    """The ``Accelerometers`` role on hardware: while the shaker is driven each reading is a
    loop update (Γ held on target, abort checks armed); otherwise a plain measurement."""

    def __init__(self, loop):
        self.loop = loop

    def read(self):
        return self.loop.read()


def build_hardware_rig(config: HardwareRigConfig | str | Path) -> Rig:
    """Open every instrument of the rig file, identify it, and bundle them as a ``Rig``.

    ``config`` is a loaded ``HardwareRigConfig`` or the path of a rig file. An instrument
    that is silent or is not what the file says raises ``UserError`` naming the port, with
    everything opened so far closed again.
    """
    if not isinstance(config, HardwareRigConfig):
        config = load_hardware_config(config)
    from labflux.drivers.clock import MonotonicClock
    from labflux.drivers.digitizer import DigitizerAccelerometers, ScpiDigitizer, SensorCalibration
    from labflux.drivers.errors import DriverError
    from labflux.drivers.generator import ScpiGenerator
    from labflux.drivers.mtsics import MtSicsBalance
    from labflux.drivers.transport import Transport
    from labflux.control import GammaLoop

    clock = MonotonicClock(config.clock.time_scale)
    log = open(config.traffic_log, "a", encoding="utf-8") if config.traffic_log else None
    opened: list = []

    def open_link(section: str, c: SerialFields) -> Transport:
        try:
            t = Transport(c.port, c.settings(), timeout_s=c.timeout_s, traffic_log=log, name=f"{section} {c.port}")
        except DriverError as exc:
            raise UserError(f"[{section}] port = {c.port!r}: {exc}") from None
        opened.append(t)
        return t

    try:
        b = config.balance
        balance = MtSicsBalance(open_link("balance", b), clock=clock, rate_hz=b.rate_hz,
                                capacity_kg=b.capacity_g * 1e-3, readability_kg=b.readability_g * 1e-3,
                                stable_timeout_s=b.stable_timeout_s)
        g = config.generator
        generator = ScpiGenerator(open_link("generator", g), channel=g.channel or None, min_vpp=g.min_vpp,
                                  max_vpp=g.max_vpp)
        d = config.digitizer
        digitizer = ScpiDigitizer(open_link("digitizer", d), time_scale=config.clock.time_scale,
                                  max_sample_rate_hz=d.max_sample_rate_hz)
        for section, inst in (("balance", balance), ("generator", generator), ("digitizer", digitizer)):
            try:
                inst.identify()
            except DriverError as exc:
                raise UserError(f"[{section}] port = {inst.transport.url!r}: {exc}") from None
        if generator.read_output():
            generator.vpp = generator.query_number(generator._src("VOLT?"))
            generator.ramp_off()
        sensors = DigitizerAccelerometers(
            digitizer,
            tuple(SensorCalibration(s.sensitivity_mv_per_g, s.serial_number, s.calibrated) for s in config.sensors),
            clock=clock, cycles=d.cycles, min_window_s=d.min_window_s,
        )
        loop = GammaLoop(generator, sensors, clock, config.envelope, nominal_gain=g.nominal_gain_gamma_per_vpp,
                         settings=config.loop.settings())
        if config.operator.mode == "emulator":
            operator = EmulatorOperator(open_link("operator", SerialFields(port=config.operator.port)))
        else:
            from labflux.protocol.operator import ConsoleOperator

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
        accelerometers=LoopAccelerometers(loop),
        clock=clock,
        operator=operator,
        backend="hardware",
        description=description,
        closers=[close_all],
    )
