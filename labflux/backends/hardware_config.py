"""The hardware rig file: ports, serial settings, sensors and limits, checked before any port
is opened.

A rig file (TOML, lab units, every key but the ports optional)::
    [balance]                       # Mettler Toledo MT-SICS (driver = "sbi": Sartorius SBI)
    driver = "mtsics"
    port = "/dev/ttyUSB0"           # or socket://HOST:PORT, or a VISA resource: ASRL/dev/ttyUSB0::INSTR
    baudrate = 9600
    xonxoff = true
    rate_hz = 10                    # the balance's configured output rate
    capacity_g = 6200
    readability_g = 0.01
    # autoprint = false             # SBI: print menu on manual print (ESC P polled at rate_hz); true: autoprint
    # line_chars = 16               # SBI: 16-character lines, or 22 with ID codes

    [generator]                     # Keysight 33500B/33220A driving the amplifier
    port = "socket://192.168.1.20:5025"   # or "TCPIP0::192.168.1.20::5025::SOCKET", "USB0::0x0957::...::INSTR"
    channel = 1                     # 33500B: SOUR1/OUTP1; 0 for a 33220A
    max_vpp = 5.0                   # amplifier input limit
    nominal_gain_gamma_per_vpp = 2.0  # sets the loop-check level only

    [digitizer]                     # Keysight InfiniiVision X-Series (driver = "scpi": generic)
    driver = "infiniivision"
    port = "TCPIP0::192.168.1.21::INSTR"
    conditioner_gain = 1.0          # the IEPE signal conditioner's gain (V/V)
    volts_full_scale = 2.0          # ±V on screen: Γ_max × S × gain with a margin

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

    [uncertainty]                   # optional: the budget's Type B inputs (labflux.rigspec.UncertaintySpec)
    balance_scale_relative_u = 1e-4 # the balance's mass scale, relative standard uncertainty
    gamma_relative_u = 0.01         # Γ from the accelerometers' calibration, relative
    hole_diameter_tolerance_mm = 0.1
    grain_diameter_relative_tolerance = 0.05
    coverage_factor = 2.0           # U = k u_c

    [recovery]                      # optional: what a run does about a fault (docs/hardware.md)
    reconnect_attempts = 5          # tries to reconnect a link that dropped, fell silent or sent garbage
    reconnect_window_s = 60.0       # ... spread over this long (back-off doubling)
    max_redos_per_repeat = 3        # a repeat abandoned this often: the run stops
    max_recoveries_per_run = 20     # recoveries in one run before it stops
    skip_point_on_sensor_fault = false  # a dead or drifting sensor: stop (false) or go on to the next point
    operator_wait_s = 3600.0        # wait this long for the operator (shaker off), then stop
    operator_reminder_s = 60.0      # say that it is waiting this often

    [calibration]                   # optional: certificates, expiry, checks (labflux.backends.calibration_config)
    allow_expired = false           # an expired certificate stops a hardware run
    # top level, before any table:
    # watchdog_s = 120.0            # no progress this long: the run's watchdog switches off and stops it
    # guardian_stale_s = 180.0      # no heartbeat this long (at least watchdog + 30 s): the guardian switches off
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from labflux.backends.calibration_config import CalibrationConfig
from labflux.control import LoopSettings
from labflux.drivers import registry
from labflux.drivers.link import SerialSettings
from labflux.errors import UserError
from labflux.rigspec import BalanceSpec, RigSpec
from labflux.tomlfile import load_model, read_toml, validate_model


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SerialFields(_Model):
    port: str = Field(min_length=1, description="device path, URL (socket://HOST:PORT) or VISA resource string")
    baudrate: int = Field(9600, ge=50, le=921600)
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    xonxoff: bool = False
    rtscts: bool = False
    line_end: Literal["CRLF", "CR", "LF"] = "CRLF"
    timeout_s: float = Field(1.0, gt=0, le=60)

    def settings(self):
        return SerialSettings(
            self.baudrate, self.bytesize, self.parity, self.stopbits, self.xonxoff, self.rtscts, self.line_end
        )


def _installed(kind: str, name: str) -> str:
    """A rig file's ``driver = NAME``: one of the installed drivers of that kind."""
    try:
        known = registry.names(kind)
    except Exception as exc:  # noqa: BLE001 - a broken plug-in is named in the message
        raise ValueError(str(exc)) from None
    if name not in known:
        raise ValueError(f"no {kind} driver {name!r} is installed (installed: {', '.join(known)})")
    return name


