# Bring your own robot: Gymnasium's MuJoCo InvertedPendulum-v5, which nobody here wrote, balanced by Bayesian
# optimisation of a linear state-feedback controller u = clip(W s) on the environment's own reward
# (cost: reward, so a trial's cost is minus its return: -1 per step the pole stays up). The environment's reset
# is the start distribution; its termination (the pole past 0.2 rad) ends a trial. A worker serves it with
# `gplab worker --robot gym`. The card's facts (states, actions, dt) may be left out: gplab reads them from
# the environment when it loads the spec (states obs_0..obs_3, the action space's bounds, env.unwrapped.dt).
name: invertedpendulum-gym-bo
robot:
  name: gym
  env_id: InvertedPendulum-v5
  states: [{name: cart}, {name: pole, angle: true}, {name: cart_dot}, {name: pole_dot}]
  actions: [{name: force, low: -3.0, high: 3.0}]
  dt: 0.04
  tasks:
    - name: balance
      description: keep the pole up for the whole trial (4 s, 100 steps)
      start: reset
      cost: reward
      success: {return_above: 99}
task:
  name: balance
  duration_s: 4.0
algorithm:
  kind: bo
  bounds: [[-2, 2], [0, 20], [-2, 2], [0, 5]]
  initial_trials: 4
  batch_size: 2
  num_restarts: 2
  raw_samples: 64
budget:
  max_trials: 16
  stop_on_success: true
seed: 0
