# Meta-RL across cart-pole configurations (Saemundsson, Hofmann & Deisenroth, UAI 2018): one latent-variable
# sparse variational GP f(x, u, h) learns what six pole configurations (mass x length) share, and a 2-D
# latent h_p per configuration how each differs. One random trial per configuration first; then after every
# batch the learner fits the meta model on all configurations' data and ships it with each configuration's
# belief q(h_p); the sim workers plan with GP-MPC (10-step horizon, |u| <= 20 N) with h as an uncertain
# input and refine q(h_p) online every 5 steps. A configuration is solved at its first trial that holds the
# tip within 0.08 m of upright for the last second; the experiment ends when all six are. The trained model
# is stored under the name `cartpole-meta` (`gplab models`), which examples/cartpole-meta-unseen.yaml uses.
name: cartpole-meta
robot:
  name: cartpole
  max_force: 20.0
  noise_std: 0.01
robot_variants:
  - {pole_mass: 0.4, pole_length: 0.6}
  - {pole_mass: 0.4, pole_length: 0.8}
  - {pole_mass: 0.6, pole_length: 0.6}
  - {pole_mass: 0.6, pole_length: 0.8}
  - {pole_mass: 0.8, pole_length: 0.6}
  - {pole_mass: 0.8, pole_length: 0.8}
task:
  name: swingup
  duration_s: 3.0
  cost_width: 0.25
algorithm:
  kind: gpmpc_meta
  mode: meta
  horizon: 10
  latent_dim: 2
  inducing_points: 150
model:
  save_as: cartpole-meta
budget:
  max_trials: 60
seed: 0
