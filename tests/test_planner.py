"""The planner: envelope, inventory, the shipped protocols."""

import re

import numpy as np
import pytest

from conftest import PROTOCOLS, SMALL_PROTOCOL
from labflux import physics
from labflux.errors import EnvelopeError, UserError
from labflux.protocol.plan import OperatorStep, make_plan
from labflux.protocol.spec import load_protocol
from labflux.rigspec import BalanceSpec, Envelope, RigSpec
from labflux.sim.rig import build_sim_rig


def plan_of(write_protocol, text):
    return make_plan(load_protocol(write_protocol(text)), RigSpec())


@pytest.mark.parametrize(
    "sweep,needle",
    [
        ('kind = "frequency_gamma"\ngammas = [10.0]\nfrequencies_hz = [10.0]', "exceeds the 12 mm stroke"),
        ('kind = "frequency_gamma"\ngammas = [4.0]\nfrequencies_hz = [500.0]', "outside 6–400 Hz"),
        ('kind = "frequency_gamma"\ngammas = [12.0]\nfrequencies_hz = [100.0]', "Γ = 12 is outside 1.25–10"),
        ('kind = "amplitude"\ngamma = 4.0\namplitudes_mm = [15.0]', "exceeds the 12 mm stroke"),
        # the lower bounds: f ≥ 6 Hz, Γ ≥ 1.25 (README "The safety envelope")
        ('kind = "frequency_gamma"\ngammas = [1.25]\nfrequencies_hz = [5.9]', "f = 5.9 Hz is outside 6–400 Hz"),
        ('kind = "frequency_gamma"\ngammas = [1.2]\nfrequencies_hz = [50.0]', "Γ = 1.2 is outside 1.25–10"),
        ('kind = "vmax"\ngammas = [1.0]\nvmax_m_s = [0.1]', "Γ = 1 is outside 1.25–10"),
    ],
)
def test_envelope_rejects_the_point_and_names_it(write_protocol, sweep, needle):
    text = f'name = "x"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\n{sweep}\n'
    with pytest.raises(EnvelopeError) as exc:
        plan_of(write_protocol, text)
    assert needle in str(exc.value)
    assert "point 0 (D = 6.4 mm, d = 0.91 mm" in str(exc.value)


def test_the_envelope_bounds_themselves_are_inside():
    env = RigSpec().envelope
    assert env.drive_problems(6.0, 1.25) == []  # A = 8.6 mm: inside the stroke
    assert env.drive_problems(400.0, 10.0) == []
    assert env.drive_problems(6.0 * (1 - 1e-6), 1.25) and env.drive_problems(400.0 * (1 + 1e-6), 10.0)
    assert env.drive_problems(100.0, 1.25 * (1 - 1e-6)) and env.drive_problems(100.0, 10.0 * (1 + 1e-6))
    assert env.min_frequency_for_gamma_hz(1.25) == 6.0  # the stroke does not bind at Γ = 1.25
    assert env.max_gamma_at(400.0) == 10.0


def test_the_velocity_limit_binds_when_it_is_below_what_the_stroke_allows():
    """With the defaults the stroke binds first (v_max ≤ 1.08 m/s); a 0.5 m/s shaker shows
    the velocity limit: f ≥ Γ g / (2π v_max), Γ ≤ v_max ω / g."""
    env = Envelope(max_vmax_m_s=0.5)
    assert env.drive_problems(20.0, 4.0) == []  # 0.31 m/s
    (why,) = env.drive_problems(10.0, 4.0)  # 0.62 m/s; A = 9.9 mm is inside the stroke
    assert why == "peak velocity 0.625 m/s exceeds 0.5 m/s"
    f_at_limit = 4.0 * 9.81 / (2 * np.pi * 0.5)
    assert env.drive_problems(f_at_limit, 4.0) == [] and env.drive_problems(f_at_limit * 0.999, 4.0)
    assert env.min_frequency_for_gamma_hz(4.0) == pytest.approx(f_at_limit, rel=1e-12)
    assert env.max_gamma_at(10.0) == pytest.approx(0.5 * 2 * np.pi * 10 / 9.81, rel=1e-12)  # 3.20
    assert RigSpec().envelope.max_gamma_at(10.0) == pytest.approx(0.012 * (2 * np.pi * 10) ** 2 / 9.81, rel=1e-12)


