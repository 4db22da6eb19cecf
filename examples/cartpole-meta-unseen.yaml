# Few-shot control of cart-pole configurations the meta model has never seen: the shared GP comes from the
# model `cartpole-meta` (train it first with examples/cartpole-meta.yaml) and is not retrained; only each new
# configuration's latent q(h*) is inferred. The first trials plan from the prior N(0, I) without any random
# trial, and the worker refines q(h*) from the trial's own transitions every 5 control steps.
name: cartpole-meta-unseen
robot:
  name: cartpole
  max_force: 20.0
  noise_std: 0.01
robot_variants:
  - {pole_mass: 0.7, pole_length: 0.5}
  - {pole_mass: 0.7, pole_length: 0.7}
  - {pole_mass: 0.9, pole_length: 0.5}
  - {pole_mass: 0.9, pole_length: 0.7}
task:
  name: swingup
  duration_s: 3.0
  cost_width: 0.25
algorithm:
  kind: gpmpc_meta
  mode: meta
  horizon: 10
  latent_dim: 2
model:
  meta: cartpole-meta
budget:
  max_trials: 20
seed: 0
