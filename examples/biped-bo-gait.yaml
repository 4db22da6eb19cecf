# Batch Bayesian optimisation of the biped's 8-parameter finite-state-machine gait (after Calandra
# et al., "Bayesian Gait Optimization for Bipedal Locomotion", 2014). Biped workers evaluate two
# trials at a time. Each trial walks for 10 s from a perturbed standing start; its total
# cost is -(distance walked, m) - 1 * (seconds survived) + 10 * fell: a fall ends the trial and adds
# a penalty worth 10 m of walking, and the survival term grades falls (falling late beats falling
# early), so the GP models falls as part of the objective rather than losing those trials. On top,
# survival_constraint: a second GP models the fraction of the trial survived before the fall, and
# qLogNEI only counts improvement where that model expects the gait to stay up (a constraint).
#
# Robust to the start: a gait that walked from one perturbed start often falls from the next, so a
# candidate is judged by its mean over up to 4 starts (starts_per_evaluation), each start one GP
# observation. With replicate: survivors a new gait runs from one start, and each batch first gives
# one trial (replicate_slots) to the best gait that has not fallen yet, until it has stood 4 starts;
# the incumbent is the best mean over the gaits with the most starts. The budget (max_trials) counts
# every start. Chosen on seeds 0-4 among 6 settings (benchmarks/bo_biped.py, README).
#
# Gait parameters (robots.biped.GAIT_BOUNDS, in this order):
#   swing_time  [0.10, 0.50] s    early-swing duration (the phase-switch threshold)
#   swing_hip   [-0.20, 0.80] rad swing-thigh target, world frame, forward positive
#   swing_knee  [0.00, 1.50] rad  swing-knee bend in early swing
#   stance_knee [0.00, 0.60] rad  stance-knee bend
#   torso_lean  [-0.30, 0.30] rad torso pitch target, forward positive
#   c_d         [-1.0, 2.0]       foot placement gain on the centre of mass ahead of the stance foot
#   c_v         [-0.5, 1.0] s     foot placement gain on the centre-of-mass velocity
#   gain        [0.2, 2.0]        stiffness scale of every PD loop
name: biped-bo-gait
robot:
  name: biped                      # torso 4 kg, thighs 1 kg, shanks 0.5 kg, 0.4 m limbs, |tau| <= 40 N m
  start_perturbation: 0.05         # std of the random start (rad, rad/s, m/s)
task:
  name: walk
  duration_s: 10.0
algorithm:
  kind: bo
  policy: gait
  bounds: [[0.10, 0.50], [-0.20, 0.80], [0.0, 1.5], [0.0, 0.6], [-0.3, 0.3], [-1.0, 2.0], [-0.5, 1.0], [0.2, 2.0]]
  initial_trials: 8                # Sobol gaits before the first GP fit (one start each)
  batch_size: 2                    # trials per batch: one re-run of a standing gait (if any) + qLogNEI candidates
  acquisition: qlognei
  num_restarts: 16                 # acquisition optimiser: 8 dimensions need more starts than the default
  raw_samples: 1024
  survival_constraint: true        # falls as an outcome: a GP on the survival fraction, constrained qLogNEI
  starts_per_evaluation: 4         # a gait is judged on up to 4 perturbed starts (4 trials; the budget counts each)
  replicate: survivors             # extra starts only for the best gaits that have not fallen yet
  replicate_slots: 1               # trials of a batch that re-run such a gait
budget:
  max_trials: 40
seed: 0
