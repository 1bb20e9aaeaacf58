"""Quality checks of finished repeats and points, against what the run itself knows (pure:
the m(t), its fit, the model's Φ, the bed's estimates). The runner's gates
(``labflux.running.quality``) apply them; the summary's ``quality`` columns use ``point_findings``.

Hard findings (the repeat is not kept): no flow where the model expects flow (a fitted Φ far
below the model's, a reading frozen while grains should fall), a bed budget that does not
close (the bed as the rig knows it against the fill less the grains collected since, by more
than a few layers), the mass gain not matching Φ × time within the balance's noise. Soft
findings (the repeat counts, flagged): Φ beyond the rig file's ``[quality] model_factor`` of the
model's, a point's repeats scattering in excess of their own errors (the repeat-excess test).
The timing gate (``timing_findings``): a hardware balance's lines that came with gaps, bursts
or lost lines beyond what its rate allows (hard when the fit cannot be trusted).
The scatter gate (``outlier_finding``): a point's repeat far beyond its stated error from the
median of the others; the runner redoes it (``labflux.running.scatter_gate``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from labflux.analysis.flux import median
from labflux.analysis.repeats import depth_referral
from labflux.rigspec import QualitySpec
from labflux.store.records import RepeatRecord

#: samples at each end of the m(t) whose median stands for its first and last mass (a spike on
#: the pan at the very end is not a mass gain)
_END_SAMPLES = 5


@dataclass(frozen=True)
class Finding:
    gate: str  #: "flow", "frozen", "budget", "mass_gain", "model", "scatter", "outlier", "timing"
    hard: bool  #: a hard gate failed: the repeat is not kept
    text: str  #: what was seen, for people (run.log, the operator's prompt, quality_notes)


def repeat_findings(
    t_s,
    mass_kg,
    fit,
    *,
    predicted_flux_kg_s: float,
    transient_s: float,
    readability_kg: float,
    spec: QualitySpec,
    bed_estimate_kg: float | None = None,
    bed_known_kg: float | None = None,
    layer_kg: float | None = None,
) -> list[Finding]:
    """What is wrong with one finished repeat (empty: nothing).

    ``predicted_flux_kg_s``: the model's Φ for the point (NaN or ≤ 0: no flow expected, the flow
    and model gates are not applied). ``bed_estimate_kg``: the fill less the grains that reached
    the collector since; ``bed_known_kg``: the bed as the rig knows it (the simulated world's;
    None on hardware, where the estimate is all there is)."""
    t = np.asarray(t_s, dtype=np.float64)
    m = np.asarray(mass_kg, dtype=np.float64)
    out: list[Finding] = []
    flux = float(fit.flux_kg_s)
    expected = math.isfinite(predicted_flux_kg_s) and predicted_flux_kg_s > 0
    bed_text = ""
    if bed_estimate_kg is not None and layer_kg and math.isfinite(bed_estimate_kg) and bed_estimate_kg > 0:
        bed_text = f" (the bed estimate is {bed_estimate_kg / layer_kg:.0f} layers, {bed_estimate_kg * 1e3:.0f} g)"
    if expected:
        floor = spec.no_flow_fraction * predicted_flux_kg_s
        if not math.isfinite(flux) or flux <= floor:
            out.append(
                Finding(
                    "flow",
                    True,
                    f"no flow: m(t) {'falls' if flux < 0 else 'is flat'} at Φ = "
                    f"{flux * 1e3:.4g} g/s where the model expects "
                    f"{predicted_flux_kg_s * 1e3:.4g} g/s{bed_text}",
                )
            )
        frozen_s = _longest_frozen_s(t, m)
        limit_s = max(spec.frozen_s, 20 * readability_kg / floor)
        if frozen_s >= limit_s and not any(f.gate == "flow" for f in out):
            out.append(
                Finding(
                    "frozen",
                    True,
                    f"the balance's reading did not change for {frozen_s:.1f} s while "
                    f"grains fall at {flux * 1e3:.4g} g/s (a jammed pan?){bed_text}",
                )
            )
    if (
        bed_estimate_kg is not None
        and bed_known_kg is not None
        and layer_kg
        and math.isfinite(bed_estimate_kg)
        and math.isfinite(bed_known_kg)
    ):
        off_layers = (bed_estimate_kg - bed_known_kg) / layer_kg
        if abs(off_layers) > spec.budget_layers:
            out.append(
                Finding(
                    "budget",
                    True,
                    f"the bed budget does not close: the fill less the grains collected "
                    f"since is {bed_estimate_kg * 1e3:.0f} g, the vessel holds "
                    f"{bed_known_kg * 1e3:.0f} g ({off_layers:+.1f} layers: grains went "
                    f"elsewhere, or the vessel is not what the plan thinks)",
                )
            )
    gain = _mass_gain(t, m, transient_s)
    if gain is not None and math.isfinite(flux):
        gained_kg, span_s = gain
        sigma_kg = math.hypot(math.sqrt(2.0) * _finite(fit.white_noise_kg), _finite(fit.stderr_kg_s) * span_s)
        tolerance_kg = spec.mass_gain_sigmas * sigma_kg + 2 * readability_kg
        if abs(gained_kg - flux * span_s) > tolerance_kg:
            out.append(
                Finding(
                    "mass_gain",
                    True,
                    f"the collector gained {gained_kg * 1e3:.2f} g in {span_s:.1f} s "
                    f"where Φ × time is {flux * span_s * 1e3:.2f} g (± "
                    f"{tolerance_kg * 1e3:.2f} g: a step or a jam on the pan)",
                )
            )
    if expected and flux > spec.no_flow_fraction * predicted_flux_kg_s:
        ratio = flux / predicted_flux_kg_s
        if not (1 / spec.model_factor <= ratio <= spec.model_factor):
            out.append(
                Finding(
                    "model",
                    False,
                    f"Φ = {flux * 1e3:.4g} g/s is {ratio:.2f} × the model's "
                    f"{predicted_flux_kg_s * 1e3:.4g} g/s (beyond its factor "
                    f"{spec.model_factor:g})",
                )
            )
    return out


def timing_findings(timing: Any, spec: QualitySpec) -> list[Finding]:
    """What the repeat's balance stream showed against the balance's cadence (``hal.StreamTiming``;
    None: a balance with no cadence to check, e.g. the simulated rig's; analysis does not import
    the roles, so it is read by its fields): one finding, gate
    "timing", naming what was seen; hard when the fit cannot be trusted (see ``QualitySpec``)."""
    if timing is None or timing.n_lines == 0:
        return []
    seen = []
    hard = False
    if timing.rate_clamped:
        hard = True
        seen.append(f"the balance sends {timing.measured_rate_hz:.3g} lines a second, not rate_hz = {timing.rate_hz:g}")
    if timing.n_lost and timing.lost_fraction > spec.timing_lost_fraction:
        hard = hard or timing.lost_fraction > spec.timing_hard_lost_fraction
        seen.append(f"{timing.n_lost} of {timing.n_slots} lines lost or merged ({timing.lost_fraction * 100:.1f} %)")
    if timing.longest_gap_periods > spec.timing_gap_periods:
        seen.append(
            f"the longest gap between two lines' arrivals was {timing.longest_gap_periods:.0f} line periods "
            f"({timing.n_late} lines came late, in bursts)"
        )
    if timing.regrid_periods >= spec.timing_regrid_periods:
        hard = True
        seen.append(f"lines already dated moved by {timing.regrid_periods:.1f} line periods")
    if not seen:
        return []
    why = "the fit cannot be trusted" if hard else "dated by the balance's cadence"
    return [Finding("timing", hard, f"balance timing: {'; '.join(seen)} ({why})")]


def point_findings(stats, spec: QualitySpec) -> list[Finding]:
    """What is wrong with a point's repeats together (a ``PointStatistics``): scatter in excess
    of the repeats' own errors by more than ``scatter_excess_fraction`` of Φ."""
    p, excess = stats.repeat_excess_p, stats.repeat_excess_fraction
    if math.isfinite(p) and math.isfinite(excess) and p < 0.01 and excess > spec.scatter_excess_fraction:
        return [
            Finding(
                "scatter",
                False,
                f"the {stats.n_repeats} repeats scatter {excess * 100:.0f} % of Φ beyond "
                f"their own errors (repeat-excess p = {p:.2g})",
            )
        ]
    return []


