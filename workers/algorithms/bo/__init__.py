"""Bayesian optimisation of policy parameters on BoTorch (imports no other ``workers.algorithms`` package).

Modules, with their public names:

* ``bayes_opt`` - Sobol designs, the GP fits, the (survival-constrained) acquisition step and the posterior
  slices through the incumbent: ``MC_SAMPLES``, ``PRUNE_SAMPLES``, ``FIT_MAXITER``, ``FIT_ATTEMPTS``,
  ``ACQF_MAXITER``, ``SURVIVAL_FEASIBLE``, ``CONSTRAINT_ETA``, ``SLICE_POINTS``, ``BOSeeds``, ``BOStep``,
  ``box_tensor``, ``sobol_points``, ``seeded_initial_conditions``, ``unique_rows``, ``split_kernel``,
  ``fit_gp``, ``gp_diagnostics``, ``objective_output``, ``survival_slack``, ``fit_survival``, ``acquire``,
  ``posterior_slices``.
"""

from workers.algorithms.bo.bayes_opt import (
    ACQF_MAXITER,
    CONSTRAINT_ETA,
    FIT_ATTEMPTS,
    FIT_MAXITER,
    MC_SAMPLES,
    PRUNE_SAMPLES,
    SLICE_POINTS,
    SURVIVAL_FEASIBLE,
    BOSeeds,
    BOStep,
    acquire,
    box_tensor,
    fit_gp,
    fit_survival,
    gp_diagnostics,
    objective_output,
    posterior_slices,
    seeded_initial_conditions,
    sobol_points,
    split_kernel,
    survival_slack,
    unique_rows,
)

__all__ = ["ACQF_MAXITER", "CONSTRAINT_ETA", "FIT_ATTEMPTS", "FIT_MAXITER", "MC_SAMPLES", "PRUNE_SAMPLES",
           "SLICE_POINTS", "SURVIVAL_FEASIBLE", "BOSeeds", "BOStep", "acquire", "box_tensor", "fit_gp", "fit_survival",
           "gp_diagnostics", "objective_output", "posterior_slices", "seeded_initial_conditions", "sobol_points",
           "split_kernel", "survival_slack", "unique_rows"]
