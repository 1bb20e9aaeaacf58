"""The whole rig emulated on one SimWorld: balance (pty), generator, digitizer and an
operator service (loopback sockets), for ``labflux emulate`` and the integration tests.

The world's clock is the wall clock sped up ``time_scale`` times; the rig file written for
the drivers carries the same ``time_scale`` and the port of the world's clock (served with
``CLOCK?``, ``drivers.emulators.rigclock``), which the drivers read, so a protocol's durations
mean the same on both sides; ``scale_monitor`` says whether the emulators keep that scale.
``governed`` (the default): the clock stands still while this process is held up
(``rigclock.GovernedClock``), and a run in this same process reads that clock object itself
(``drivers.clock.in_process_clock``), so a busy machine stretches the wall time of a test or
a bench, never the rig's; ``labflux emulate`` serves runs in other processes, which read the
clock over its socket, and keeps the plain sped-up wall clock (and says when it cannot keep it). The balance reports the collector's mass (plus the collector and the stream's impact),
the generator's drive moves the shaker plant, the digitizer samples the plant's acceleration.
Each tare draws the world's next repeat factor (a fresh bed state per repeat, as the
simulated rig reseeds per repeat). One lock serialises every touch of the world.

``faults`` (``rig_faults.FaultSpec``s, or the ``--fault`` text) are injected at their rig
times (the world's clock, counted from the emulators' start, or with ``faults_from_first_step``
from the first operator step a run asks for: its instruments are open then, however long a
busy machine took to open them) by a scheduler thread;
``start_fault``/``end_fault`` inject one now. ``fault_log`` lists (rig time, kind,
"start"|"end") as they happened, and ``on_fault(rig_t_s, kind, phase, duration_s)`` is told of
each as it happens (``labflux emulate`` says so on its console, with the wall time). The balance's pty is reached through
a symbolic link (``url``) so a dropped balance can come back on a fresh pty.
"""

from __future__ import annotations

import bisect
import math
import shutil
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from labflux.drivers.clock import MonotonicClock, serve_in_process, withdraw_in_process
from labflux.drivers.emulators.base import PtyServer, TcpServer
from labflux.drivers.emulators.digitizer import DigitizerEmulator
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.infiniivision import InfiniiVisionEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.drivers.emulators.operator import OperatorService
from labflux.drivers.emulators.rigclock import ClockService, GovernedClock, ScaleMonitor
from labflux.drivers.emulators.sbi import SbiEmulator
from labflux.drivers.emulators.uart import LineSettings
from labflux.hal import OperatorStep
from labflux.sim.config import SimRigConfig
from labflux.sim.plant import ShakerPlant
from labflux.sim.rig import make_flux_model
from labflux.sim.rig_faults import DRIFT_GAIN, GARBAGE_BYTES, KINDS, MISS_FRACTION, FaultSpec, parse_faults
from labflux.sim.world import SimWorld

#: The interpreter's thread switch interval while a governed rig serves a run in its process (s)
GOVERNED_SWITCH_INTERVAL_S = 0.001
_governed_serving: list = [0, None]  #: [governed rigs open in this process, the interval before the first]
_governed_lock = threading.Lock()


def _governed_opened() -> None:
    with _governed_lock:
        if _governed_serving[0] == 0:
            _governed_serving[1] = sys.getswitchinterval()
            sys.setswitchinterval(min(_governed_serving[1], GOVERNED_SWITCH_INTERVAL_S))
        _governed_serving[0] += 1


def _governed_closed() -> None:
    """The interval as it was once the last governed rig of the process is closed."""
    with _governed_lock:
        _governed_serving[0] -= 1
        if _governed_serving[0] == 0:
            sys.setswitchinterval(_governed_serving[1])


#: The balance protocols ``labflux emulate --balance`` serves (the rig file's ``[balance] driver``).
BALANCE_EMULATORS: dict[str, Any] = {"mtsics": MtSicsEmulator, "sbi": SbiEmulator}  # SBI's takes its menu too
#: The digitizers it serves (``[digitizer] driver``): the InfiniiVision scope, or the generic one.
DIGITIZER_EMULATORS = {"infiniivision": InfiniiVisionEmulator, "scpi": DigitizerEmulator}