def test_the_stroke_message_names_the_lowest_frequency_that_fits():
    (why,) = RigSpec().envelope.drive_problems(10.0, 10.0)
    # A = 10 · 9.81 / (2π 10)² = 24.8 mm; f ≥ √(10 · 9.81 / 0.012) / 2π = 14.4 Hz
    assert why == "amplitude 24.8 mm exceeds the 12 mm stroke (Γ = 10 needs f ≥ 14.4 Hz)"


def test_the_hole_to_grain_limit_itself_is_allowed():
    ratio = 6.4e-3 / 0.91e-3
    assert Envelope(min_hole_to_grain_ratio=ratio).setup_problems(6.4e-3, 0.91e-3) == []
    assert Envelope(min_hole_to_grain_ratio=ratio * 1.001).setup_problems(6.4e-3, 0.91e-3)


def test_the_shaker_refuses_a_drive_below_the_envelope():
    rig = build_sim_rig()
    for f, gamma in ((5.0, 1.25), (50.0, 1.0)):
        with pytest.raises(EnvelopeError, match="outside"):
            rig.shaker.drive(f, gamma)
    assert not rig.shaker.driven


def test_hole_too_small_for_grains_is_rejected(write_protocol):
    text = 'name = "x"\n[[setup]]\nhole_diameter_mm = 3.0\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n'
    with pytest.raises(EnvelopeError, match=r"D/d = 3.3 is below 3.6"):
        plan_of(write_protocol, text)


def test_hole_that_drains_the_vessel_in_one_acquisition_is_refused_with_a_way_out(write_protocol):
    text = 'name = "x"\n[[setup]]\nhole_diameter_mm = 12.0\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n'
    with pytest.raises(UserError, match=r"drains \d+ layers.*use acquisition_s ≤ \d+ s") as exc:
        plan_of(write_protocol, text)
    # the way out is the longest acquisition that fits: it plans, one second more does not
    longest = int(re.search(r"acquisition_s ≤ (\d+) s", str(exc.value)).group(1))
    # by hand: 70 layers of 24.8 g over Beverloo's 31.9 g/s with the 5 % margin, less the tare
    phi0 = physics.beverloo_flux_kg_s(12e-3, 0.91e-3)
    assert longest == pytest.approx(70 * physics.layer_mass_kg(0.91e-3) / (1.05 * phi0) - 0.5, abs=1.0)
    plan_of(write_protocol, text.replace('name = "x"', f'name = "x"\nacquisition_s = {longest - 1}'))
    with pytest.raises(UserError, match="drains"):
        plan_of(write_protocol, text.replace('name = "x"', f'name = "x"\nacquisition_s = {longest + 2}'))


def test_an_acquisition_that_overfills_the_collector_is_refused_naming_the_capacity(write_protocol):
    """README: the collector may not pass the balance's capacity (the collector's own mass
    included, 5 % kept free). 5 g/s for 120 s is 630 g with the margin: over 600 g × 0.95 − 250 g."""
    text = 'name = "x"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\nkind = "unvibrated"\n'
    small = RigSpec(balance=BalanceSpec(capacity_g=600.0))
    with pytest.raises(UserError, match=r"point 0 .*collects 6\d\d g, more than the balance's 600 g capacity"):
        make_plan(load_protocol(write_protocol(text)), small)
    # 1000 g holds one acquisition (1000 × 0.95 − 250 = 700 g) but not two: the collector is emptied
    plan = make_plan(load_protocol(write_protocol(text)), RigSpec(balance=BalanceSpec(capacity_g=1000.0)))
    emptied = [isinstance(s, OperatorStep) and s.empty_collector for s in plan.steps]
    assert sum(emptied) == plan.protocol.repeats - 1
    # never two acquisitions without an emptying between them
    acquire = [not isinstance(s, OperatorStep) for s in plan.steps]
    between = [i for i, a in enumerate(acquire) if a]
    assert all(any(emptied[i:j]) for i, j in zip(between, between[1:]))