@dataclass(frozen=True)
class Outlier:
    """A point's repeat the scatter gate redoes (``outlier_finding``)."""

    repeat: int  #: the repeat's number in its point
    sigmas: float  #: how many σ it lies from the median of the others
    finding: Finding  #: gate "outlier", for run.log, the journal and the summary


@functools.lru_cache(maxsize=16)
def _others_of(n: int) -> np.ndarray:
    """(n, n − 1) indices: row i lists 0 … n − 1 without i."""
    others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp).reshape(n, n - 1)
    others.setflags(write=False)
    return others


def outlier_finding(
    repeats: list[RepeatRecord], spec: QualitySpec, predicted_flux_kg_s: float = math.nan
) -> Outlier | None:
    """The point's repeat furthest from its others, when it lies more than ``scatter_sigmas`` σ
    from them (None: none does, or fewer than two repeats with a finite Φ and stated error).

    Each repeat i is compared with the median of the others (Φ referred to the point's mean bed
    depth, ``depth_referral``), σ_i² = e_i² + (π/2) ē²/(n−1) + s² + (f Φ_ref)²: its own stated
    error e_i, the median's error from the others' stated errors (ē their rms), the others' own
    scatter s (sample standard deviation, two or more others), and the floor f Φ_ref
    (``scatter_floor_fraction``: the repeat-to-repeat scatter a real bed has beyond the stated
    errors). The median of the others is not pulled by the outlier itself, and s by one other
    outlier only makes the gate less eager. With two repeats the two are equally far from
    each other: the one further from the model's Φ (``predicted_flux_kg_s``; the later repeat
    without one) is the outlier."""
    usable = [
        d
        for d in repeats
        if d.flux_kg_s is not None
        and math.isfinite(d.flux_kg_s)
        and d.flux_stderr_kg_s is not None
        and math.isfinite(d.flux_stderr_kg_s)
    ]
    n = len(usable)
    if n < 2:
        return None
    k = depth_referral([d.bed_layers_mean for d in usable])
    flux = np.array([d.flux_kg_s for d in usable]) * k
    err = np.array([d.flux_stderr_kg_s for d in usable]) * k
    z = np.zeros(n)
    # row i: the others of repeat i, in order; numpy's median, mean and variance along a row are
    # the same arithmetic as on the row alone (one call for the point, not three a repeat)
    others = _others_of(n)
    flux_others = flux[others]
    refs = np.median(flux_others, axis=1)
    median_vars = (math.pi / 2) * np.mean(err[others] ** 2, axis=1)
    scatter_vars = np.var(flux_others, axis=1, ddof=1) if n > 2 else np.zeros(n)
    for i in range(n):
        ref = float(refs[i])
        median_var = float(median_vars[i]) / (n - 1)
        scatter_var = float(scatter_vars[i])
        sigma = math.sqrt(err[i] ** 2 + median_var + scatter_var + (spec.scatter_floor_fraction * ref) ** 2)
        z[i] = abs(flux[i] - ref) / sigma if sigma > 0 else (math.inf if flux[i] != ref else 0.0)
    if n == 2:
        model = predicted_flux_kg_s
        if math.isfinite(model) and model > 0 and np.all(flux > 0):
            worst = int(np.argmax(np.abs(np.log(flux / model))))
        else:
            worst = int(np.argmax([d.step for d in usable]))
    else:
        worst = int(np.argmax(z))
    if not z[worst] > spec.scatter_sigmas:
        return None
    d = usable[worst]
    text = (
        f"r{d.repeat}: Φ = {flux[worst] * 1e3:.4g} g/s lies {z[worst]:.1f} σ from the "
        f"{'other repeat' if n == 2 else f'median of the {n - 1} others'} ({refs[worst] * 1e3:.4g} g/s; "
        f"the scatter gate's limit is {spec.scatter_sigmas:g} σ)"
    )
    return Outlier(d.repeat, float(z[worst]), Finding("outlier", False, text))


