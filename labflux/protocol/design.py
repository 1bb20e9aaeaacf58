"""The adaptive v_max design of a ``vmax_adaptive`` sweep: α of Eqn 5 to a set precision in as
little lab time as the data allow.

For one setup (hole and grains) at a time the design starts from Φ0 and a few log-spaced
v_max, then after every acquisition it fits ln Φ = ln Φ0 − 3 ln(1 + v_max²/(α g d)) to the
repeats measured so far (each corrected for the bed's depth with the bed-mass law, as the
analysis corrects it; each weighted by the repeat-to-repeat scatter the run has measured,
pooled over its points, with the paper's few per cent as a weak prior) and chooses the
acquisition that most reduces the variance of ln α per lab second: a new v_max (measured
``min_repeats`` times, at the Γ with fewer points), one more repeat of a point, or one more of
Φ0. Points on the plateau the paper reports (s/d ≈ 0.4: the measured gap ratio
(Φ/Φ0)^(-1/3) − 1, or the one Eqn 5 predicts, at or above ``plateau_gap_ratio``) and above the
analysis' v_max cut are kept out of α's fit and not chosen again. The setup is done when α's
relative error is at most ``alpha_rel_error`` both in the design's fit and as
``labflux analyze`` states it, or when its ``max_lab_hours`` are spent.

Lab time is the planner's (``Schedule``, counting with ``labtime``): acquiring, settling, taring and operator steps, so
a design's cost compares with a fixed grid's. Every decision is journaled (``designed``) and a
resumed run replays them, so it continues with the points it had chosen.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from labflux import physics
from labflux.analysis.fits.cuts import DEFAULT_VMAX_MAX_M_S, MIN_ALPHA_POINTS
from labflux.errors import EnvelopeError, UserError
from labflux.protocol.labtime import OPERATOR_STEP_S
from labflux.protocol.points import Point, setup_si
from labflux.protocol.summary import summary_rows
from labflux.store.records import RepeatRecord

#: a run's finished repeats by (point, repeat), as the runner keeps them
Repeats = Mapping[tuple[int, int], RepeatRecord]

#: The relative scatter of one repeat's Φ assumed before the run has measured its own (the
#: paper's error bars of "a few per cent"), and its weight in pseudo degrees of freedom.
REPEAT_SCATTER_PRIOR_FRACTION = 0.02
REPEAT_SCATTER_PRIOR_DOF = 2.0
#: New points are offered at these shares of the plateau's gap ratio (Eqn 5 with the current α).
NEW_POINT_GAP_SHARES = (0.3, 0.5, 0.7, 0.85)
#: A candidate within this relative v_max of a point at the same Γ is that point.
SAME_VMAX_FRACTION = 0.02


@dataclass
class Fit:
    """Eqn 5 on one setup's repeats so far."""

    phi0_kg_s: float = math.nan
    alpha: float = math.nan
    alpha_rel_error: float = math.inf  #: the design's own (the joint fit of ln Φ0 and ln α)
    analysis_rel_error: float = math.inf  #: as ``labflux analyze`` states it
    repeat_scatter_fraction: float = REPEAT_SCATTER_PRIOR_FRACTION
    information: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    fit_points: list[int] = field(default_factory=list)  #: vibrated points in α's fit
    plateau_points: list[int] = field(default_factory=list)
    repeats_by_point: dict[int, int] = field(default_factory=dict)
    plateau_gap_ratio_measured: float = math.nan  #: mean measured s/d of the plateau points

    def as_record(self) -> dict:
        def num(x):
            return float(x) if math.isfinite(x) else None

        return {
            "alpha": num(self.alpha),
            "alpha_rel_error": num(self.alpha_rel_error),
            "alpha_rel_error_analysis": num(self.analysis_rel_error),
            "phi0_kg_s": num(self.phi0_kg_s),
            "repeat_scatter_fraction": num(self.repeat_scatter_fraction),
            "fit_points": self.fit_points,
            "plateau_points": self.plateau_points,
            "plateau_gap_ratio": num(self.plateau_gap_ratio_measured),
        }


