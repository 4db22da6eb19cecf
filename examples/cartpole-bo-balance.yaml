# Bayesian optimisation (BoTorch SingleTaskGP + qLogNoisyExpectedImprovement) of the four gains of
# a linear state-feedback controller that balances the cart-pole upright.
# u = clip(W (s - s_target) + b), s = [x, x_dot, theta, theta_dot], theta wrapped around upright.
name: cartpole-bo-balance
robot:
  name: cartpole
  pole_length: 0.6
task:
  name: balance
  duration_s: 3.0
algorithm:
  kind: bo
  bounds: [[0, 10], [0, 10], [-80, 0], [-20, 0]]
  initial_trials: 4
  batch_size: 2
budget:
  max_trials: 16
seed: 0