def discontinuity_findings(repeats: list[RepeatRecord], spec: QualitySpec) -> list[Finding]:
    """A point's repeats acquired after a resume (``segment`` > the first's) against those
    before it: their means must agree within 3 σ, σ of a repeat the largest of the repeats'
    stated errors (rms), their scatter within each segment, and ``scatter_excess_fraction`` of Φ."""
    by_segment: dict[int, list[float]] = {}
    errors = []
    for d in repeats:
        if d.flux_kg_s is None or not math.isfinite(d.flux_kg_s):
            continue
        by_segment.setdefault(int(d.segment or 0), []).append(float(d.flux_kg_s))
        e = d.flux_stderr_kg_s
        if e is not None and math.isfinite(e):
            errors.append(float(e))
    if len(by_segment) < 2:
        return []
    groups = [np.asarray(v) for _, v in sorted(by_segment.items())]
    flux = float(np.mean(np.concatenate(groups)))
    within = [float(np.var(g, ddof=1)) for g in groups if len(g) > 1]
    sigma = max(
        math.sqrt(np.mean(np.square(errors))) if errors else 0.0,
        math.sqrt(np.mean(within)) if within else 0.0,
        spec.scatter_excess_fraction * abs(flux),
    )
    first, out = groups[0], []
    for k, later in enumerate(groups[1:], start=1):
        diff = float(later.mean() - first.mean())
        allowed = 3 * sigma * math.sqrt(1 / len(first) + 1 / len(later))
        if abs(diff) > allowed:
            out.append(
                Finding(
                    "discontinuity",
                    False,
                    f"the {len(later)} repeats after resume {k} average "
                    f"{later.mean() * 1e3:.4g} g/s, the {len(first)} before "
                    f"{first.mean() * 1e3:.4g} g/s (beyond 3 σ: {allowed * 1e3:.2g} "
                    f"g/s): not the same rig state",
                )
            )
    return out


