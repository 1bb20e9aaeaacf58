"""A resume checks the world it comes back to (issue 21 §2): on hardware, before the first new
acquisition, the instruments' identities are compared with the manifest's (recorded at the
start: IDN strings, serial numbers), the balance is read and its reading compared with the
journal's last, like with like (issue 30): the raw (untared) reading now with the raw reading
at the last repeat's end where the balance says its tare (MT-SICS ``TA``), a tare it lost
named; the tared readings otherwise; a balance that says its tare but did not say it now (a
busy PC's late reader, a link fault) is named, its reading not compared. The operator is asked to confirm the setup (hole plate,
grains, bed depth, the collector) with what changed in the prompt. A setup the operator does not confirm stops the
run with exit 2 saying what did not match; nothing has been driven.

``differences`` is pure (the manifest's and the rig's descriptions, the readings);
``WorldCheck`` applies it (``check``)."""

from __future__ import annotations

import logging
import math

from labflux.errors import LabfluxError, UserError
from labflux.hal import OperatorStep
from labflux.running.heartbeat import Heartbeat
from labflux.running.state import RunState
from labflux.store.records import Event, WorldChecked, WorldVerdict

wlog = logging.getLogger("labflux.resume")


class SetupNotConfirmed(UserError):
    """The operator did not confirm the rig at a resume: exit 2, nothing driven (one line)."""


#: the least change of the collector's reading that counts as a change (kg): grains only add,
#: but a reading is noisy and the stream's impact comes and goes
MIN_CHANGE_KG = 1e-3


def identity_differences(recorded: dict | None, found: dict | None) -> list[str]:
    """What differs between the instruments recorded at the start (the manifest's
    ``rig.instruments``) and those found now, one line a field ("balance serial_number:
    B123 → B999")."""
    out = []
    recorded, found = recorded or {}, found or {}
    for role in sorted(set(recorded) | set(found)):
        was, now = recorded.get(role) or {}, found.get(role) or {}
        for key in sorted(set(was) | set(now)):
            if was.get(key) != now.get(key):
                out.append(f"{role} {key}: {was.get(key)!r} at the start, {now.get(key)!r} now")
    return out


def tare_weight_kg(balance) -> float | None:
    """The tare weight ``balance`` holds now (kg), for a balance that says it (MT-SICS ``TA``:
    ``tare_weight_kg()``); None: it does not (SBI, the simulated rig), or it did not answer."""
    return read_tare(balance)[0]


def read_tare(balance) -> tuple[float | None, str | None]:
    """(the tare weight ``balance`` holds now in kg, why a balance that says its tare did not
    say it now): (None, None) for a balance that does not say it (SBI, the simulated rig)."""
    ask = getattr(balance, "tare_weight_kg", None)
    if ask is None:
        return None, None
    try:
        tare_kg = float(ask())
    except (LabfluxError, OSError, ValueError) as exc:
        wlog.debug("the balance's tare weight could not be read (%s)", exc)
        return None, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if not math.isfinite(tare_kg):
        return None, f"it answered a tare of {tare_kg}"
    return tare_kg, None


def tare_unread_difference(reading_kg: float | None, why: str) -> str:
    """The collector's line when a balance that says its tare did not say it at the resume: its
    reading is then neither raw nor known to be tared like the journal's, so it is not compared
    (a fresh balance's untared collector would pass as "consistent" with a tared reading)."""
    reading = f"it reads {reading_kg * 1e3:.1f} g, " if reading_kg is not None and math.isfinite(reading_kg) else ""
    return (
        f"collector: the balance did not say its tare ({why}): {reading}which cannot be compared with the "
        "journal's last reading: check the collector and the vessel"
    )


def collector_difference(
    last_reading_kg: float | None,
    reading_kg: float | None,
    bed_estimate_kg: float | None,
    readability_kg: float,
    last_raw_kg: float | None = None,
    tare_kg: float | None = None,
) -> str | None:
    """The balance's reading now against the journal's last (the last repeat's final reading),
    like with like: raw with raw when both the journal's raw reading (``last_raw_kg``) and the
    balance's tare now (``tare_kg``) are known, else tared with tared. Grains only add, and no
    more than the bed held; a balance that holds no tare now, where the run's reading was
    tared, cannot be compared and is said so. None: consistent."""
    if last_reading_kg is None:
        return None
    if reading_kg is None or not math.isfinite(reading_kg):
        return "the balance could not be read to compare the collector with the journal's last reading"
    tolerance_kg = max(MIN_CHANGE_KG, 100 * readability_kg)
    retared = ""
    if tare_kg is not None and last_raw_kg is not None:  # raw with raw
        last_tare_kg = last_raw_kg - last_reading_kg
        if abs(tare_kg - last_tare_kg) > tolerance_kg:
            retared = (
                f"the balance's tare is {tare_kg * 1e3:.1f} g now, {last_tare_kg * 1e3:.1f} g at the stop "
                "(tared again, zeroed, power-cycled or replaced)"
            )
        last_reading_kg, reading_kg, kind = last_raw_kg, reading_kg + tare_kg, "untared"
    elif tare_kg is not None and abs(tare_kg) <= tolerance_kg:  # an untared reading now, a tared one then
        return (
            f"collector: the balance holds no tare now and reads {reading_kg * 1e3:.1f} g untared; the journal's last "
            f"reading, {last_reading_kg * 1e3:.1f} g, was tared and its tare not recorded: they cannot be compared "
            "(the balance was zeroed, power-cycled or replaced): check the collector and the vessel"
        )
    else:
        kind = "tared"
    also = f"; {retared}" if retared else ""
    if reading_kg < last_reading_kg - tolerance_kg:
        return (
            f"collector: the balance reads {reading_kg * 1e3:.1f} g {kind}, less than the {last_reading_kg * 1e3:.1f} g "
            f"{kind} of the last repeat's end: the collector was emptied or changed, or the balance re-zeroed or "
            f"replaced{also}"
        )
    if bed_estimate_kg is not None and reading_kg > last_reading_kg + bed_estimate_kg + tolerance_kg:
        return (
            f"collector or vessel: the balance reads {reading_kg * 1e3:.1f} g {kind}, more than the last repeat's "
            f"{last_reading_kg * 1e3:.1f} g and the whole bed's {bed_estimate_kg * 1e3:.0f} g together: not the "
            f"collector the run left, or grains from another vessel{also}"
        )
    if retared:
        return f"balance: {retared}; the collector reads untared as the run left it"
    return None


