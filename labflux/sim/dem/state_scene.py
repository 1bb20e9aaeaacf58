"""The DEM scene of a FlowState: what the ``dem`` flux model simulates for one set-point.

Glass-like grains of the state's diameter in a periodic box around the hole, sized as the
calibration scenes (protocols/scenes/paper_beads/: box ≥ max(2.5 D, 26 d) wide, bed ≥ max(2 D,
20 d) deep; a periodic box has no wall, so the reference's D + 30 d silo-wall rule does not
apply), a closed-floor settle, then the flow, in the vessel frame when vibrated, until Φ's
standard error reaches ``target_precision``. The grains are stiffened at small drive amplitudes
(``softened_modulus``).

The DEM finds its own bulk density: ``FlowState.bulk_density_kg_m3`` is not an input, and the
bed depth is capped at ``max_layers`` (the flux depends on depth by under 10 %, paper).
"""

from __future__ import annotations

import math

from labflux import physics
from labflux.flux_model import FlowState
from labflux.sim.dem.parameters import DemParameters
from labflux.sim.dem.scene import Scene, parse_scene

#: The LIGGGHTS discharge scene's softened E over its grain diameter: 5e7 Pa / 2 mm. At the
#: same E/d (and so the same E/(ρ g d)) scenes of any d are the same dimensionless problem.
LIGGGHTS_E_PER_D_PA_M = 5.0e7 / 2.0e-3


def softened_modulus(state: FlowState, p: DemParameters, layers: float) -> float:
    """Smallest E ≥ the base modulus (``youngs_modulus_pa``, or E/d scaled) whose static overlap under the bed stays below
    ``overlap_to_amplitude`` × A (the binding rule at high f, small A); capped at glass."""
    e = p.youngs_modulus_pa if p.youngs_modulus_pa is not None else LIGGGHTS_E_PER_D_PA_M * state.grain_diameter_m
    if state.frequency_hz > 0 and state.gamma > 0:
        a = physics.amplitude_m(state.frequency_hz, state.gamma)
        r = 0.5 * state.grain_diameter_m
        m = physics.grain_mass_kg(state.grain_diameter_m, p.density_kg_m3)
        force = p.force_chain_factor * m * physics.G_M_S2 * layers * (1 + state.gamma)
        # δ = (3 F / (4 E* √R))^{2/3} ≤ q A  →  E* ≥ 3 F / (4 √R (q A)^{3/2})
        e_star = 3 * force / (4 * math.sqrt(r) * (p.overlap_to_amplitude * a) ** 1.5)
        e = max(e, 2 * (1 - p.poisson_ratio**2) * e_star)
    return min(e, 63e9)


#: The periodic box's least width in grain diameters: the calibration scenes' 24 mm for 0.91 mm
#: beads (the LIGGGHTS discharge scene: 25 d); ``DemParameters.box_grains``.
BOX_GRAINS = DemParameters.model_fields["box_grains"].default


def scene_for_state(state: FlowState, p: DemParameters = DemParameters()) -> Scene:
    """The scene of one FlowState (module docstring: box, bed, material, stopping rule)."""

    d_mm = state.grain_diameter_m * 1e3
    dh_mm = state.hole_diameter_m * 1e3
    box = max(2.5 * dh_mm, p.box_grains * d_mm)
    layers = min(max(state.bed_layers, max(2 * dh_mm, 20 * d_mm) / d_mm), p.max_layers)
    height = layers * d_mm
    name = f"dem-d{d_mm:g}-D{dh_mm:g}-f{state.frequency_hz:g}-G{state.gamma:g}"
    data: dict[str, object] = {
        "name": name,
        "grains": {
            "diameter_mm": d_mm,
            "density_kg_m3": p.density_kg_m3,
            "youngs_modulus_pa": softened_modulus(state, p, layers),
            "poisson_ratio": p.poisson_ratio,
            "restitution": p.restitution,
            "friction": p.friction,
        },
        "container": {
            "box_x_mm": box,
            "box_y_mm": box,
            "hole_diameter_mm": dh_mm,
            "sink_depth_mm": 4 * d_mm,
            "insert_low_mm": height + 2 * d_mm,
            "insert_high_mm": height + 7 * d_mm,
        },
        "fill": {
            "method": "random",
            "z_low_mm": 0.5 * d_mm,
            "z_high_mm": 2 * height,
            "count": int(0.6 * box * box * height / (math.pi / 6 * d_mm**3)),
        },
        "run": {"settle_s": p.settle_s, "target_precision": p.target_precision, "max_duration_s": p.max_duration_s},
    }
    if state.frequency_hz > 0 and state.gamma > 0:
        data["vibration"] = {"frequency_hz": state.frequency_hz, "gamma": state.gamma, "frame": "vessel"}
    return parse_scene(data, where=name)