def quality_spec(rig_spec) -> QualitySpec:
    """The rig file's ``[quality]`` (the defaults for a rig spec without one)."""
    return getattr(rig_spec, "quality", None) or QualitySpec()


def _finite(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else 0.0


def _longest_frozen_s(t: np.ndarray, m: np.ndarray) -> float:
    """The longest stretch over which the reading did not change at all (rig seconds)."""
    if len(m) < 2:
        return 0.0
    same = np.diff(m) == 0
    # each run of unchanged readings: from the sample it starts at to the one it ends at
    edges = np.diff(np.concatenate(([False], same, [False])).view(np.int8))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if not starts.size:
        return 0.0
    return max(0.0, float((t[ends] - t[starts]).max()))


def _mass_gain(t: np.ndarray, m: np.ndarray, transient_s: float) -> tuple[float, float] | None:
    """The mass gained over the fitted window (medians of its first and last samples) and the
    time between them; None for a window too short to tell."""
    keep = t >= transient_s
    t, m = t[keep], m[keep]
    if len(t) < 4 * _END_SAMPLES:
        return None
    k = _END_SAMPLES
    return median(m[-k:]) - median(m[:k]), median(t[-k:]) - median(t[:k])


def notes_text(findings) -> str:
    return "; ".join(f.text for f in findings)
