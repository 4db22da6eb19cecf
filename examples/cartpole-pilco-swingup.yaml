# PILCO (Deisenroth & Rasmussen 2011) learns the cart-pole swing-up from scratch: one random trial,
# then per iteration a GP dynamics model of all data so far, moment-matched long-term prediction of
# the state distribution over the 3 s horizon, and L-BFGS on the expected saturating cost of an RBF
# policy (50 centres, sine-squashed to |u| <= 10 N). Each learned trial runs the optimised policy;
# the experiment stops at the first trial that holds the pole tip within 0.08 m of upright for its
# last second. Typically 3-6 learned trials, about 40-60 s of learning each on one core.
name: cartpole-pilco-swingup
robot:
  name: cartpole
  pole_length: 0.6
task:
  name: swingup
  duration_s: 3.0
  cost_width: 0.25
algorithm:
  kind: pilco
  policy: rbf
  n_basis: 50
  initial_random_trials: 1
  optimiser_iters: 100
  restarts: 1
  gp_iters: 150
  gp_restarts: 2
budget:
  max_trials: 15
  stop_on_success: true
seed: 0