class EmulatedRig:
    def __init__(
        self,
        sim_config=None,
        time_scale: float = 1.0,
        seed: int = 0,
        sensitivities_mv_per_g=(100.0, 100.0),
        balance: str = "mtsics",
        digitizer: str = "infiniivision",
        conditioner_gain: float = 1.0,
        faults: str | list[FaultSpec] | None = None,
        load_margin_fraction: float | None = None,
        balance_line: str | None = None,
        sbi_print: str = "manual",
        sbi_format: int = 16,
        on_fault=None,
        governed: bool = True,
        balance_scale_error: float = 0.0,
        accelerometer_gain_error: float = 0.0,
        faults_from_first_step: bool = False,
    ):
        self.sim_config = sim_config or SimRigConfig()
        self.time_scale = time_scale
        self.seed = seed
        self.clock = GovernedClock(time_scale) if governed else MonotonicClock(time_scale)
        # the world reads the served clock's now() (an emulated rig is never snapshotted and restored)
        self.world = SimWorld(self.sim_config, make_flux_model(self.sim_config), self.clock)  # type: ignore[arg-type]
        self.world.seed_repeat((seed, 0))
        self.plant = ShakerPlant(self.world)
        self.lock = threading.RLock()
        self._tares = 0
        #: (world s, collected kg) as the balance's couplings advanced the world: a late line's
        #: mass at its due time (``_pan_mass_at``)
        self._collected_t: list[float] = []
        self._collected_kg: list[float] = []
        #: a wrong calibration the emulators carry (fractions): the balance reads every mass
        #: × (1 + balance_scale_error); the accelerometers' conditioner really has the rig
        #: file's gain × (1 + accelerometer_gain_error), on both sensors alike
        self.balance_scale_error = balance_scale_error
        self.accelerometer_gain_error = accelerometer_gain_error
        #: what the calibration checks' operator steps put in place: the check weight on the
        #: pan [kg], and the reference exciter the sensors sit on ((f [Hz], peak Γ) or None)
        self.check_weight_kg = 0.0
        self.reference_exciter: tuple[float, float] | None = None
        cfg = self.sim_config
        self.sensitivities = sensitivities_mv_per_g
        #: the rig file's ``[balance] load_margin_fraction`` (None: the default): the planner's
        #: headroom on the collector, for a run whose repeats take longer than planned
        self.load_margin_fraction = load_margin_fraction

        if balance not in BALANCE_EMULATORS:
            raise ValueError(f"balance must be one of {sorted(BALANCE_EMULATORS)}, not {balance!r}")
        self.balance_driver = balance
        # --- the balance's menu settings (labflux emulate --balance-line/--sbi-print/--sbi-format) ---
        emulator = BALANCE_EMULATORS[balance]
        #: the line settings the emulated balance is set to: the model's factory ones unless given
        self.balance_line = LineSettings.parse(balance_line or emulator.FACTORY_LINE)
        menu = {"print_mode": sbi_print, "line_chars": sbi_format} if balance == "sbi" else {}
        self.balance = emulator(
            mass_source=self._pan_mass,
            clock=self.clock,
            rate_hz=cfg.balance.rate_hz,
            capacity_kg=cfg.balance.capacity_g * 1e-3,
            noise_kg=cfg.sim_balance.noise_g * 1e-3,
            readability_kg=cfg.balance.readability_g * 1e-3,
            container_kg=cfg.balance.collector_mass_g * 1e-3,
            seed=seed,
            stable_band_kg=max(cfg.balance.readability_g * 1e-3, 3 * cfg.sim_balance.noise_g * 1e-3),
            mass_at=self._pan_mass_at,
            **menu,
        )
        # ---
        self.balance.on_tare = self._next_repeat
        self.generator = GeneratorEmulator(model="33522B", on_change=self._drive_changed, seed=seed)
        if digitizer not in DIGITIZER_EMULATORS:
            raise ValueError(f"digitizer must be one of {sorted(DIGITIZER_EMULATORS)}, not {digitizer!r}")
        self.digitizer_driver = digitizer
        self.conditioner_gain = conditioner_gain
        self.digitizer = DIGITIZER_EMULATORS[digitizer](
            source=self._acceleration,
            clock=self.clock,
            conditioner_gain=conditioner_gain * (1.0 + accelerometer_gain_error),
            sensitivity_mv_per_g=sensitivities_mv_per_g,
            seed=seed + 1,
        )
        self.operator = OperatorService(self._perform)
        self._link_dir = tempfile.mkdtemp(prefix="labflux-emulate-")
        self.servers = [
            PtyServer(self.balance, link_path=Path(self._link_dir) / "balance", line=self.balance_line),
            TcpServer(self.generator),
            TcpServer(self.digitizer),
            TcpServer(self.operator),
        ]
        for s in self.servers:
            s.start()
        # the rig clock, served beside the instruments, and whether they keep its scale
        self.scale_monitor = ScaleMonitor(self.clock).start()
        self.clock_server = TcpServer(ClockService(self.clock, self.scale_monitor))
        self.clock_server.start()
        serve_in_process(self.clock_server.url, self.clock)  # a run in this process reads the object
        self._governed = governed
        if governed:  # the world waits for a balance stream that cannot keep its line rate, and
            # for the run's reader of it (a thread starved of the CPU while the world's run on)
            balance_server = self.servers[0]
            assert isinstance(self.clock, GovernedClock) and isinstance(balance_server, PtyServer)
            self.balance.unread_lines = balance_server.unread.oldest
            self.clock.add_pacer(self.balance.paced_until_rig_s)
            # and the run's threads in this process (its balance reader above all) get the
            # interpreter within a millisecond, not Python's 5 ms: at x 50 that is 0.05 rig s
            # of a line's stamp, not 0.25 (as it was once the last such rig is closed)
            _governed_opened()
        self.faults = parse_faults(faults) if isinstance(faults, str) else list(faults or [])
        self.fault_log: list[tuple[float, str, str]] = []
        self.on_fault = on_fault
        self._stop_faults = threading.Event()
        #: set when the faults' times start to count: at once, or at the first operator step
        self._faults_armed = threading.Event()
        #: the world's time the faults' times count from (rig s)
        self.faults_t0_s = 0.0
        if not faults_from_first_step:
            self._faults_armed.set()
        self._fault_thread = None
        if self.faults:
            self._fault_thread = threading.Thread(target=self._schedule_faults, name="emulator-faults", daemon=True)
            self._fault_thread.start()

    # -- faults ----------------------------------------------------------------------------------

    def _schedule_faults(self) -> None:
        while not self._faults_armed.wait(0.05):
            if self._stop_faults.is_set():
                return
        t0 = self.faults_t0_s
        pending = sorted(((f.at_s, 0, i, f) for i, f in enumerate(self.faults)), key=lambda e: e[:3])
        while pending and not self._stop_faults.is_set():
            t, phase, i, f = pending[0]
            wait_s = self.clock.real_s(t0 + t - self.clock.now())
            if wait_s > 0:
                self._stop_faults.wait(min(wait_s, 0.05))
                continue
            pending.pop(0)
            if phase == 0:
                self.start_fault(f.kind, f.duration_s)
                end = f.end_s
                if math.isfinite(end) and KINDS[f.kind].has_duration:
                    pending.append((end, 1, i, f))
                    pending.sort(key=lambda e: e[:3])
            else:
                self.end_fault(f.kind)

    def start_fault(self, kind: str, duration_s: float | None = None) -> None:
        """Inject ``kind`` now (``duration_s`` only sets how long a dropped port stays away; the
        other kinds last until ``end_fault``)."""
        if kind not in KINDS:
            raise ValueError(f"unknown fault {kind!r}; one of {sorted(KINDS)}")
        k = KINDS[kind]
        d = duration_s if duration_s is not None else k.default_duration_s
        down_s = self.clock.real_s(d if d is not None else 1e9)
        bal, gen, dig, _ = self.servers
        if kind == "balance-drop":
            bal.drop(down_s)
        elif kind == "balance-silence":
            self.balance.faults.silent = True
        elif kind == "balance-garbage":
            self.balance.faults.burst = self.balance.faults.garbage(GARBAGE_BYTES)
            bal.wake()
        elif kind == "balance-overload":
            self.balance.overload = True
        elif kind == "generator-drop":
            gen.drop(down_s)
        elif kind == "generator-hang":
            self.generator.faults.silent = True
        elif kind == "generator-error":
            self.generator.push_error(-222, "Data out of range")
        elif kind == "scope-drop":
            dig.drop(down_s)
        elif kind == "sensor-dead":
            self.digitizer.dead[0] = True
        elif kind == "sensor-drift":
            self.digitizer.gain[1] = DRIFT_GAIN
        elif kind == "operator-absent":
            self.operator.faults.silent = True
        elif kind == "balance-stuck":
            with self.lock:
                self.balance.stick(True)
        elif kind == "collector-miss":
            with self.lock:
                self.world.advance_to(self.clock.now())
                self.world.collector_miss_fraction = MISS_FRACTION
        elif kind == "vessel-empty":
            with self.lock:
                self.world.empty_vessel()
        self._fault_happened(kind, "start", d)

    def end_fault(self, kind: str) -> None:
        """End ``kind`` now (a dropped port comes back by itself after its down time, or now)."""
        drops = {"balance-drop": 0, "generator-drop": 1, "scope-drop": 2}
        if kind in drops:
            self.servers[drops[kind]].come_back()
        elif kind == "balance-silence":
            self.balance.faults.silent = False
        elif kind == "balance-overload":
            self.balance.overload = False
        elif kind == "generator-hang":
            self.generator.faults.silent = False
        elif kind == "sensor-dead":
            self.digitizer.dead[0] = False
        elif kind == "sensor-drift":
            self.digitizer.gain[1] = 1.0
        elif kind == "operator-absent":
            self.operator.faults.silent = False
        elif kind == "balance-stuck":
            with self.lock:
                self.balance.stick(False)
        elif kind == "collector-miss":
            with self.lock:
                self.world.advance_to(self.clock.now())
                self.world.collector_miss_fraction = 0.0
        self._fault_happened(kind, "end")

    def _fault_happened(self, kind: str, phase: str, duration_s: float | None = None) -> None:
        t = self.clock.now()
        self.fault_log.append((t, kind, phase))
        if self.on_fault is not None:
            try:
                self.on_fault(t, kind, phase, duration_s)
            except Exception:  # noqa: BLE001 - a console that cannot be written must not stop the faults
                pass

    # -- couplings (each under the world's lock) -----------------------------------------------

    def _pan_mass(self) -> float:
        return self._pan_mass_at(self.clock.now())

    def _pan_mass_at(self, t_s: float) -> float:
        """What the pan held at world time ``t_s``: the world advanced to it, or, when it is past
        (a late stream line's due time, the world moved on meanwhile), the collected mass then,
        interpolated between the world's states the balance saw around it."""
        with self.lock:
            w = self.world
            if t_s >= w.t_s:
                w.advance_to(t_s)
                collected = w.collected_kg
                self._note_collected(w.t_s, collected)
            else:
                collected = self._collected_then(t_s, w.collected_kg)
            on_pan_kg = collected + w.impact_load_kg(w.mean_flux_kg_s()) + self.check_weight_kg
            return on_pan_kg * (1.0 + self.balance_scale_error)

    def _note_collected(self, t_s: float, kg: float) -> None:
        ts, ms = self._collected_t, self._collected_kg
        if ts and t_s <= ts[-1]:
            return
        ts.append(t_s)
        ms.append(kg)
        if len(ts) > 4096:  # minutes of lines: older ones are never due again
            del ts[:2048], ms[:2048]

    def _collected_then(self, t_s: float, now_kg: float) -> float:
        ts, ms = self._collected_t, self._collected_kg
        i = bisect.bisect_right(ts, t_s)
        if i == 0:  # before what was seen (an operator step cleared it): the mass now
            return now_kg
        if i == len(ts):  # after the last state seen, before the world's time: towards now
            t1, m1 = self.world.t_s, now_kg
        else:
            t1, m1 = ts[i], ms[i]
        t0, m0 = ts[i - 1], ms[i - 1]
        return m0 + (m1 - m0) * (t_s - t0) / (t1 - t0) if t1 > t0 else m1

    def _next_repeat(self) -> None:
        with self.lock:
            self._tares += 1
            self.world.advance_to(self.clock.now())
            self.world.seed_repeat((self.seed, self._tares))

    def _drive_changed(self, state) -> None:
        with self.lock:
            self.plant.set_drive(state.frequency_hz, state.vpp, state.output and state.function == "SIN")

    def _acceleration(self, t0, n, rate):
        with self.lock:
            if self.reference_exciter is not None:  # both sensors back to back on the reference
                f, gamma = self.reference_exciter
                wave = gamma * np.sin(2 * np.pi * f * (t0 + np.arange(n) / rate))
                return np.vstack([wave, wave])
            return self.plant.acceleration_g(t0, n, rate)

    def _perform(self, step: dict) -> None:
        if not self._faults_armed.is_set():  # faults_from_first_step: a run has begun
            self.faults_t0_s = self.clock.now()
            self._faults_armed.set()
        with self.lock:
            self._collected_t.clear()  # the collector emptied, the vessel filled: no past to interpolate
            self._collected_kg.clear()
            kind, check = step.get("kind"), step.get("check") or {}
            if kind == "check_weight_on":
                self.check_weight_kg = float(check["mass_kg"])
            elif kind == "check_weight_off":
                self.check_weight_kg = 0.0
            elif kind == "back_to_back_on":
                self.reference_exciter = (float(check["frequency_hz"]), float(check["gamma"]))
            elif kind == "back_to_back_off":
                self.reference_exciter = None
            else:
                self.world.apply(OperatorStep.from_dict(step))

    # -- the rig file ----------------------------------------------------------------------------

    @property
    def urls(self) -> dict:
        b, g, d, o = self.servers
        return {
            "balance": b.url,
            "generator": g.url,
            "digitizer": d.url,
            "operator": o.url,
            "clock": self.clock_server.url,
        }

    @property
    def visa_resources(self) -> dict:
        """The same ports as VISA resource strings (``ASRL/dev/pts/N::INSTR``,
        ``TCPIP0::127.0.0.1::PORT::SOCKET``)."""
        return {role: visa_resource(url) for role, url in self.urls.items()}

    def rig_toml(self, visa: bool = False) -> str:
        cfg = self.sim_config
        u = self.visa_resources if visa else self.urls
        env = cfg.envelope
        vessel = cfg.vessel
        lines = [
            "# Rig file for the emulated instruments of `labflux emulate` (one SimWorld behind them).",
            "# A real rig file has the same keys: replace the ports, sensors and limits.",
            "[clock]",
            f"time_scale = {self.time_scale!r}  # the emulated world runs this much faster than the wall clock",
            f'port = "{u["clock"]}"  # the emulated world\'s clock (CLOCK?), which the run reads',
            "",
            "[balance]",
            f'driver = "{self.balance_driver}"',
            f'port = "{u["balance"]}"',
            *self._line_toml(visa),
            *(
                [
                    f"autoprint = {str(self.balance.print_mode == 'auto').lower()}",
                    f"line_chars = {self.balance.line_chars}",
                ]
                if self.balance_driver == "sbi"
                else []
            ),
            "timeout_s = 1.0",
            f"rate_hz = {cfg.balance.rate_hz!r}",
            f"capacity_g = {cfg.balance.capacity_g!r}",
            f"readability_g = {cfg.balance.readability_g!r}",
            f"collector_mass_g = {cfg.balance.collector_mass_g!r}",
        ]
        if self.load_margin_fraction is not None:
            lines.append(f"load_margin_fraction = {self.load_margin_fraction!r}")
        lines += [
            "",
            "[generator]",
            f'port = "{u["generator"]}"',
            "channel = 1",
            "max_vpp = 10.0",
            f"nominal_gain_gamma_per_vpp = {self.plant.config.gain_gamma_per_vpp!r}",
            "timeout_s = 1.0",
            "",
            "[digitizer]",
            f'driver = "{self.digitizer_driver}"',
            f'port = "{u["digitizer"]}"',
            f"conditioner_gain = {self.conditioner_gain!r}  # the IEPE signal conditioner ahead of the scope",
            "timeout_s = 2.0",
            "",
        ]
        for i, s in enumerate(self.sensitivities):
            lines += [
                "[[sensors]]",
                f"sensitivity_mv_per_g = {s!r}",
                f'serial_number = "EMU-{"AB"[i]}"',
                'calibrated = "emulated"',
                "",
            ]
        lines += ["[envelope]"] + [f"{k} = {v!r}" for k, v in env.model_dump().items()] + [""]
        lines += ["[vessel]"] + [f"{k} = {v!r}" for k, v in vessel.model_dump().items()] + [""]
        lines += ["[operator]", 'mode = "emulator"', f'port = "{u["operator"]}"', ""]
        return "\n".join(lines)

    def _line_toml(self, visa: bool) -> list[str]:
        """The balance's line settings for the rig file. Through VISA on a pty, 8N1 in place
        of 7 bits or parity: pyvisa-py sets the data bits alone, which a Linux pty refuses
        (it keeps only 8N1); the emulator cannot see data bits or parity anyway."""
        line = self.balance_line
        if visa and (line.bytesize, line.parity) != (8, "N"):
            note = f"  # the balance is set to {line.bytesize}{line.parity}{line.stopbits}: a pty through VISA takes only 8N1"
            line = replace(line, bytesize=8, parity="N")
            return [text + (note if text.startswith("bytesize") else "") for text in line.rig_toml()]
        return line.rig_toml()

    def write_rig(self, path: str | Path, visa: bool = False) -> Path:
        path = Path(path)
        path.write_text(self.rig_toml(visa=visa), encoding="utf-8")
        return path

    def close(self) -> None:
        self._stop_faults.set()
        if self._fault_thread is not None:
            self._fault_thread.join(timeout=2.0)
        for s in self.servers:
            s.close()
        withdraw_in_process(self.clock_server.url)
        if self._governed:
            self._governed = False
            _governed_closed()
        self.clock_server.close()
        self.scale_monitor.stop()
        shutil.rmtree(self._link_dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def visa_resource(url: str) -> str:
    """A pyserial port of the emulators written as a VISA resource string."""
    if url.startswith("socket://"):
        host, port = url[len("socket://") :].rsplit(":", 1)
        return f"TCPIP0::{host}::{port}::SOCKET"
    return f"ASRL{url}::INSTR"
