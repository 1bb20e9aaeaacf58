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

from labflux.analysis.fits.beverloo import (
    MIN_BEVERLOO_HOLES,
    MIN_BEVERLOO_HOLES_FREE_EXPONENT,
    BeverlooFit,
    fit_beverloo,
)
from labflux.analysis.fits.collapse import (
    COLLAPSE_SPAN,
    COLLAPSE_VARIABLES,
    MIN_COLLAPSE_POINTS,
    CollapseResult,
    collapse_measure,
)
from labflux.analysis.fits.cuts import DEFAULT_GAMMA_MIN, DEFAULT_VMAX_MAX_M_S, cut_text
from labflux.analysis.fits.dilation import MIN_ALPHA_POINTS, AlphaFit, SlopeResult, fit_alpha, fit_alpha_slope
from labflux.analysis.fits.lsq import SIGMA_FLOOR_OF_MEDIAN, Estimate, floored_sigma, point_sigma_kg_s
from labflux.analysis.fits.pipeline import Analysis, analyse
from labflux.analysis.fits.reference import normalize, phi0_references, require_references

__all__ = [
    "COLLAPSE_SPAN",
    "COLLAPSE_VARIABLES",
    "DEFAULT_GAMMA_MIN",
    "DEFAULT_VMAX_MAX_M_S",
    "MIN_ALPHA_POINTS",
    "MIN_BEVERLOO_HOLES",
    "MIN_BEVERLOO_HOLES_FREE_EXPONENT",
    "MIN_COLLAPSE_POINTS",
    "SIGMA_FLOOR_OF_MEDIAN",
    "AlphaFit",
    "Analysis",
    "BeverlooFit",
    "CollapseResult",
    "Estimate",
    "SlopeResult",
    "analyse",
    "collapse_measure",
    "cut_text",
    "fit_alpha",
    "fit_alpha_slope",
    "fit_beverloo",
    "floored_sigma",
    "normalize",
    "phi0_references",
    "point_sigma_kg_s",
    "require_references",
]