class DriverFields(_Model):
    #: the driver's own settings, for a plug-in driver (``[balance.options]``)
    options: dict[str, Any] = Field(default_factory=dict)


class HardwareBalance(BalanceSpec, SerialFields, DriverFields):
    driver: str = Field("mtsics", description="mtsics (Mettler MT-SICS), sbi (Sartorius SBI) or a plug-in's name")
    stable_timeout_s: float = Field(5.0, gt=0, le=120, description="wait this long for a stable weight")
    autoprint: bool = Field(
        True,
        description="SBI: the print menu is set to autoprint (ESC P starts/stops it); "
        "false: manual print (ESC P: one line)",
    )
    line_chars: Literal[16, 22] = Field(
        16, description="SBI: the line format set in the menu: 16 characters, or 22 with ID codes"
    )

    @field_validator("driver")
    @classmethod
    def _driver(cls, v):
        return _installed("balance", v)


class GeneratorConfig(SerialFields, DriverFields):
    driver: str = Field("keysight-33500", description="keysight-33500 (33500B/33220A SCPI) or a plug-in's name")
    channel: int = Field(1, ge=0, le=2, description="33500B channel (SOUR<n>); 0: no prefix (33220A)")
    min_vpp: float = Field(0.01, gt=0)
    max_vpp: float = Field(5.0, gt=0, le=20, description="the amplifier's input limit")
    nominal_gain_gamma_per_vpp: float = Field(2.0, gt=0, description="sets the loop-check level only")

    @field_validator("driver")
    @classmethod
    def _driver(cls, v):
        return _installed("generator", v)

    @model_validator(mode="after")
    def _ordered(self):
        if self.min_vpp >= self.max_vpp:
            raise ValueError("min_vpp must be below max_vpp")
        return self


class DigitizerConfig(SerialFields, DriverFields):
    driver: str = Field(
        "infiniivision",
        description="infiniivision (Keysight InfiniiVision X-Series), "
        "scpi (generic SCPI digitizer) or a plug-in's name",
    )
    conditioner_gain: float = Field(1.0, gt=0, le=1000, description="V/V of the IEPE signal conditioner")
    volts_full_scale: float = Field(2.0, gt=0, le=40, description="InfiniiVision: ±V on screen (4 × V/div)")
    max_sample_rate_hz: float = Field(100_000.0, gt=0)
    cycles: int = Field(2, ge=1, le=50, description="whole cycles per measurement")
    min_window_s: float = Field(0.02, gt=0, le=10)

    @field_validator("driver")
    @classmethod
    def _driver(cls, v):
        return _installed("digitizer", v)


class SensorConfig(_Model):
    sensitivity_mv_per_g: float = Field(gt=0, le=10_000, description="from the calibration certificate")
    serial_number: str = ""
    calibrated: str = ""


class LoopConfig(_Model):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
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
        return LoopSettings(**{k: v for k, v in self.model_dump().items() if v is not None})


class OperatorConfig(_Model):
    mode: Literal["prompt", "emulator"] = "prompt"
    port: str | None = Field(None, description="emulator mode: the emulator's operator socket")

    @model_validator(mode="after")
    def _port(self):
        if self.mode == "emulator" and not self.port:
            raise ValueError('mode = "emulator" needs port = "socket://127.0.0.1:PORT"')
        return self


class ClockConfig(_Model):
    time_scale: float = Field(1.0, gt=0, le=1000, description="> 1 only with emulated instruments")
    port: str | None = Field(None, description="emulated instruments: the emulated world's clock, read by the run")
    timeout_s: float = Field(1.0, gt=0, le=60)