@dataclass
class Candidate:
    kind: str  #: "new_point", "repeat" or "reference"
    point: Point
    repeats: int
    cost_s: float
    gain: float = 0.0  #: reduction of Var(ln α) per lab second


class AdaptiveDesign:
    """The design of a protocol whose sweep is ``vmax_adaptive`` (``make_plan`` builds it)."""

    def __init__(self, protocol, rig, schedule):
        self.sweep = protocol.sweeps[0]
        self.protocol_name = protocol.name
        self.rig = rig
        self.schedule = schedule
        self.plan = schedule.plan
        targets = self.sweep.setups if self.sweep.setups is not None else range(len(protocol.setups))
        self.setups = [setup_si(i, protocol.setups[i]) for i in targets]
        problems = [
            f"{s.name}: " + "; ".join(why)
            for s in self.setups
            if (why := rig.envelope.setup_problems(s.hole_diameter_m, s.grain_diameter_m))
        ]
        if problems:
            raise EnvelopeError(
                "setup(s) outside the rig's safety envelope; nothing was driven:\n  " + "\n  ".join(problems)
            )
        self.current = -1  #: position in ``setups`` of the setup being designed
        self.setup_start_s = 0.0  #: the plan's lab time when the current setup began
        self.finished = False
        self.outcomes: list[dict] = []  #: one per finished setup: α, its errors, why it stopped

    # -- budget ------------------------------------------------------------------------------
    @property
    def budget_s(self) -> float:
        return self.sweep.max_lab_hours * 3600.0

    @property
    def used_s(self) -> float:
        return self.plan.duration_s - self.setup_start_s

    def budget_lines(self) -> list[str]:
        """What a dry run says instead of a point list."""
        s = self.sweep
        sizes = ", ".join(f"{x.grain_diameter_m * 1e3:g} mm" for x in self.setups)
        return [
            f"Adaptive design (vmax_adaptive): α of Eqn 5 for d = {sizes} to {s.alpha_rel_error * 100:g} % "
            f"(relative standard error), v_max {s.vmax_m_s.start:g}–{s.vmax_m_s.stop:g} m/s at Γ = "
            f"{', '.join(f'{g:g}' for g in s.gammas)}; points on the plateau (s/d ≥ {s.plateau_gap_ratio:g}) "
            f"and above v_max = {DEFAULT_VMAX_MAX_M_S:g} m/s kept out of α's fit.",
            f"Budget: at most {s.max_lab_hours:g} lab hours a setup ({len(self.setups)} setup(s): at most "
            f"{s.max_lab_hours * len(self.setups):g} h). The points above are the first setup's start "
            f"(Φ0 and {s.initial_points} v_max, {s.min_repeats} repeats each); the rest are chosen as the run goes.",
        ]

    # -- placing acquisitions ----------------------------------------------------------------
    def begin(self) -> None:
        """The first setup's start; refused when it alone would spend the budget."""
        self._start_setup()
        if self.used_s > self.budget_s:
            s = self.sweep
            raise UserError(
                f"protocol {self.protocol_name!r}, sweep[0].max_lab_hours: {s.max_lab_hours:g} h is less than the design's start needs "
                f"({self.used_s / 3600:.2f} h for Φ0 and {s.initial_points} v_max × {s.min_repeats} repeats, with the "
                f"operator's steps); raise max_lab_hours or lower initial_points or min_repeats"
            )

    def _start_setup(self) -> list[dict]:
        self.current += 1
        self.setup_start_s = self.plan.duration_s
        s = self.setups[self.current]
        placements = [self._place(Point(len(self.plan.points), s, 0.0, 0.0), self.sweep.min_repeats)]
        for k, v in enumerate(
            np.geomspace(self.sweep.vmax_m_s.start, self.sweep.vmax_m_s.stop, self.sweep.initial_points)
        ):
            gammas = self.sweep.gammas[k % len(self.sweep.gammas) :] + self.sweep.gammas[: k % len(self.sweep.gammas)]
            point = next((p for g in gammas if (p := self._drivable(s, float(v), g)) is not None), None)
            if point is not None:
                placements.append(self._place(point, self.sweep.min_repeats))
        return placements

    def _drivable(self, setup, vmax_m_s: float, gamma: float):
        """The point at (v_max, Γ), or None when the envelope refuses it."""
        f = physics.frequency_from_vmax(vmax_m_s, gamma)
        if self.rig.envelope.drive_problems(f, gamma):
            return None
        return Point(len(self.plan.points), setup, float(f), float(gamma))

    def _place(self, point, repeats: int) -> dict:
        """Schedule ``repeats`` acquisitions of ``point`` (new when its index is the next one)."""
        first = self.plan.repeats_of(point.index)
        placed = self.schedule.add(point, repeats, first_repeat=first)
        return {
            "point": placed.index,
            "setup": placed.setup.index,
            "frequency_hz": placed.frequency_hz,
            "gamma": placed.gamma,
            "vmax_m_s": placed.vmax_m_s,
            "repeats": repeats,
            "first_repeat": first,
        }

    # -- the run asks ------------------------------------------------------------------------
    def extend(self, repeats: Repeats) -> dict | None:
        """The next decision from the repeats finished so far (None once every setup is done)."""
        if self.finished:
            return None
        fit = self.assess(repeats)
        reason = self._stop_reason(fit)
        choice = None if reason else self._choose(fit)
        if reason is None and choice is None:
            reason = (
                f"the budget of {self.sweep.max_lab_hours:g} lab hours has no room for another acquisition; "
                f"{self._alpha_text(fit)}"
            )
        record = {"setup": self.setups[self.current].index, "lab_s_used": self.used_s, **fit.as_record()}
        if reason:
            outcome = {**record, "grain_diameter_m": self.setups[self.current].grain_diameter_m, "reason": reason}
            self.outcomes.append(outcome)
            if self.current + 1 < len(self.setups):
                return {"action": "next_setup", **record, "reason": reason, "placements": self._start_setup()}
            self.finished = True
            return {"action": "finished", **record, "reason": reason, "placements": []}
        assert choice is not None  # no choice is a reason to stop
        return {
            "action": choice.kind,
            **record,
            "gain_per_s": choice.gain,
            "placements": [self._place(choice.point, choice.repeats)],
        }

    def replay(self, decision: dict) -> None:
        """Apply a journaled decision of an earlier attempt of this run."""
        action = decision.get("action")
        if action in ("next_setup", "finished"):
            keep = (
                "setup",
                "lab_s_used",
                "alpha",
                "alpha_rel_error",
                "alpha_rel_error_analysis",
                "phi0_kg_s",
                "repeat_scatter_fraction",
                "fit_points",
                "plateau_points",
                "plateau_gap_ratio",
            )
            self.outcomes.append(
                {
                    **{k: decision.get(k) for k in keep},
                    "grain_diameter_m": self.setups[self.current].grain_diameter_m,
                    "reason": decision.get("reason"),
                }
            )
        if action == "finished":
            self.finished = True
            return
        if action == "next_setup":
            self.current += 1
            self.setup_start_s = self.plan.duration_s
        by_index = {p.index: p for p in self.plan.points}
        setups = {s.index: s for s in self.setups}
        for pl in decision.get("placements", []):
            point = by_index.get(pl["point"]) or Point(
                pl["point"], setups[pl["setup"]], pl["frequency_hz"], pl["gamma"]
            )
            if pl["point"] not in by_index and pl["point"] != len(self.plan.points):
                raise UserError(
                    f"the journal's design places point {pl['point']}; the plan has {len(self.plan.points)}"
                )
            self.schedule.add(point, pl["repeats"], first_repeat=pl["first_repeat"])

    # -- the fit -----------------------------------------------------------------------------
    def assess(self, repeats: Repeats) -> Fit:
        """Eqn 5 fitted to the current setup's finished repeats."""
        setup = self.setups[self.current]
        d = setup.grain_diameter_m
        points = {p.index: p for p in self.plan.points if p.setup.index == setup.index}
        per_point: dict[int, list[tuple[float, float]]] = {}
        for (pi, _), rec in sorted(repeats.items()):
            if pi not in points:
                continue
            flux, err = rec.flux_kg_s, rec.flux_stderr_kg_s
            if flux is None or not math.isfinite(flux) or flux <= 0:
                continue
            layers = rec.bed_layers_mean  # NaN: the bed's depth not known at both ends
            factor = physics.bed_mass_factor(layers) if math.isfinite(layers) else 1.0
            rel = err / flux if err is not None and math.isfinite(err) else 0.0
            per_point.setdefault(pi, []).append((math.log(flux / factor), rel * rel))
        fit = Fit(repeats_by_point={pi: len(v) for pi, v in per_point.items()})
        # The repeat-to-repeat scatter, pooled over the points, with the prior's weight
        ss = sum(sum((y - np.mean([a for a, _ in obs])) ** 2 for y, _ in obs) for obs in per_point.values())
        dof = sum(len(obs) - 1 for obs in per_point.values())
        stated = [e for obs in per_point.values() for _, e in obs]
        mean_stated = float(np.mean(stated)) if stated else 0.0
        total = (ss + REPEAT_SCATTER_PRIOR_DOF * (REPEAT_SCATTER_PRIOR_FRACTION**2 + mean_stated)) / (
            dof + REPEAT_SCATTER_PRIOR_DOF
        )
        scatter2 = max(total - mean_stated, 0.0)
        fit.repeat_scatter_fraction = math.sqrt(scatter2)
        reference = [pi for pi in per_point if not points[pi].vibrated]
        if not reference:
            return fit
        g_d = physics.G_M_S2 * d
        x_of = {pi: points[pi].vmax_m_s ** 2 / g_d for pi in per_point}
        mean_y = {pi: float(np.mean([y for y, _ in obs])) for pi, obs in per_point.items()}
        a = float(np.mean([y for pi in reference for y, _ in per_point[pi]]))
        vibrated = [
            pi for pi in per_point if points[pi].vibrated and points[pi].vmax_m_s <= DEFAULT_VMAX_MAX_M_S * (1 + 1e-9)
        ]
        plateau_share = self.sweep.plateau_gap_ratio

        def measured_gap(pi: int, ln_phi0: float) -> float:
            r = math.exp(mean_y[pi] - ln_phi0)
            return r ** (-1.0 / 3.0) - 1.0 if r > 0 else math.inf

        guesses = [x_of[pi] / g for pi in vibrated if 0 < (g := measured_gap(pi, a)) < plateau_share]
        b = math.log(float(np.median(guesses))) if guesses else math.log(float(physics.alpha_for_grain(d)))
        used: list[int] = []
        cov = None
        for _ in range(6):  # the fit's points and the fit, to a fixed point
            chosen = [
                pi for pi in vibrated if x_of[pi] * math.exp(-b) < plateau_share and measured_gap(pi, a) < plateau_share
            ]
            a, b, cov, info = self._fit_eqn5(chosen + reference, per_point, x_of, scatter2, a, b)
            if chosen == used:
                break
            used = chosen
        fit.fit_points = used
        fit.plateau_points = [
            pi
            for pi in per_point
            if points[pi].vibrated
            and pi not in used
            and (measured_gap(pi, a) >= plateau_share or x_of[pi] * math.exp(-b) >= plateau_share)
        ]
        gaps = [g for g in (measured_gap(pi, a) for pi in fit.plateau_points) if math.isfinite(g)]
        fit.plateau_gap_ratio_measured = float(np.mean(gaps)) if gaps else math.nan
        fit.phi0_kg_s, fit.alpha, fit.information = math.exp(a), math.exp(b), info
        if used and cov is not None and np.isfinite(cov[1, 1]) and cov[1, 1] >= 0:
            fit.alpha_rel_error = math.sqrt(cov[1, 1])
        fit.analysis_rel_error = self._analysis_rel_error(repeats, setup)
        return fit

    @staticmethod
    def _fit_eqn5(chosen, per_point, x_of, scatter2, a0, b0):
        """Weighted least squares of ln Φ = a − 3 ln(1 + x e^−b) on the chosen points' repeats:
        (a, b, covariance, information)."""
        from scipy.optimize import least_squares  # heavy: only a running design fits, not planning or listing

        x = np.array([x_of[pi] for pi in chosen for _ in per_point[pi]], float)
        y = np.array([yy for pi in chosen for yy, _ in per_point[pi]], float)
        w = 1.0 / np.sqrt(np.array([scatter2 + e for pi in chosen for _, e in per_point[pi]], float))
        if not np.any(x > 0):
            return float(np.mean(y)), b0, None, np.zeros((2, 2))

        def resid(p):
            return (y - p[0] + 3.0 * np.log1p(x * np.exp(-p[1]))) * w

        sol = least_squares(resid, [a0, b0], method="lm")
        a, b = float(sol.x[0]), float(sol.x[1])
        q = x * math.exp(-b)
        grad = np.stack([np.ones_like(x), 3.0 * q / (1.0 + q)], axis=1)  # ∂ lnΦ / ∂(a, b)
        info = (grad * (w**2)[:, None]).T @ grad
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            cov = None
        return a, b, cov, info

    def _analysis_rel_error(self, repeats: Repeats, setup) -> float:
        """α's relative error as ``labflux analyze`` would state it for this setup now."""
        import pandas as pd  # heavy: only a running design fits, not planning or listing

        from labflux.analysis.columns import DEPTH_CORRECTED
        from labflux.analysis.fits.depth import correct_for_depth  # pandas: as above
        from labflux.analysis.fits.dilation import fit_alpha  # pandas and scipy.optimize: as above
        from labflux.analysis.fits.reference import normalize  # pandas: as above
        from labflux.analysis.runs import setup_keys  # pandas and the store's readers: as above

        rows = [r for r in summary_rows(self.plan, repeats) if r["setup"] == setup.index and r["n_repeats"] > 0]
        if not rows:
            return math.inf
        df = pd.DataFrame(rows)
        df.insert(0, "run_id", "design")
        df["setup_key"] = setup_keys(df)
        try:
            fits, _ = fit_alpha(normalize(correct_for_depth(df), flux=DEPTH_CORRECTED))
        except UserError:
            return math.inf
        rel = [f.alpha.stderr / f.alpha.value for f in fits if f.alpha.value > 0]
        return float(rel[0]) if rel and math.isfinite(rel[0]) else math.inf

    # -- the choice --------------------------------------------------------------------------
    def _stop_reason(self, fit: Fit) -> str | None:
        target = self.sweep.alpha_rel_error
        enough = len([pi for pi in fit.fit_points if fit.repeats_by_point.get(pi, 0) >= 2]) >= MIN_ALPHA_POINTS
        if enough and fit.alpha_rel_error <= target and fit.analysis_rel_error <= target:
            return self._alpha_text(fit)
        if self.used_s >= self.budget_s:
            return f"the budget of {self.sweep.max_lab_hours:g} lab hours is spent; {self._alpha_text(fit)}"
        return None

    def _alpha_text(self, fit: Fit) -> str:
        """How well α is known (its value is the analysis'), the lab time, and the plateau."""
        plateau = ""
        if fit.plateau_points:
            by_index = {p.index: p for p in self.plan.points}
            onset = min(by_index[pi].vmax_m_s for pi in fit.plateau_points)
            plateau = (
                f"; plateau from v_max = {onset:.3g} m/s (s/d = {fit.plateau_gap_ratio_measured:.2f} measured), "
                f"kept out of α's fit"
            )
        worst = max(fit.alpha_rel_error, fit.analysis_rel_error)
        return (
            f"α known to {worst * 100:.2f} % (target {self.sweep.alpha_rel_error * 100:g} %) after "
            f"{self.used_s / 3600:.2f} lab hours{plateau}"
        )

    def _candidates(self, fit: Fit) -> list[Candidate]:
        setup = self.setups[self.current]
        points = {p.index: p for p in self.plan.points if p.setup.index == setup.index}
        sched = self.schedule
        inv = sched.inventory
        may_lose_kg = max(inv.full_kg - inv.floor_kg, 1e-12)

        def cost(p, n: int) -> float:
            per = sched.repeat_cost_s(p)
            refill = sched.flux_now(p) * per / may_lose_kg * OPERATOR_STEP_S["refill"]
            return n * (per + refill)

        out = []
        for pi, p in points.items():
            if not p.vibrated:
                out.append(Candidate("reference", p, 1, cost(p, 1)))
            elif pi in fit.fit_points:
                out.append(Candidate("repeat", p, 1, cost(p, 1)))
        d = setup.grain_diameter_m
        top = min(self.sweep.vmax_m_s.stop, DEFAULT_VMAX_MAX_M_S)
        per_gamma = {g: sum(1 for p in points.values() if p.vibrated and p.gamma == g) for g in self.sweep.gammas}
        for share in NEW_POINT_GAP_SHARES:
            v = math.sqrt(share * self.sweep.plateau_gap_ratio * fit.alpha * physics.G_M_S2 * d)
            v = min(max(v, self.sweep.vmax_m_s.start), top)
            for g in sorted(self.sweep.gammas, key=lambda g: per_gamma[g]):
                if any(
                    p.vibrated and p.gamma == g and abs(p.vmax_m_s / v - 1) < SAME_VMAX_FRACTION
                    for p in points.values()
                ):
                    continue
                p = self._drivable(setup, v, g)
                if p is not None:
                    out.append(Candidate("new_point", p, self.sweep.min_repeats, cost(p, self.sweep.min_repeats)))
        return out

    def _choose(self, fit: Fit) -> Candidate | None:
        """The candidate with the largest reduction of Var(ln α) per lab second that fits the budget;
        a new point while α's fit has fewer than its minimum of points."""
        if not math.isfinite(fit.alpha):
            return None
        left_s = self.budget_s - self.used_s
        candidates = [c for c in self._candidates(fit) if c.cost_s <= left_s]
        n_fit = len([pi for pi in fit.fit_points if fit.repeats_by_point.get(pi, 0) >= 2])
        if n_fit < MIN_ALPHA_POINTS:
            candidates = [c for c in candidates if c.kind == "new_point"] or candidates
        if not candidates:
            return None
        s2 = fit.repeat_scatter_fraction**2 + 1e-12
        base = fit.information + np.eye(2) * 1e-9  # invertible before α's fit has points
        v_now = float(np.linalg.inv(base)[1, 1])
        d = self.setups[self.current].grain_diameter_m
        for c in candidates:
            q = (c.point.vmax_m_s**2 / (physics.G_M_S2 * d)) / fit.alpha if c.point.vibrated else 0.0
            g = np.array([1.0, 3.0 * q / (1.0 + q)])
            after = base + c.repeats * np.outer(g, g) / s2
            c.gain = (v_now - float(np.linalg.inv(after)[1, 1])) / c.cost_s
        best = max(c.gain for c in candidates)
        return next(c for c in candidates if c.gain >= best * (1 - 1e-9))
