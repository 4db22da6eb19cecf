# Random search over linear-feedback gains for cart-pole balance: the baseline BO is compared with.
# u = clip(W (s - s_target) + b), s = [x, x_dot, theta, theta_dot], theta wrapped around upright.
name: cartpole-random-balance
robot:
  name: cartpole
  pole_length: 0.6
task:
  name: balance
  duration_s: 3.0
algorithm:
  kind: random
  bounds: [[0, 10], [0, 10], [-80, 0], [-20, 0]]
  batch_size: 4
budget:
  max_trials: 20
seed: 0