def _simulate_inventory(plan):
    """Run the plan's steps on a simulated rig, recording layers and balance load."""
    rig = build_sim_rig()
    world = rig.state
    lows, highs, loads = [], [], []
    for step in plan.steps:
        if isinstance(step, OperatorStep):
            rig.operator.perform(step)
            continue
        p = plan.points[step.point]
        if p.vibrated:
            world.drive.frequency_hz, world.drive.gamma_to, world.drive.gamma_from = p.frequency_hz, p.gamma, p.gamma
        else:
            world.drive.gamma_to = world.drive.gamma_from = 0.0
        highs.append(world.bed_layers)
        rig.clock.sleep(plan.protocol.acquisition_s + 5.0)
        world.advance_to(rig.clock.now())
        lows.append(world.bed_layers)
        loads.append(world.collected_kg + RigSpec().balance.collector_mass_g * 1e-3)
    return np.array(lows), np.array(highs), np.array(loads)


@pytest.mark.parametrize("name", ["quickstart", "fig1_hole_diameter", "fig4_grain_size"])
def test_operator_steps_keep_the_bed_within_20_to_90_layers_and_the_balance_under_capacity(name):
    plan = make_plan(load_protocol(PROTOCOLS / f"{name}.toml"), RigSpec())
    assert any(s.kind == "refill" for s in plan.operator_steps)
    lows, highs, loads = _simulate_inventory(plan)
    assert lows.min() >= 20 * 0.97  # the plan's 5 % margin absorbs the repeat scatter
    assert highs.max() <= 90 + 1e-9
    assert loads.max() < RigSpec().balance.capacity_g * 1e-3


def test_changing_grains_inserts_a_change_step_and_refills(write_protocol):
    text = """name = "x"
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[setup]]
hole_diameter_mm = 9.5
grain_diameter_mm = 2.0
[[sweep]]
kind = "unvibrated"
"""
    plan = plan_of(write_protocol, text)
    kinds = [s.kind for s in plan.operator_steps]
    assert kinds[0] == "prepare" and "change_setup" in kinds
    change = next(s for s in plan.operator_steps if s.kind == "change_setup")
    assert change.fill_to_layers == 90 and "2 mm grains" in change.message


def test_duration_estimate_counts_acquisitions_and_operator_steps(write_protocol):
    plan = plan_of(write_protocol, SMALL_PROTOCOL)
    assert plan.n_acquisitions == 3 * 3
    assert plan.duration_s > plan.acquisition_total_s == 9 * 20
    assert plan.duration_s >= plan.acquisition_total_s + plan.operator_total_s


def test_shipped_figure_protocols_cover_what_the_paper_shows():
    spec = RigSpec()
    fig1 = make_plan(load_protocol(PROTOCOLS / "fig1_hole_diameter.toml"), spec)
    holes = {p.setup.hole_diameter_m for p in fig1.points if not p.vibrated}
    assert len(holes) >= 5 and min(holes) / 0.91e-3 >= 3.6

    fig2 = make_plan(load_protocol(PROTOCOLS / "fig2_amplitude.toml"), spec)
    assert len({p.setup.hole_diameter_m for p in fig2.points}) == 4
    assert {p.gamma for p in fig2.points if p.vibrated} == {4.0}

    fig3 = make_plan(load_protocol(PROTOCOLS / "fig3_frequency_sweep.toml"), spec)
    for g in (1.25, 1.5, 2.0, 4.0, 6.0, 10.0):
        freqs = sorted(p.frequency_hz for p in fig3.points if p.gamma == g)
        assert len(freqs) >= 10 and 6.0 <= freqs[0] and freqs[-1] <= 400.0
        assert np.allclose(np.diff(np.log(freqs)), np.diff(np.log(freqs))[0])  # log-spaced
        assert max(physics.amplitude_m(f, g) for f in freqs) <= 12e-3 + 1e-12

    fig4 = make_plan(load_protocol(PROTOCOLS / "fig4_grain_size.toml"), spec)
    assert {p.setup.grain_diameter_m for p in fig4.points} == {0.91e-3, 2e-3, 3e-3}
    assert min(p.gamma for p in fig4.points if p.vibrated) >= 2.0

    quick = make_plan(load_protocol(PROTOCOLS / "quickstart.toml"), spec)
    assert quick.protocol.acquisition_s == 120 and quick.protocol.repeats == 5
    top = max(quick.points, key=lambda p: p.frequency_hz)
    assert top.predicted_flux_kg_s == pytest.approx(physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3), rel=0.01)


