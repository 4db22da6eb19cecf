"""Pure numerics of the learners, PILCO and BO (float64 torch; randomness only from generators or seeds passed in).

Modules, innermost first:

* ``moment_matching`` - closed-form moments of SE-ARD GPs at Gaussian inputs (gp0/gp1/gp2), with its
  ``n x n`` part fused in ``pair_sums``; ``gaussian_moments`` - trig features (gTrig), sine squash (gSin),
  saturating cost (lossSat).
* ``features`` - the raw-state → ``[x, sin/cos angles]`` layout shared by everything.
* ``gp_dynamics`` - training data from trajectories, GP hyperparameter fitting, cached predictor; ``fitc`` -
  the FITC sparse GP and its pseudo-input optimiser; ``sparse_gp`` - a sparse GP in moment-matching form.
* ``policies`` - RBF-network and linear policies with the squash; dict/flat (de)serialisation.
* ``costs`` - saturating cost on a linear map of the augmented state; cart-pole cost.
* ``pilco`` - one-step propagation, long-term prediction and L-BFGS policy search; ``pilco_batch`` - the
  predicted ``J`` of a batch of policies in one pass.
* ``gpmpc`` - GP-MPC's receding-horizon optimisation; ``gpmpc_model`` - its reference prediction in torch;
  ``gpmpc_problem`` - the problem as the solvers see it; ``mpc_numpy`` - the NumPy open-loop prediction with
  exact slopes, built on ``mpc_gp`` (GP moment matching) and ``mpc_gaussian`` (trig and cost moments);
  ``mpc_sqp`` - the small SQP of a control step.
* ``lvgp`` - the latent-variable sparse GP of meta-RL.
* ``bo`` - Bayesian optimisation: Sobol design, BoTorch GP fits, the (survival-constrained)
  acquisition step and posterior slices through the incumbent.
"""
