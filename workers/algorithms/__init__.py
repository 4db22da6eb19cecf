"""Pure numerics of the learners and the planners, grouped by method (float64 torch and NumPy; randomness only
from generators or seeds passed in; no bus, no files, no platform: an import-linter contract says so).

Subpackages and modules, bottom layer first (contracts in ``pyproject.toml`` keep the layering):

* ``gp`` - the GP dynamics model every model-based method shares: Gaussian moments, the trig features,
  GP moment matching and its pair sums, FITC, the one predictor of the exact/FITC ``GPDynamics`` and the
  exported sparse ``SparseGPDynamics``. Imports no other subpackage.
* ``costs`` (a module) - the saturating cost on a linear map of the augmented state, its expectation under
  a Gaussian state, the robots' costs and constraint penalties. Both PILCO and GP-MPC minimise it, so it
  belongs to neither: it sits between ``gp`` and the methods.
* ``pilco`` - PILCO (Deisenroth & Rasmussen 2011): policies, long-term prediction, batched policy search.
* ``mpc`` - GP-MPC (Kamthe & Deisenroth 2018): the planner's options, the torch reference prediction and
  its NumPy twins, the problem, the SQP, the solve and the receding-horizon controller.
* ``meta`` - meta-RL's latent-variable sparse GP (Saemundsson et al. 2018), exported to ``gp``'s form.
* ``bo`` - Bayesian optimisation on BoTorch (independent of the rest).
* ``qd`` - quality diversity for damage recovery: the MAP-Elites archive and its variation (Mouret & Clune
  2015; Vassiliades & Mouret 2018) and Intelligent Trial and Error's M-BOA (Cully et al. 2015), on NumPy and
  BoTorch (independent of the rest).

The method packages (``pilco``, ``mpc``, ``meta``, ``bo``, ``qd``) are independent of each other; a later
method gets its own subpackage beside them.
"""
