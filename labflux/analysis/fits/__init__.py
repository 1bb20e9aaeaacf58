"""The paper's fits: Beverloo C and k, Φ/Φ0, the dilation parameter α, α against d, and a
collapse measure.

The model functions come from ``labflux.physics`` (defined once, shared with the simulator).
One module a job: ``lsq`` (the estimate, a point's σ and the weighted fit), ``cuts`` (Γ and
v_max cuts), ``beverloo``, ``reference`` (Φ0 references and Φ/Φ0), ``dilation`` (α, α against
d), ``collapse``, and ``pipeline`` (``analyse``: every fit the data support).

Weights and errors, one policy for every fit:

- A point's flux is the mean of its repeats; its statistical uncertainty is the standard
  error of that mean, σ = std/√n (``flux_sem_kg_s``), the paper's error bar (std) over √n.
  Fits weight by 1/σ², with σ floored at half the median relative σ of the fit's points (a
  std from five repeats is itself uncertain; see ``floored_sigma``).
- Standard errors come from the covariance with those absolute σ, multiplied by √(χ²/dof)
  when χ²/dof > 1 (the Birge ratio: scatter beyond the error bars widens the errors, it
  never narrows them). χ²/dof is reported with every fit.
- Where a point's σ is missing (one repeat), the fit is unweighted and its errors come from
  the residual scatter alone; ``weighting`` says which.
- Φ/Φ0 carries the uncertainty of its reference Φ0 separately: it is common to every point
  of one hole and grains, so the α fit uses the points' own σ and adds the shift of α when
  each reference moves by its standard error, in quadrature (``stderr_phi0``).
"""

import importlib

#: name → the module of the fits that defines it, imported on first use (as ``labflux.store``
#: does): the planner's adaptive design needs the cuts' values, not scipy.optimize nor pandas
_WHERE = {
    **dict.fromkeys(("BeverlooFit", "fit_beverloo"), "beverloo"),
    **dict.fromkeys(("COLLAPSE_SPAN", "COLLAPSE_VARIABLES", "CollapseResult", "collapse_measure"), "collapse"),
    **dict.fromkeys(
        (
            "DEFAULT_GAMMA_MIN",
            "DEFAULT_VMAX_MAX_M_S",
            "MIN_ALPHA_POINTS",
            "MIN_BEVERLOO_HOLES",
            "MIN_BEVERLOO_HOLES_FREE_EXPONENT",
            "MIN_COLLAPSE_POINTS",
            "cut_text",
            "fits_within_reach",
        ),
        "cuts",
    ),
    **dict.fromkeys(("AlphaFit", "SlopeResult", "fit_alpha", "fit_alpha_slope"), "dilation"),
    **dict.fromkeys(("SIGMA_FLOOR_OF_MEDIAN", "Estimate", "floored_sigma", "point_sigma_kg_s"), "lsq"),
    **dict.fromkeys(("Analysis", "analyse"), "pipeline"),
    **dict.fromkeys(("normalize", "phi0_references", "require_references"), "reference"),
}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f"labflux.analysis.fits.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'labflux.analysis.fits' has no attribute {name!r}")