class RecoveryConfig(_Model):
    """The recovery policy (docs/hardware.md, "Recovery"); times in seconds of rig time."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    reconnect_attempts: int = Field(5, ge=1, le=50, description="tries to reconnect a lost link")
    reconnect_window_s: float = Field(60.0, ge=0, le=3600, description="the tries spread over this long")
    max_redos_per_repeat: int = Field(3, ge=0, le=20, description="abandoned attempts of one repeat before stopping")
    max_recoveries_per_run: int = Field(20, ge=0, le=1000, description="recoveries in one run before stopping")
    skip_point_on_sensor_fault: bool = Field(False, description="a sensor fault: go on with the next point")
    operator_wait_s: float = Field(3600.0, gt=0, le=7 * 86400, description="wait for the operator, then stop")
    operator_reminder_s: float = Field(60.0, gt=0, le=3600, description="say it is waiting this often")

    def backoff_delays_s(self) -> list[float]:
        """The waits between reconnect tries: doubling, summing to ``reconnect_window_s``."""
        n = self.reconnect_attempts - 1
        if n <= 0:
            return []
        first = self.reconnect_window_s / (2**n - 1)
        return [first * 2**i for i in range(n)]


class HardwareRigConfig(RigSpec):
    balance: HardwareBalance
    generator: GeneratorConfig
    digitizer: DigitizerConfig
    sensors: list[SensorConfig] = Field(min_length=2, max_length=2)
    loop: LoopConfig = LoopConfig()
    operator: OperatorConfig = OperatorConfig()
    clock: ClockConfig = ClockConfig()
    recovery: RecoveryConfig = RecoveryConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    traffic_log: str | None = Field(None, description="file to log every byte on every link")
    watchdog_s: float | None = Field(
        120.0,
        gt=0,
        le=86_400,
        description="wall seconds without progress (a hung instrument or driver) after "
        "which the watchdog switches the output off and stops the run; longer than the settle timeout and the "
        "Γ loop's period; none: no watchdog",
    )

    guardian_stale_s: float = Field(
        180.0,
        gt=0,
        le=86_400,
        description="wall seconds without a heartbeat of the run (not waiting for a person) after which the "
        "shaker's guardian, a process of its own, switches the output off; a run makes it at least its "
        "watchdog's deadline + 30 s (the watchdog, in the run's own process, acts first)",
    )

    def gamma_loop_period_s(self) -> tuple[float, str]:
        """The longest one Γ loop update may take, and its parts in words: the plant's wait after
        a drive change, the measurement window at the envelope's lowest frequency, and the
        digitizer's reply time (its link's timeout)."""
        settle_s = self.loop.settings().plant_settle_s
        window_s = max(self.digitizer.cycles / self.envelope.min_frequency_hz, self.digitizer.min_window_s)
        period_s = settle_s + window_s + self.digitizer.timeout_s
        return period_s, (
            f"{settle_s:g} s plant settle + {window_s:.3g} s window at "
            f"{self.envelope.min_frequency_hz:g} Hz + {self.digitizer.timeout_s:g} s digitizer timeout"
        )

    @model_validator(mode="after")
    def _watchdog_after_the_loop(self):
        if self.watchdog_s is not None:
            period_s, parts = self.gamma_loop_period_s()
            if self.watchdog_s <= period_s:
                raise ValueError(
                    f"watchdog_s ({self.watchdog_s:g} s) must be longer than the Γ loop's period "
                    f"({period_s:.3g} s: {parts}): it would stop a run that is only measuring"
                )
        return self


def load_hardware_config(path: str | Path) -> HardwareRigConfig:
    """Read and check a rig file; a bad one raises ``UserError`` naming the file and field."""
    return load_model(Path(path), HardwareRigConfig, what="rig file")


def load_generator_config(path: str | Path) -> GeneratorConfig:
    """Only the ``[generator]`` of a rig file, checked as in the whole file (the emergency off:
    a rig file whose other tables are wrong still names the port to switch off); a file that
    cannot be read, or has no ``[generator]`` table, raises ``UserError`` in one line."""
    path = Path(path)
    table = read_toml(path, "rig file").get("generator")
    if not isinstance(table, dict):
        raise UserError(f"{path}: no [generator] table: not a hardware rig file (the generator's port is needed)")
    return validate_model(table, GeneratorConfig, f"{path} [generator]")