def test_the_envelope_gives_one_gamma_limit_the_loop_and_the_planner_share():
    """max_gamma_at(f) is what drive_problems accepts, and min_frequency_for_gamma_hz inverts it."""
    env = RigSpec().envelope
    for gamma in (1.25, 2.0, 4.0, 6.0, 10.0):
        f_min = env.min_frequency_for_gamma_hz(gamma)
        assert env.max_gamma_at(f_min) == pytest.approx(gamma, rel=1e-9) or f_min == env.min_frequency_hz
        assert not env.drive_problems(f_min, gamma)
        assert env.drive_problems(f_min * 0.99, gamma) or f_min == env.min_frequency_hz
    for f in (6.0, 10.0, 14.0, 50.0, 400.0):
        limit = env.max_gamma_at(f)
        assert limit <= env.max_gamma
        if limit >= env.min_gamma:
            assert not env.drive_problems(f, limit * (1 - 1e-9))
        assert env.drive_problems(f, limit * 1.01)


def test_the_lab_time_is_the_operator_steps_then_each_repeat_settle_tare_and_acquisition(write_protocol):
    from labflux.protocol.labtime import OPERATOR_STEP_S, SETTLE_NEW_SETPOINT_S, TARE_S

    plan = plan_of(write_protocol, SMALL_PROTOCOL)  # unvibrated, then 30 and 200 Hz at Γ 4; 3 × 20 s each
    assert [s.kind for s in plan.operator_steps] == ["prepare"]
    hold_s = plan.protocol.settle.hold_s
    assert plan.operator_total_s == OPERATOR_STEP_S["prepare"]
    assert plan.acquisition_total_s == 9 * 20
    unvibrated = 3 * (TARE_S + 20)
    vibrated = 2 * 3 * (SETTLE_NEW_SETPOINT_S + hold_s + TARE_S + 20)  # a new set-point each point
    assert plan.duration_s == pytest.approx(OPERATOR_STEP_S["prepare"] + unvibrated + vibrated)
    assert [(s.point, s.repeat) for s in plan.steps if not isinstance(s, OperatorStep)] == [
        (p, r) for p in range(3) for r in range(3)]
    assert [p.index for p in plan.points] == [0, 1, 2] and plan.vessel_diameter_m == RigSpec().vessel.diameter_mm * 1e-3


def test_a_points_parameters_are_the_data_contracts_columns():
    from labflux.store.contract import SUMMARY_COLUMNS

    rig = RigSpec()
    plan = make_plan(load_protocol(PROTOCOLS / "quickstart.toml"), rig)
    for p in plan.points:
        params = p.parameters()
        assert set(params) - {"particle_density_kg_m3"} <= set(SUMMARY_COLUMNS)  # that one: the m(t) metadata only
        s = p.setup
        assert params == {
            "point": p.index, "setup": s.index, "label": s.name, "hole_diameter_m": s.hole_diameter_m,
            "grain_diameter_m": s.grain_diameter_m, "bulk_density_kg_m3": s.bulk_density_kg_m3,
            "particle_density_kg_m3": s.particle_density_kg_m3, "vibrated": p.gamma > 0,
            "frequency_hz": p.frequency_hz, "gamma": p.gamma,
            "amplitude_m": physics.amplitude_m(p.frequency_hz, p.gamma) if p.gamma > 0 else 0.0,
            "vmax_m_s": physics.peak_velocity_m_s(p.frequency_hz, p.gamma) if p.gamma > 0 else 0.0}
        assert s.name == plan.protocol.setups[s.index].name


def test_a_summary_row_is_the_data_contracts_columns_taken_by_name_and_a_missing_or_stray_one_is_an_error():
    """``protocol.summary`` names no column list of its own: it takes each contract column by name."""
    from labflux.protocol.summary import contract_row, summary_rows
    from labflux.store.contract import SUMMARY_COLUMNS
    from labflux.store.records import RepeatRecord

    plan = make_plan(load_protocol(PROTOCOLS / "quickstart.toml"), RigSpec())
    repeats = {(0, r): RepeatRecord(step=1 + r, point=0, repeat=r, flux_kg_s=5e-3 + r * 1e-5, flux_stderr_kg_s=1e-5)
               for r in range(2)}
    rows = summary_rows(plan, repeats)
    assert [tuple(row) for row in rows] == [(*SUMMARY_COLUMNS, "point_findings")] * len(plan.points)
    assert rows[0]["n_repeats"] == 2 and rows[0]["flux_kg_s"] == pytest.approx(5.005e-3)
    assert [row["n_repeats"] for row in rows[1:]] == [0] * (len(plan.points) - 1)
    whole = dict(rows[0])
    with pytest.raises(LookupError, match="summary column 'quality_notes'"):
        contract_row({k: v for k, v in whole.items() if k != "quality_notes"}, {})
    with pytest.raises(LookupError, match="summary value.s. flux_median_kg_s: not columns of the data contract"):
        contract_row(whole, {"flux_median_kg_s": 5e-3})


