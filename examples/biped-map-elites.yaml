# A behaviour-performance map of biped gaits (MAP-Elites, docs/damage.md): 400 niches over the duty factor of
# each foot, batches of 200 trials so that every worker stays busy, the map registered as `biped-walks` (listed by
# `gplab models`). Adapt a damaged biped from it with examples/biped-ite-weak-knee.yaml.
name: biped-map-elites
robot:
  name: biped
task:
  name: walk
  duration_s: 5.0
algorithm:
  kind: map_elites
  cells: 20
  batch_size: 200
  initial_trials: 200
  variation: iso_line_dd
budget:
  max_trials: 20000
model:
  save_as: biped-walks
seed: 0
