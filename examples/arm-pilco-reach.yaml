# PILCO (GP dynamics + moment matching + policy search) learns to reach a target with a planar
# two-link arm from scratch: one random-torque trial, then policy-search iterations.
# State [q1, q2, q1_dot, q2_dot] (shoulder, elbow; rad), action: shoulder and elbow torques (N m).
# Cost 1 - exp(-d^2 / (2 w^2)) of the hand's distance d to the target; success: the hand within
# 2 cm of the target over the last 0.5 s of a trial. The cost sees the hand through sin/cos of
# q1 and q1 + q2 (a linear state map before the trig features). Typically the first or second
# learned policy succeeds (benchmarks/pilco_arm.py: 10/10 seeds within 2-4 trials), after about
# 1-2.5 min of learning per iteration on one core (60-step horizon).
name: arm-pilco-reach
robot:
  name: arm
  link_lengths: [0.5, 0.5]         # m
  link_masses: [1.0, 1.0]          # kg, uniform rods
  damping: 0.05                    # N m s/rad, both joints
  max_torque: 2.0                  # N m, |tau| bound per joint
  joint_limit: 2.8                 # rad, |q2| (the shoulder is unlimited)
  target: [0.6, 0.4]               # m, hand target in the shoulder frame
  dt: 0.05                         # control period, s
task:
  name: reach
  duration_s: 3.0
  cost_width: 0.25
algorithm:
  kind: pilco
  policy: rbf
  n_basis: 50
  initial_random_trials: 1
budget:
  max_trials: 10
  stop_on_success: true
seed: 0
