# Bring your own robot: a MuJoCo model nobody here wrote into the package, given as an MJCF file beside this spec
# (examples/double-pendulum.xml), swung up by PILCO. The set-up follows pilco-matlab's double-pendulum swing-up
# (two links, a torque on each joint, from hanging to upright). The robot section is the card: the state is the
# named joints' positions, then their velocities (shoulder, elbow, shoulder_dot, elbow_dot), both positions
# angles; the actions are the named actuators (bounds: their ctrlrange, or low/high here, within it); one control
# period is dt = substeps physics steps; the task's saturating cost is on the sine and cosine of each weighted
# angle against the target. gplab reads the file into the spec when it loads it (robot.xml, hash-checked), so a
# worker anywhere serves it: `gplab worker --robot mjcf`, then `gplab submit examples/double-pendulum-pilco.yaml`.
name: double-pendulum-pilco
robot:
  name: mjcf
  model: double-pendulum.xml          # relative to this file
  joints: [shoulder, elbow]           # the state: their positions, then velocities (<joint>_dot)
  angles: [shoulder, elbow]           # positions that are angles (errors and the cost wrap)
  actuators:
    - {name: shoulder_torque}          # bounds from the model's ctrlrange (-3, 3) N m
    - {name: elbow_torque, low: -2.0, high: 2.0}   # or the card's, within it
  dt: 0.1                             # control period, s
  substeps: 20                        # physics steps per period (0.005 s each; the model's timestep is replaced)
  noise_std: 0.01                     # measurement noise on every state dimension
  tasks:
    - name: swingup
      description: swing both links up from hanging and hold them upright
      start: {mean: {}, std: {shoulder: 0.1, elbow: 0.1, shoulder_dot: 0.1, elbow_dot: 0.1}}
      target: {shoulder: 3.141592653589793, elbow: 0.0}
      weights: {shoulder: 1.0, elbow: 1.0}
      success: {radius: 0.3, hold_s: 0.5}
task:
  name: swingup
  duration_s: 3.0
  cost_width: 0.5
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