def test_many_points_outside_the_envelope_are_listed_eight_then_counted(write_protocol):
    freqs = ", ".join(str(f) for f in range(401, 411))  # ten frequencies above 400 Hz
    text = (f'name = "x"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\n'
            f'kind = "frequency_gamma"\ngammas = [12.0]\nfrequencies_hz = [{freqs}]\n')
    with pytest.raises(EnvelopeError) as info:
        plan_of(write_protocol, text)
    lines = str(info.value).splitlines()
    assert lines[0] == "10 point(s) outside the rig's safety envelope; nothing was driven:"
    assert len(lines) == 1 + 8 + 1 and lines[-1] == "  ... and 2 more"
    assert lines[1] == "  point 0 (D = 6.4 mm, d = 0.91 mm, f = 401 Hz, Γ = 12): f = 401 Hz is outside 6–400 Hz; Γ = 12 is outside 1.25–10"


def test_the_operator_reads_what_to_fit_load_refill_and_empty_with_its_figures():
    rig = RigSpec()
    plan = make_plan(load_protocol(PROTOCOLS / "fig2_amplitude.toml"), rig)
    steps = plan.operator_steps
    first = steps[0].setup
    layer_g = physics.layer_mass_kg(first.grain_diameter_m, first.bulk_density_kg_m3, rig.vessel.diameter_mm * 1e-3) * 1e3
    assert steps[0].kind == "prepare" and steps[0].message == (
        f"Fit the D = {first.hole_diameter_m * 1e3:g} mm hole plate, load {first.grain_diameter_m * 1e3:g} mm grains "
        f"to {rig.vessel.max_layers:g} layers ({rig.vessel.max_layers * layer_g:.0f} g), put the empty collector on the balance")
    change = next(s for s in steps if s.kind == "change_setup")
    assert change.message == f"Change the hole plate to D = {change.setup.hole_diameter_m * 1e3:g} mm"
    assert change.fill_to_layers is None and not change.empty_collector  # same grains: the bed stays
    may_lose_g = (rig.vessel.max_layers - rig.vessel.min_layers) * layer_g
    capacity_g = rig.balance.capacity_g * (1 - rig.balance.load_margin_fraction) - rig.balance.collector_mass_g
    for s in steps[1:]:
        assert s.setup is not None
        if s.kind == "refill":
            added = float(re.search(r"Refill the vessel to 90 layers \(add (\d+) g\)", s.message).group(1))
            assert 0.5 * may_lose_g < added <= may_lose_g and s.fill_to_layers == rig.vessel.max_layers
        if s.kind == "empty_collector":
            emptied = float(re.fullmatch(r"Empty the collector \((\d+) g\)", s.message).group(1))
            assert 0.5 * capacity_g < emptied <= capacity_g and s.fill_to_layers is None and s.empty_collector


def test_every_operator_steps_time_is_counted_and_unvibrated_points_have_no_drive():
    from labflux.protocol.labtime import OPERATOR_STEP_S

    plan = make_plan(load_protocol(PROTOCOLS / "fig2_amplitude.toml"), RigSpec())
    assert len(plan.operator_steps) > 3
    assert plan.operator_total_s == pytest.approx(sum(OPERATOR_STEP_S[s.kind] for s in plan.operator_steps))
    assert plan.duration_s > plan.operator_total_s + plan.acquisition_total_s
    quick = make_plan(load_protocol(PROTOCOLS / "quickstart.toml"), RigSpec())
    still = [p for p in quick.points if not p.vibrated]
    assert still and all((p.frequency_hz, p.gamma, p.amplitude_m, p.vmax_m_s) == (0.0, 0.0, 0.0, 0.0) for p in still)