class WorldCheck:
    """Checks the rig at a resume (hardware): ``check(manifest)`` compares, tells, asks."""

    def __init__(self, plan, rig, store, state: RunState, progress, heartbeat: Heartbeat, notify):
        self.plan, self.rig, self.store, self.state = plan, rig, store, state
        self.progress, self.heartbeat, self.notify = progress, heartbeat, notify

    def check(self, manifest: dict) -> None:
        """Compare, tell, ask; a setup the operator does not confirm raises ``SetupNotConfirmed``."""
        if self.rig.backend != "hardware":
            return  # the simulated world is restored from the journal exactly
        bed = self.state.bed
        found = self.rig.description.get("instruments")
        changed = identity_differences((manifest.get("rig") or {}).get("instruments"), found)
        last = next(
            (
                r
                for r in sorted(self.state.repeats.values(), key=lambda r: r.step, reverse=True)
                if r.collector_reading_kg is not None
            ),
            None,
        )
        reading_kg = None
        try:
            reading_kg = float(self.rig.balance.read().mass_kg)
        except (LabfluxError, OSError) as exc:
            wlog.warning("resume: the balance could not be read (%s)", exc)
        tare_kg, tare_unread = read_tare(self.rig.balance)
        bed_kg = None if math.isnan(bed.vessel_kg) else bed.vessel_kg
        if tare_unread is not None and last is not None and reading_kg is not None:
            collector: str | None = tare_unread_difference(reading_kg, tare_unread)
        else:
            collector = collector_difference(
                last.collector_reading_kg if last else None,
                reading_kg,
                bed_kg,
                float(self.rig.balance.readability_kg),
                last_raw_kg=last.collector_raw_kg if last else None,
                tare_kg=tare_kg,
            )
        if collector:
            changed.append(collector)
        for line in changed:
            wlog.warning("resume: %s", line)
        checked = WorldChecked(changed, found, reading_kg, tare_kg)
        self.store.journal(Event.WORLD_CHECKED, sync=True, **checked.fields())
        if found is not None:
            self.store.update_manifest(rig={**(manifest.get("rig") or {}), "instruments_at_resume": found})
        confirmed = self._confirm(self._setup_prompt(changed, reading_kg))
        verdict = WorldVerdict(changed, confirmed=confirmed)
        self.store.journal(verdict.event, sync=True, **verdict.fields())
        if not confirmed:
            what = "; ".join(changed) if changed else "the operator did not confirm the setup"
            raise SetupNotConfirmed(
                f"--resume {self.store.run_dir}: the rig is not as the run left it, and this was not confirmed: {what}"
            )

    def _setup_prompt(self, changed: list[str], reading_kg: float | None) -> str:
        bed = self.state.bed
        step = next((s for s in self.plan.steps[self.state.first_new_step :] if hasattr(s, "point")), None)
        point = self.plan.points[step.point] if step is not None else self.plan.points[-1]
        s = point.setup
        layers = ""
        if not math.isnan(bed.vessel_kg):
            layer_kg = bed.layer_kg(s)
            layers = f", the bed about {bed.vessel_kg / layer_kg:.0f} layers ({bed.vessel_kg * 1e3:.0f} g)"
        collected = f", {bed.collector_kg * 1e3:.0f} g collected since the collector was last emptied"
        reading = f" (the balance reads {reading_kg * 1e3:.1f} g)" if reading_kg is not None else ""
        what = (
            ("Changed since the run stopped: " + "; ".join(changed) + ". ") if changed else "Nothing changed was seen. "
        )
        return (
            f"Resuming: confirm the rig is as the run left it: hole plate D = {s.hole_diameter_m * 1e3:g} mm, "
            f"grains d = {s.grain_diameter_m * 1e3:g} mm{layers}, the collector on the balance{collected}{reading}. "
            f"{what}"
        )

    def _confirm(self, message: str) -> bool:
        """The operator's answer (an operator without ``confirm``: a performed step confirms)."""
        self.progress.note(f"{self.rig.operator.label}: {message}")
        if self.rig.operator.waits_for_person:
            self.notify("waiting-for-operator")
        self.heartbeat.pause("waiting for the operator to confirm the setup")
        confirm = getattr(self.rig.operator, "confirm", None)
        if confirm is not None:
            answer = bool(confirm(message))
        else:
            point = self.plan.points[0]
            self.rig.operator.perform(OperatorStep("inspect", message, point.setup))
            answer = True
        self.heartbeat.beat("after the setup was confirmed")
        return answer