@pytest.mark.parametrize("n_bad", [1, 8, 9])
def test_points_outside_the_envelope_are_all_listed_up_to_eight(write_protocol, n_bad):
    freqs = ", ".join(str(f) for f in range(401, 401 + n_bad))
    text = (f'name = "x"\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n[[sweep]]\n'
            f'kind = "frequency_gamma"\ngammas = [4.0]\nfrequencies_hz = [{freqs}]\n')
    with pytest.raises(EnvelopeError) as info:
        plan_of(write_protocol, text)
    lines = str(info.value).splitlines()
    assert len(lines) == 1 + min(n_bad, 8) + (n_bad > 8)
    assert (lines[-1] == f"  ... and {n_bad - 8} more") == (n_bad > 8)


def _frequency_list_protocol(write_protocol, freqs, name="big"):
    return load_protocol(write_protocol(
        f'name = "{name}"\nacquisition_s = 10\nrepeats = 1\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n'
        f'[[sweep]]\nkind = "frequency_gamma"\ngammas = [4.0]\nfrequencies_hz = [{", ".join(map(repr, freqs))}]\n',
        name=f"{name}.toml"))


def test_a_10000_point_plan_is_the_plan_of_its_first_points_continued_and_keeps_the_bed(write_protocol):
    """The planner is sequential: a large protocol's plan begins with the plan of its first
    points, holds every point once in order, and its refills keep the bed within its layers
    with none to spare (the planner once took 80 s of CPU for 10,000 points)."""
    freqs = [round(60.0 + 300.0 * i / 9_999, 6) for i in range(10_000)]
    big = make_plan(_frequency_list_protocol(write_protocol, freqs), RigSpec())
    head = make_plan(_frequency_list_protocol(write_protocol, freqs[:700], "head"), RigSpec())
    assert [s.point for s in big.steps if not isinstance(s, OperatorStep)] == list(range(10_000))
    assert [p.index for p in big.points] == list(range(10_000))
    assert big.points[:700] == head.points
    cut = next(i for i, s in enumerate(big.steps) if not isinstance(s, OperatorStep) and s.point == 699)
    assert big.steps[:cut + 1] == head.steps[:cut + 1]
    assert len(head.steps) in (cut + 1, cut + 2)  # at most an operator step after the last acquisition
    # replay the refills: the bed's least depth is 20 layers and the vessel holds 90
    rig = RigSpec()
    layer_kg = physics.layer_mass_kg(0.91e-3, physics.BULK_DENSITY_KG_M3, rig.vessel.diameter_mm * 1e-3)
    per_repeat_s = big.duration_s - big.operator_total_s
    per_repeat_s /= big.n_acquisitions
    vessel_kg, drained_kg, lowest = 0.0, 0.0, np.inf
    for s in big.steps:
        if isinstance(s, OperatorStep):
            if s.fill_to_layers:
                vessel_kg = s.fill_to_layers * layer_kg
            continue
        drain = big.points[s.point].predicted_flux_kg_s * per_repeat_s
        vessel_kg -= drain
        drained_kg += drain
        lowest = min(lowest, vessel_kg / layer_kg)
    assert lowest >= rig.vessel.min_layers
    refills = sum(s.kind == "refill" for s in big.operator_steps)
    usable_kg = (rig.vessel.max_layers - rig.vessel.min_layers) * layer_kg
    assert refills <= drained_kg / usable_kg * 1.06 + 1  # the 5 % drain margin, no refill to spare


def test_a_protocol_past_the_size_limit_is_refused_in_one_line_naming_it(write_protocol, capsys):
    from labflux.cli import main as labflux_main
    from labflux.protocol.plan import MAX_ACQUISITIONS

    gammas = ", ".join(f"{1.5 + 0.05 * i:.2f}" for i in range(101))  # 101 Γ × 1000 frequencies
    path = write_protocol(f'name = "huge"\nrepeats = 1\n[[setup]]\nhole_diameter_mm = 6.4\ngrain_diameter_mm = 0.91\n'
                          f'[[sweep]]\nkind = "frequency_gamma"\ngammas = [{gammas}]\n'
                          f'frequencies_hz = {{start = 50, stop = 400, count = 1000}}\n')
    with pytest.raises(UserError, match=f"101000 acquisitions, more than the {MAX_ACQUISITIONS} a protocol may hold"):
        make_plan(load_protocol(path), RigSpec())
    assert labflux_main(["run", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "101000 points × 1 repeat = 101000 acquisitions" in err
